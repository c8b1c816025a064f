"""Training the ABPS models from rollouts of every (library policy, human type) pair.

``train_abps`` rolls out the full grid (paper scale: 20 policies x 16 types x 90
sequential tasks, one jitted program; with the MJX backend the tasks of every pair run side by
side, ``mjx_backend.rollout_pairs_parallel``, the same logs in a few rounds), then fits

- the performance model P(U | tau, pi) from the per-task discounted utilities
  (``fit_performance``: "gaussian" or "ecdf"),
- the observation model P(code | tau, pi) from every valid step's code
  (``fit_observation_model``: ``obs_code="code6"`` (64 codes, the original) or
  ``"code9"`` (512)), additively smoothed.

Types: traits (n, 4) (e.g. ``known_types().traits``), a ``HumanType``, or a stacked
``TableType`` (reference POMDPX human MDPs, ``library.types_from_files``).
"""

from __future__ import annotations

import dataclasses
import logging

import numpy as np

from fabric_jax.abps.library import Library, check_library
from fabric_jax.abps.observation_model import ObservationModel, check_models, fit_observation_model
from fabric_jax.abps.performance import fit_performance
from fabric_jax.abps.tables import TASK_COLUMNS, task_table
from fabric_jax.humans.model import HumanType, TableType
from fabric_jax.sim.rollout import Scenario, n_humans, pair_grid, rollout

log = logging.getLogger("fabric_jax.abps.training")

__all__ = ["train_abps", "training_setup", "fit_grid", "types_array", "OBS_CODES"]

OBS_CODES = {"code6": 64, "code9": 512}


def types_array(types):
    """traits (n, 4) float array, or the TableType itself."""
    if isinstance(types, TableType):
        return types
    if isinstance(types, HumanType):
        return np.asarray(types.traits, np.float32)
    return np.asarray(types, np.float32)


def training_setup(library: Library, types, scenario: Scenario | None, n_tasks, perf_kind: str, obs_code: str,
                   return_logs: bool, type_names=None, caller: str = "train_abps"):
    """Check the arguments of a training run; return (humans, type names, training Scenario).

    Shared by ``train_abps`` and its sharded/distributed forms (``fabric_jax.scale``); ``caller``
    names the function in the error messages.
    """
    if obs_code not in OBS_CODES:
        raise ValueError(f"{caller}: obs_code must be one of {tuple(OBS_CODES)}, got {obs_code!r}")
    if perf_kind not in ("gaussian", "ecdf"):
        raise ValueError(f"{caller}: perf_kind must be 'gaussian' or 'ecdf', got {perf_kind!r}")
    if not isinstance(n_tasks, (int, np.integer)) or isinstance(n_tasks, bool) or n_tasks < 1:
        raise ValueError(f"{caller}: n_tasks must be a positive integer, got {n_tasks!r}")
    check_library(library)
    humans = types_array(types)
    if not isinstance(humans, TableType):
        if humans.ndim != 2 or humans.shape[-1] != 4:
            raise ValueError(f"{caller}: types must be traits (n_types, 4), got shape {humans.shape}")
        ok = np.isfinite(humans) & (humans >= 0) & (humans <= 1)
        if not np.all(ok):
            bad = tuple(np.argwhere(~ok)[0])
            raise ValueError(f"{caller}: types[{bad[0]}, {bad[1]}] = {humans[bad]} is not a trait in [0, 1]")
    n_t = n_humans(humans)
    names = tuple(type_names) if type_names is not None else tuple(getattr(types, "names", ()) or ())
    if names and len(names) != n_t:
        raise ValueError(f"{caller}: {len(names)} type names for {n_t} types")
    sc = dataclasses.replace(Scenario() if scenario is None else scenario, n_tasks=int(n_tasks),
                             obs_model=library.obs_model, log_steps=bool(return_logs))
    return humans, names, sc


