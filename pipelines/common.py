"""Building the library's objects from a resolved config (shared by the stages)."""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
from omegaconf import DictConfig

log = logging.getLogger("fabric_jax.pipeline")


def stage_key(cfg: DictConfig, stage: str):
    """A PRNG key per (seed, stage): stages are reproducible and independent of each other."""
    import jax
    import zlib

    return jax.random.fold_in(jax.random.PRNGKey(int(cfg.seed)), zlib.crc32(stage.encode()) & 0x7FFFFFFF)


def base_model(cfg: DictConfig):
    """The base A-POMDP: a fitted model, a model file, or a built-in."""
    from fabric_jax.models.io import load_model
    from fabric_jax.models.library import base_apomdp

    src = cfg.model.get("fitted") or cfg.model.get("path")
    if src:
        return load_model(Path(src))
    return base_apomdp(cfg.model.name)


def pbvi_config(cfg: DictConfig):
    from fabric_jax.solvers.pbvi import PBVIConfig

    s = cfg.solver
    mem = s.get("memory_limit")
    return PBVIConfig(n_beliefs=int(s.n_beliefs), n_alphas=int(s.n_alphas), max_iter=int(s.max_iter), tol=float(s.tol),
                      upper=str(s.get("upper", "fib")), grid=int(s.get("grid", 0)), memory_limit=None if mem is None else float(mem))


def human_config(cfg: DictConfig):
    """The humans' ``HumanConfig`` from ``cfg.humans``; the simulation study's humans follow the original
    simulator's sampler (``MC_SAMPLER_RULES``, as ``fabric_jax.sim.study.simulation_scenario`` gives them)."""
    from fabric_jax.humans.model import MC_SAMPLER_RULES, HumanConfig, Rules

    h = cfg.humans
    sampler = str(cfg.sim.get("setting", "user_study")) == "simulation_study"
    return HumanConfig(rules=MC_SAMPLER_RULES if sampler else Rules(), temperature=float(h.temperature),
                       epsilon=float(h.epsilon), fatigue=bool(h.responsive), annoyance=bool(h.responsive),
                       horizon=int(h.get("horizon", 0)), leaf=str(h.get("leaf", "random")),
                       belief_weight=float(h.get("belief_weight", 0.0)),
                       action_prior=None if h.get("action_prior") is None else float(h.action_prior))


def scenario(cfg: DictConfig, n_tasks: int, log_steps: bool = True):
    from fabric_jax.sim.rollout import Scenario
    from fabric_jax.sim.scene import SceneConfig
    from fabric_jax.sim.tasks import default_task_config

    setting = str(cfg.sim.get("setting", "user_study"))
    base = default_task_config()
    if setting == "simulation_study":  # one package per task (fabric_jax.sim.study)
        from fabric_jax.sim.study import simulation_task_config

        base = simulation_task_config()
    tc = base.replace(same_action_timeout=float(cfg.sim.same_action_timeout),
                      decision_latency=float(cfg.sim.decision_latency))
    obs_model = "simulation" if cfg.model.name == "simulation" else "user_study"
    n_sub = int(cfg.sim.get("physics_substeps", 10))
    physics = dict(solver=str(cfg.sim.get("physics_solver", "Newton")), n_substeps=n_sub,
                   timestep=SceneConfig().control_dt / n_sub, contact=str(cfg.sim.get("physics_contact", "mujoco")))
    if setting == "simulation_study":
        physics["tray_x"] = (0.0,)  # one storage tray
    return Scenario(scene=SceneConfig(**physics), n_tasks=int(n_tasks), max_steps=int(cfg.sim.max_steps_per_task),
                    recognition_accuracy=float(cfg.sim.recognition_accuracy), task_config=tc,
                    obs_model=obs_model, backend=str(cfg.sim.backend), human_config=human_config(cfg),
                    log_steps=log_steps, setting=setting)


def event_params(cfg: DictConfig):
    """The world's ``EnvParams``: ``sim.env_params`` (a JSON file), else the setting's default
    (``fabric_jax.sim.study.setting_env_params``: the shipped calibration, else hand-set), with the
    durations of ``sim.calibration`` (event-backend durations fitted to MJX runs) when given."""
    from fabric_jax.sim.event import load_calibration
    from fabric_jax.sim.params import load_env_params
    from fabric_jax.sim.study import setting_env_params

    sc = scenario(cfg, n_tasks=1)
    env = setting_env_params(str(cfg.sim.get("setting", "user_study")), sc)
    if cfg.sim.get("env_params"):
        env = load_env_params(cfg.sim.env_params, base=env)
    if cfg.sim.get("calibration"):
        env = env.replace(event=load_calibration(cfg.sim.calibration))
    return env


def save_npz(path: Path, **arrays) -> None:
    np.savez(path, **{k: np.asarray(v) for k, v in arrays.items()})


def load_npz(path: Path) -> dict:
    with np.load(path, allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


def read_types(humans_dir: Path, kind: str | None = None):
    """(traits (n, 4) float32, names, type_ids) of the humans stage, optionally one kind only."""
    z = load_npz(humans_dir / "humans.npz")
    kinds = np.asarray(z["kinds"]).astype(str)
    sel = np.arange(len(kinds)) if kind is None else np.flatnonzero(kinds == kind)
    return np.asarray(z["traits"], np.float32)[sel], [str(n) for n in np.asarray(z["names"])[sel]], sel


def progress(ctx, total: int, desc: str):
    """A tqdm bar on a terminal, whole log lines otherwise (``pipelines.progress``; off with ``progress=false``)."""
    from pipelines.progress import Progress

    return Progress(total, desc, enabled=ctx.progress)


# --------------------------------------------------------------------------- devices


def multi_device() -> bool:
    """True when more than one local device is visible: the stages then shard their batch axes."""
    import jax

    return jax.local_device_count() > 1


def solve_fn(cfg):
    """The library's batch solver: sharded over the devices when there are several, else None (default)."""
    if not multi_device():
        return None
    from fabric_jax.scale.sharding import sharded_solve

    import jax

    pc = pbvi_config(cfg)

    def solve(models, key):
        n = int(np.shape(models.T)[0])
        per_device = -(-n // jax.local_device_count())
        return sharded_solve(models, pc, key, chunk=min(SOLVE_CHUNK, per_device))

    return solve


SOLVE_CHUNK = 256  # models per device step: bounds the solver's memory, results independent of device count


def train_fn():
    """``train_abps``, or its sharded form on several devices (same results)."""
    if not multi_device():
        from fabric_jax.abps.training import train_abps

        return train_abps
    from fabric_jax.scale.sharding import sharded_train_abps

    return sharded_train_abps
