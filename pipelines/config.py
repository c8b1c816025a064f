"""Typed Hydra config schemas for every pipeline stage.

The schemas are registered in Hydra's ConfigStore as ``base_config`` and every
YAML file under ``conf/`` is merged onto them, so a misspelt key or a value of
the wrong type fails at start with Hydra's own message, not an hour into a run.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Optional

from hydra.core.config_store import ConfigStore
from omegaconf import MISSING


@dataclass
class ModelConf:
    """The base A-POMDP: a built-in name or a POMDPX/.pomdp file."""

    name: str = "user_study"  # user_study | simulation
    path: Optional[str] = None  # a model file overrides the built-in
    fitted: Optional[str] = None  # a fit stage's output (fit/model.pomdpx) to start from


@dataclass
class HumansConf:
    """Simulated humans: the 16 known corner types and unknown ones from the interior."""

    known: bool = True
    n_unknown: int = 16
    distribution: str = "beta"  # beta | uniform
    beta_a: float = 2.0
    beta_b: float = 2.0
    temperature: float = 0.5  # softmax temperature over the type's Q values
    epsilon: float = 0.0
    responsive: bool = True  # tiredness (k_t) and annoyance (n_r) dynamics
    reference_types: list[str] = field(default_factory=list)  # POMDPX human MDPs used as extra types
    likelihood_episodes: int = 32


@dataclass
class SolverConf:
    """Point-based solver settings (see fabric_jax.solvers.pbvi.PBVIConfig)."""

    n_beliefs: int = 64
    n_alphas: int = 128
    max_iter: int = 200
    tol: float = 0.01


@dataclass
class LibraryConf:
    """Policy-library generation: perturb, solve, evaluate, prune, cluster."""

    n_candidates: int = 64
    concentration: float = 50.0
    n_eval_humans: int = 16
    eval_tasks: int = 2
    prune_fraction: float = 0.25
    k: int = 8
    cluster: str = "kmedoids"  # kmedoids | agglomerative
    policy_files: list[str] = field(default_factory=list)  # a published library (POMDPX robot models)
    include_reactive: bool = True


@dataclass
class SimConf:
    """Environment backend and its physical/timing parameters."""

    backend: str = "event"  # mjx | event
    recognition_accuracy: float = 0.9
    decision_latency: float = 0.2
    same_action_timeout: float = 3.0
    max_steps_per_task: int = 64
    calibration: Optional[str] = None  # event-backend durations fitted to MJX runs
    record_pairs: int = 2  # (policy, type) pairs of the ABPS training grid recorded to MCAP (Foxglove)


@dataclass
class AbpsConf:
    """ABPS models and selection."""

    n_tasks: int = 30  # tasks per (policy, type) pair for training the models
    performance: str = "gaussian"  # gaussian | ecdf
    obs_code: str = "code6"  # code6 | code9
    smoothing: float = 1.0
    methods: list[str] = field(
        default_factory=lambda: ["ei", "pi", "greedy", "ucb", "thompson", "random", "fixed", "reactive", "oracle"]
    )
    hazard: float = 0.1  # per-task belief forgetting toward uniform (switch-aware selection)
    within_task: bool = False


@dataclass
class ScenarioConf:
    """Evaluation scenarios: task sequences with type switches."""

    n_tasks: int = 24
    switch_every: int = 6
    order: str = "random"  # random | given
    types: list[str] = field(default_factory=list)  # given order of type names
    unknown: bool = True  # also a scenario of unknown humans from trait space
    drift: bool = True  # also a human whose traits drift over the session
    n_seeds: int = 4
    short_term_tasks: int = 6  # tasks per (controller, type, seed) of the short-term comparison


@dataclass
class FitConf:
    """Learning the base A-POMDP (and human types) from logged interactions (``pipelines.fit``)."""

    inputs: list[str] = field(default_factory=list)  # step tables (.parquet/.csv) or .mcap; empty: this run's rollouts
    method: str = "supervised"  # supervised (states labelled) | gradient (optax) | em
    prior_strength: float = 10.0  # Dirichlet strength of the prior centred on the current model
    steps: int = 300  # gradient steps
    learning_rate: float = 0.05
    em_iterations: int = 50
    fit_types: bool = True  # also fit one trait vector per logged human
    type_grid_points: int = 4  # per-trait grid resolution of the type fit's start
    type_steps: int = 60  # Adam refinement steps of the type fit
    max_sequences: int = 2000


@dataclass
class DistributedConf:
    """jax.distributed settings for multi-host runs (all None: single process)."""

    coordinator: Optional[str] = None
    num_processes: Optional[int] = None
    process_id: Optional[int] = None
    auto: bool = False


@dataclass
class Config:
    model: ModelConf = field(default_factory=ModelConf)
    humans: HumansConf = field(default_factory=HumansConf)
    solver: SolverConf = field(default_factory=SolverConf)
    library: LibraryConf = field(default_factory=LibraryConf)
    sim: SimConf = field(default_factory=SimConf)
    abps: AbpsConf = field(default_factory=AbpsConf)
    scenario: ScenarioConf = field(default_factory=ScenarioConf)
    fit: FitConf = field(default_factory=FitConf)
    distributed: DistributedConf = field(default_factory=DistributedConf)
    seed: int = 0
    run_name: str = "default"
    export_dir: Optional[str] = None  # default: <run dir>/export
    progress: bool = True


def register() -> None:
    """Register the schemas (idempotent)."""
    cs = ConfigStore.instance()
    cs.store(name="base_config", node=Config)
    for group, node in (
        ("model", ModelConf), ("humans", HumansConf), ("solver", SolverConf), ("library", LibraryConf),
        ("sim", SimConf), ("abps", AbpsConf), ("scenario", ScenarioConf), ("fit", FitConf),
    ):
        cs.store(group=group, name=f"base_{group}", node=node)


register()