def fit_grid(library: Library, n_types: int, type_names, tasks, obs: ObservationModel, n_tasks: int,
             perf_kind: str = "gaussian", sigma_floor: float = 1e-3):
    """The performance model and the task table from the grid's TaskLog (policy-major pairs,
    leading axis n_policies * n_types), checked against the observation model ``obs``.

    Returns (PerformanceModel, obs, task table with ``TASK_COLUMNS``).
    """
    n_t, n_p = int(n_types), library.n_policies
    u = np.asarray(tasks.utility).reshape(n_p, n_t, int(n_tasks))
    perf = fit_performance(u, kind=perf_kind, sigma_floor=sigma_floor)
    check_models(perf, obs)
    tt = task_table(tasks)
    tt["policy"] = np.asarray(library.names, object)[tt.policy_id.to_numpy()]
    tnames = np.asarray(type_names if type_names else [str(i) for i in range(n_t)], object)
    tt["type"] = tnames[tt.type_id.to_numpy()]
    return perf, obs, tt[list(TASK_COLUMNS)]


def train_abps(key, library: Library, types, scenario: Scenario | None = None, n_tasks: int = 90,
               perf_kind: str = "gaussian", obs_code: str = "code6", smoothing: float = 1.0,
               sigma_floor: float = 1e-3, return_logs: bool = False, type_names=None,
               max_rounds: int | None = None):
    """Roll out every (policy, type) pair for ``n_tasks`` tasks and fit both ABPS models.

    type_names: names of the types (default: ``types.names`` if it has them, else the ids).
    max_rounds (MJX only): None runs the side-by-side rounds to the fixed point (the logs of the tasks
    one after another); N stops after N rounds, tasks still unsettled keeping their run at the history
    the last round implied (``rollout_pairs_parallel(check_fixed_point=False)``: statistically the same).
    Returns (PerformanceModel [n_types, n_policies], ObservationModel [n_policies, n_types,
    n_codes], task table DataFrame with the contract's ``TASK_COLUMNS``); with
    ``return_logs`` also the raw (StepLog, TaskLog), leading axis the pairs (policy-major).
    """
    humans, names, sc = training_setup(library, types, scenario, n_tasks, perf_kind, obs_code, return_logs,
                                       type_names)
    n_t, n_p = n_humans(humans), library.n_policies
    if max_rounds is not None and (sc.backend != "mjx" or int(max_rounds) < 1):
        raise ValueError(f"train_abps: max_rounds={max_rounds!r} needs the mjx backend and N >= 1 (the {sc.backend} "
                         "backend runs each pair's tasks one after another)")
    if sc.backend == "mjx":  # the tasks of every pair side by side: the same logs, a few rounds deep
        from fabric_jax.sim.mjx_backend import rollout_pairs_parallel

        pid, tid, _ = pair_grid(n_p, n_t)
        rounds = {} if max_rounds is None else dict(max_rounds=int(max_rounds), check_fixed_point=False)
        steps, tasks, info = rollout_pairs_parallel(key, library.robot_policies, humans, pid, tid, sc, **rounds)
        n_all = len(pid) * sc.n_tasks
        log.info("train_abps: MJX grid of %d tasks in %d rounds (settled after each: %s; %d kept at the history the "
                 "last round implied)", n_all, info["rounds"], info["settled"], n_all - info["settled"][-1])
    else:
        steps, tasks, _ = rollout(key, library.robot_policies, humans, sc)
    # grid order is policy-major: reshape to [n_policies, n_types, ...]
    codes = np.asarray(getattr(steps, obs_code)).reshape(n_p, n_t, -1)
    mask = np.asarray(steps.valid).reshape(n_p, n_t, -1)
    obs = fit_observation_model(codes, mask, n_codes=OBS_CODES[obs_code], smoothing=smoothing)
    perf, obs, tt = fit_grid(library, n_t, names, tasks, obs, sc.n_tasks, perf_kind, sigma_floor)
    if return_logs:
        return perf, obs, tt, (steps, tasks)
    return perf, obs, tt
