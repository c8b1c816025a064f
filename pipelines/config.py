"""Typed Hydra config schemas for every pipeline stage.

The schemas are registered in Hydra's ConfigStore as ``base_config`` and every
YAML file under ``conf/`` is merged onto them, so a misspelt key or a value of
the wrong type fails at start with Hydra's own message, not an hour into a run.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Optional

from hydra.core.config_store import ConfigStore

from pipelines.fidelity_conf import CalibrateConf, FidelityConf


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
    horizon: int = 0  # 0: act on the solved Q; H > 0: on an H-step lookahead's Q (HumanConfig.horizon)
    leaf: str = "random"  # the lookahead's leaf value: random | zero | optimal (HumanConfig.leaf)
    belief_weight: float = 0.0  # weight off the known state (HumanConfig.belief_weight; simulation study only)
    # None: act on the planned policy; w: the simulation study's types act on the original's logged actions (fit
    # cells), the plan a Dirichlet prior of weight w (HumanConfig.action_prior, sim.study.SIM_LOGGED_HUMANS)
    action_prior: Optional[float] = None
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
    # the upper bound (PBVIConfig.upper): the stages act on the lower bound's vectors only, and "fib" gives the
    # default library the same policies as "sawtooth" (per-candidate utility within 0.04) at a third of the CPU
    upper: str = "fib"  # fib | sawtooth
    # PBVIConfig.grid with upper=sawtooth: 0 (off) or a resolution; the grid tightens only the upper bound (the
    # policies are the lower bound's) and costs ~4x the solve time of the sawtooth alone, so the stages leave it off
    grid: int = 0
    memory_limit: Optional[float] = None  # bytes per solve call (a batch together); None: half the device memory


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
    # the reactive entry's rules (fabric_jax.sim.controllers.REACTIVE_RULES): triggers, or observation_agent (the
    # original simulator's reactive robot, the simulation study's) and its time limit (s without a placement)
    reactive_rules: str = "triggers"
    reactive_time_limit: float = 8.0
    evaluation: str = "sim"  # sim (sim.backend) | event | event_mjx (event, calibrated from an MJX run of base+reactive)
    side_by_side: bool = False  # the evaluation's tasks side by side (rollout_pairs_parallel): same utilities
    calibration_one_round: bool = False  # event_mjx: the MJX calibration's tasks side by side in one round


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
    setting: str = "user_study"  # user_study (10 cubes, colour rules) | simulation_study (one package per task)
    env_params: Optional[str] = None  # an EnvParams JSON; default: the setting's (shipped calibration, else hand-set)
    # the MJX scene's physics (fabric_jax.sim.scene.SceneConfig): MuJoCo's constraint solver (Newton | CG) and the
    # physics steps per 0.1 s control tick (timestep 0.1 s / physics_substeps; 5..100: at most 0.02 s a step)
    physics_solver: str = "Newton"
    physics_substeps: int = 10
    # the cube-table contact (SceneConfig.contact): mujoco (MuJoCo's defaults) | matched (scaled for physics_substeps=5,
    # 0.02 s steps: the 10-substep scene's rest depth, half of MuJoCo's landing delay left; tests/test_mjx_physics_model.py)
    physics_contact: str = "mujoco"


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
    # the evaluate stage's world: sim (sim.backend) | event_mjx (the event backend with its durations, belt wait and
    # placement rates fitted to the abps_models stage's MJX grid, its event_world.json; needs sim.backend=mjx)
    evaluation: str = "sim"
    # the MJX grid's rounds (sim.mjx_backend.rollout_pairs_parallel): 0 runs to the fixed point of the humans'
    # histories (the logs of the tasks one after another, exactly); N >= 1 stops after N rounds, a task still
    # unsettled keeping its run at the history the last round implied (the models agree statistically)
    mjx_rounds: int = 0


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
    calibrate: CalibrateConf = field(default_factory=CalibrateConf)
    fidelity: FidelityConf = field(default_factory=FidelityConf)
    seed: int = 0
    run_name: str = "default"
    export_dir: Optional[str] = None  # default: <run dir>/export
    progress: bool = True
    # a disk cache of traced programs (fabric_jax.jitcache) beside the compile cache ($FABRIC_JAX_CACHE/traced):
    # a warm run skips tracing and lowering; the results are the same programs' (off: plain jax.jit)
    jit_cache: bool = True


# --------------------------------------------------------------------------- checks at start


class ConfigError(ValueError):
    """The config is invalid; the message names every bad key (``sim.backend``), its value and what is valid."""


SECTIONS = tuple(f.name for f in fields(Config))
FILE_KEYS = ("model.path", "model.fitted", "fit.inputs", "sim.calibration", "sim.env_params", "fidelity.env_params",
             "library.policy_files", "humans.reference_types")  # config keys naming input files (a file or a list of files)

_CHOICES = {
    "model.name": ("user_study", "simulation"),
    "humans.distribution": ("beta", "uniform"),
    "humans.leaf": ("random", "zero", "optimal"),  # fabric_jax.humans.model.LOOKAHEAD_LEAVES
    "library.cluster": ("kmedoids", "agglomerative"),
    "library.evaluation": ("sim", "event", "event_mjx"),  # fabric_jax.abps.library.EVALUATIONS
    "library.reactive_rules": ("triggers", "observation_agent"),  # fabric_jax.sim.controllers.REACTIVE_RULES
    "abps.evaluation": ("sim", "event_mjx"),
    "solver.upper": ("fib", "sawtooth"),
    "sim.backend": ("event", "mjx"),
    "sim.physics_solver": ("Newton", "CG"),  # fabric_jax.sim.scene.SOLVERS
    "sim.physics_contact": ("mujoco", "matched"),  # fabric_jax.sim.scene.CONTACTS
    "sim.setting": ("user_study", "simulation_study"),
    "abps.performance": ("gaussian", "ecdf"),
    "abps.obs_code": ("code6", "code9"),
    "scenario.order": ("random", "given"),
    "fit.method": ("supervised", "gradient", "em"),
}
_METHODS = ("ei", "pi", "greedy", "ucb", "thompson", "random", "fixed", "reactive", "oracle")  # abps.methods

# key: (low, high, low inclusive, high inclusive); None: unbounded on that side
_RANGES = {
    "humans.n_unknown": (0, None, True, True),
    "humans.beta_a": (0, None, False, True),
    "humans.beta_b": (0, None, False, True),
    "humans.temperature": (0, None, False, True),
    "humans.epsilon": (0, 1, True, True),
    "humans.horizon": (0, None, True, True),
    "humans.belief_weight": (0, 1, True, False),
    "humans.action_prior": (0, None, False, True),
    "humans.likelihood_episodes": (1, None, True, True),
    "solver.n_beliefs": (1, None, True, True),
    "solver.n_alphas": (1, None, True, True),
    "solver.max_iter": (0, None, True, True),
    "solver.tol": (0, None, True, True),
    "solver.grid": (0, None, True, True),
    "library.n_candidates": (1, None, True, True),
    "library.concentration": (0, None, False, True),
    "library.n_eval_humans": (1, None, True, True),
    "library.eval_tasks": (1, None, True, True),
    "library.prune_fraction": (0, 1, True, False),
    "library.k": (1, None, True, True),
    "library.reactive_time_limit": (0, None, False, True),
    "sim.recognition_accuracy": (0, 1, True, True),
    "sim.decision_latency": (0, None, True, True),
    "sim.same_action_timeout": (0, None, False, True),
    "sim.max_steps_per_task": (1, None, True, True),
    "sim.record_pairs": (0, None, True, True),
    "sim.physics_substeps": (5, 100, True, True),
    "abps.mjx_rounds": (0, None, True, True),
    "abps.n_tasks": (1, None, True, True),
    "abps.smoothing": (0, None, True, True),
    "abps.hazard": (0, 1, True, False),
    "scenario.n_tasks": (1, None, True, True),
    "scenario.switch_every": (1, None, True, True),
    "scenario.n_seeds": (1, None, True, True),
    "scenario.short_term_tasks": (1, None, True, True),
    "fit.prior_strength": (0, None, False, True),
    "fit.steps": (1, None, True, True),
    "fit.learning_rate": (0, None, False, True),
    "fit.em_iterations": (1, None, True, True),
    "fit.type_grid_points": (1, None, True, True),
    "fit.type_steps": (0, None, True, True),
    "fit.max_sequences": (1, None, True, True),
    "distributed.num_processes": (1, None, True, True),
    "distributed.process_id": (0, None, True, True),
}


def _get(cfg, key):
    node = cfg
    for part in key.split("."):
        if node is None or part not in node:
            return None
        node = node[part]
    return node


def _range_text(lo, hi, lo_in, hi_in) -> str:
    if hi is None:
        return f"{'>=' if lo_in else '>'} {lo}"
    return f"in {'[' if lo_in else '('}{lo}, {hi}{']' if hi_in else ')'}"


def config_problems(cfg, experiment: str | None = None, conf_dir: str | Path | None = None) -> list[str]:
    """Every problem of a composed config, each naming its key: unknown top-level sections, an unknown
    ``experiment`` (when ``experiment`` and ``conf_dir`` are given), out-of-range numbers, unknown
    choices and input files that do not exist."""
    problems = []
    unknown = [k for k in cfg.keys() if k not in SECTIONS and k != "hydra"]
    for k in unknown:
        problems.append(f"unknown config section {k!r} (valid sections: {', '.join(SECTIONS)})")
    if experiment is not None and conf_dir is not None:
        valid = sorted(p.stem for p in (Path(conf_dir) / "experiment").glob("*.yaml"))
        if experiment not in valid:
            problems.append(f"experiment={experiment}: no such experiment (valid experiments: {', '.join(valid)})")
    for key, allowed in _CHOICES.items():
        v = _get(cfg, key)
        if v is not None and v not in allowed:
            problems.append(f"{key}={v!r}: unknown (expected one of {', '.join(allowed)})")
    for key, (lo, hi, lo_in, hi_in) in _RANGES.items():
        v = _get(cfg, key)
        if v is None or isinstance(v, bool):
            continue
        x = float(v)
        ok = math.isfinite(x) and (x >= lo if lo_in else x > lo)
        if hi is not None:
            ok = ok and (x <= hi if hi_in else x < hi)
        if not ok:
            problems.append(f"{key}={v!r}: out of range (expected {_range_text(lo, hi, lo_in, hi_in)})")
    contact, n_sub = _get(cfg, "sim.physics_contact"), _get(cfg, "sim.physics_substeps")
    if contact == "matched" and n_sub is not None and n_sub != 5:
        problems.append(f"sim.physics_contact=matched: fitted for sim.physics_substeps=5 (0.02 s steps), "
                        f"got sim.physics_substeps={n_sub!r}")
    methods = _get(cfg, "abps.methods")
    if methods is not None:
        bad = [m for m in methods if m not in _METHODS]
        if bad:
            problems.append(f"abps.methods: unknown method(s) {', '.join(map(repr, bad))} "
                            f"(expected some of {', '.join(_METHODS)})")
        elif not len(methods):
            problems.append("abps.methods: empty (expected some of " + ", ".join(_METHODS) + ")")
        elif len(set(methods)) != len(methods):
            problems.append(f"abps.methods: duplicate methods in {list(methods)}")
    lib = _get(cfg, "library")
    if lib is not None and not lib.get("policy_files") and isinstance(lib.get("k"), int) and lib.get("k") >= 1:
        named = ["base"] + (["reactive"] if lib.get("include_reactive", True) else [])
        k, n = lib.get("k"), lib.get("n_candidates")
        if k <= len(named):
            problems.append(f"library.k={k}: leaves no room beside the named entries {', '.join(named)} "
                            f"(expected >= {len(named) + 1})")
        elif isinstance(n, int) and n >= 1 and n < k - len(named):
            problems.append(f"library.n_candidates={n}: cannot fill library.k={k} entries "
                            f"(expected >= {k - len(named)} beside {', '.join(named)})")
        if methods is not None and "reactive" in methods and "reactive" not in named:
            problems.append("abps.methods names 'reactive' but library.include_reactive=false")
    if _get(cfg, "scenario.order") == "given" and not _get(cfg, "scenario.types"):
        problems.append("scenario.order='given' needs scenario.types (a list of type names)")
    n, pid = _get(cfg, "distributed.num_processes"), _get(cfg, "distributed.process_id")
    if n is not None and pid is not None and not pid < n:
        problems.append(f"distributed.process_id={pid}: out of range (expected < distributed.num_processes={n})")
    if _get(cfg, "humans.known") is False and _get(cfg, "humans.n_unknown") == 0:
        problems.append("humans.known=false and humans.n_unknown=0: no human types")
    from pipelines import fidelity_conf

    problems += fidelity_conf.check(cfg)  # the calibrate / fidelity sections
    for key in FILE_KEYS:
        v = _get(cfg, key)
        paths = [] if v is None else [v] if isinstance(v, str) else list(v)
        for i, p in enumerate(paths):
            where = key if isinstance(v, str) else f"{key}[{i}]"
            if not Path(str(p)).is_file():
                problems.append(f"{where}={str(p)!r}: no such file")
    return problems


def check_config(cfg, experiment: str | None = None, conf_dir: str | Path | None = None) -> None:
    """Raise ``ConfigError`` listing every problem of ``config_problems`` (nothing if the config is valid)."""
    problems = config_problems(cfg, experiment, conf_dir)
    if len(problems) == 1:
        raise ConfigError(f"invalid config: {problems[0]}")
    if problems:
        raise ConfigError("invalid config, {} problems:\n".format(len(problems))
                          + "\n".join(f"  - {p}" for p in problems))


def package_data(rel: str) -> str:
    """``${fabric_data:models/data/sim_library/base.pomdpx}``: a file shipped inside fabric_jax, as a path."""
    from importlib import resources

    return str(resources.files("fabric_jax").joinpath(*str(rel).split("/")))


def register() -> None:
    """Register the schemas and the ``fabric_data`` resolver (idempotent)."""
    from omegaconf import OmegaConf

    OmegaConf.register_new_resolver("fabric_data", package_data, replace=True)
    cs = ConfigStore.instance()
    cs.store(name="base_config", node=Config)
    for group, node in (
        ("model", ModelConf), ("humans", HumansConf), ("solver", SolverConf), ("library", LibraryConf),
        ("sim", SimConf), ("abps", AbpsConf), ("scenario", ScenarioConf), ("fit", FitConf),
        ("calibrate", CalibrateConf), ("fidelity", FidelityConf),
    ):
        cs.store(group=group, name=f"base_{group}", node=node)


register()
