"""Rollout and evaluation logs as pandas DataFrames (written as parquet by the pipeline).

- ``task_table(TaskLog, ids)``: one row per (pair, task) with every TaskLog field.
- ``step_table(StepLog, ids)``: one row per *valid* decision step, columns of the
  learning step-table schema (``fabric_jax.learning.data``): pair, task, subtask,
  step, robot_action, obs_class, true_state, plus code9, code6, human_action,
  human_state, reward, duration, the 9 observables ``obs_0..obs_8`` and the robot
  belief ``belief_0..belief_{S-1}``.
- ``evaluation_table(EvalLog, ...)``: one row per (method, seed, task).

``ids``: optional dict of per-pair columns (arrays of length n_pairs, e.g.
policy_id / type_id / seed) added to every row of that pair.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

__all__ = ["task_table", "step_table", "evaluation_table", "performance_table", "EVALUATION_COLUMNS",
           "SHORT_TERM_COLUMNS", "TASK_COLUMNS", "PERFORMANCE_COLUMNS"]

# the run-directory contract's columns (abps_models/tasks.parquet, performance.parquet,
# evaluate/evaluation.parquet, evaluate/short_term.parquet)
TASK_COLUMNS = ("pair", "task", "policy_id", "type_id", "policy", "type", "utility", "task_success",
                "success_rate", "human_success_rate", "human_contribution", "efficiency", "warnings", "duration",
                "n_steps", "n_subtasks", "estimation_accuracy", "truncated", "recovered")
PERFORMANCE_COLUMNS = ("policy_id", "policy", "type_id", "type", "mu", "sigma")
EVALUATION_COLUMNS = ("scenario", "method", "seed", "task", "true_type", "type_name", "policy_id", "policy",
                      "policy_changed", "switch", "utility", "oracle_utility", "regret", "regret_model",
                      "success_rate", "task_success", "human_success_rate", "human_contribution", "efficiency",
                      "warnings", "belief_true", "oracle_policy_id", "type_belief", "scores")
SHORT_TERM_COLUMNS = ("controller", "type_id", "type", "seed", "task", "task_success", "success_rate",
                      "human_success_rate", "human_contribution", "efficiency", "warnings", "utility", "duration")


def _per_pair(ids, n_pairs):
    out = {}
    for k, v in (ids or {}).items():
        a = np.asarray(v)
        if a.shape != (n_pairs,):
            raise ValueError(f"ids[{k!r}] has shape {a.shape}, expected ({n_pairs},) (one value per pair)")
        out[k] = a
    return out


def task_table(tasks, ids=None) -> pd.DataFrame:
    """TaskLog with leading axes (n_pairs, n_tasks) -> DataFrame, one row per (pair, task)."""
    u = np.asarray(tasks.utility)
    if u.ndim != 2:
        raise ValueError(f"task_table: TaskLog.utility has shape {u.shape}, expected (n_pairs, n_tasks)")
    n_p, n_t = u.shape
    cols = {"pair": np.repeat(np.arange(n_p), n_t), "task": np.tile(np.arange(n_t), n_p)}
    for k, v in _per_pair(ids, n_p).items():
        cols[k] = np.repeat(v, n_t)
    for k, v in tasks._asdict().items():
        if v is None:
            continue
        a = np.asarray(v)
        cols[k] = np.broadcast_to(a, (n_p, n_t)).ravel() if a.ndim <= 2 else a.reshape(n_p * n_t, -1).tolist()
    return pd.DataFrame(cols)


def step_table(steps, ids=None) -> pd.DataFrame:
    """StepLog with leading axes (n_pairs, n_tasks, max_steps) -> DataFrame of the valid steps.

    Needs a full step log (``Scenario.log_steps=True``).
    """
    valid = np.asarray(steps.valid)
    if valid.ndim != 3:
        raise ValueError(f"step_table: StepLog.valid has shape {valid.shape}, expected (n_pairs, n_tasks, max_steps)")
    if steps.robot_action is None:
        raise ValueError("step_table: the step log was recorded with log_steps=False (no actions/states)")
    n_p, n_t, n_s = valid.shape
    p, t, s = np.meshgrid(np.arange(n_p), np.arange(n_t), np.arange(n_s), indexing="ij")
    sel = valid.ravel()
    cols = {"pair": p.ravel()[sel], "task": t.ravel()[sel], "subtask": np.asarray(steps.subtask).ravel()[sel],
            "step": s.ravel()[sel]}
    for k, v in _per_pair(ids, n_p).items():
        cols[k] = np.broadcast_to(v[:, None, None], valid.shape).ravel()[sel]
    for k in ("robot_action", "obs_class", "true_state", "code9", "code6", "human_action", "human_state",
              "reward", "duration"):
        cols[k] = np.asarray(getattr(steps, k)).ravel()[sel]
    obs = np.asarray(steps.obs).reshape(-1, np.shape(steps.obs)[-1])[sel]
    for i in range(obs.shape[1]):
        cols[f"obs_{i}"] = obs[:, i]
    bel = np.asarray(steps.belief).reshape(-1, np.shape(steps.belief)[-1])[sel]
    for i in range(bel.shape[1]):
        cols[f"belief_{i}"] = bel[:, i]
    return pd.DataFrame(cols)


def evaluation_table(log, method: str, seeds=None, extra=None) -> pd.DataFrame:
    """An evaluation log (fields (n_seeds, n_tasks[, ...])) -> one row per (method, seed, task).

    Scalar-per-task fields become columns; ``belief`` (n_seeds, n_tasks, n_types) becomes
    ``belief_true`` (the belief on the true type, when the true type is known, else NaN)
    and ``belief_argmax``. extra: dict of constant columns (e.g. scenario name).
    """
    d = log._asdict() if hasattr(log, "_asdict") else dict(log)
    u = np.asarray(d["utility"])
    n_s, n_t = u.shape
    seeds = np.arange(n_s) if seeds is None else np.asarray(seeds)
    cols = {"method": np.full(n_s * n_t, method, dtype=object), "seed": np.repeat(seeds, n_t),
            "task": np.tile(np.arange(n_t), n_s)}
    for k, v in (extra or {}).items():
        cols[k] = np.full(n_s * n_t, v, dtype=object if isinstance(v, str) else None)
    for k, v in d.items():
        if v is None:
            continue
        a = np.asarray(v)
        if k == "belief":
            tt = np.asarray(d["true_type"])
            idx = np.clip(tt, 0, a.shape[-1] - 1)
            bt = np.take_along_axis(a, idx[..., None], -1)[..., 0]
            cols["belief_true"] = np.where(tt >= 0, bt, np.nan).ravel()
            cols["belief_argmax"] = a.argmax(-1).ravel()
            continue
        if a.shape[:2] != (n_s, n_t) or a.ndim != 2:
            continue
        cols[k] = a.ravel()
    return pd.DataFrame(cols)


def performance_table(perf, policy_names, type_names) -> pd.DataFrame:
    """A PerformanceModel ([n_types, n_policies] mu, sigma) -> one row per (type, policy), PERFORMANCE_COLUMNS."""
    mu, sg = np.asarray(perf.mu, np.float64), np.asarray(perf.sigma, np.float64)
    n_t, n_p = mu.shape
    if len(policy_names) != n_p or len(type_names) != n_t:
        raise ValueError(f"performance_table: {len(policy_names)} policy names / {len(type_names)} type names "
                         f"for a model of {n_p} policies x {n_t} types")
    ti, pi = np.meshgrid(np.arange(n_t), np.arange(n_p), indexing="ij")
    return pd.DataFrame({"policy_id": pi.ravel(), "policy": np.asarray(policy_names, object)[pi.ravel()],
                         "type_id": ti.ravel(), "type": np.asarray(type_names, object)[ti.ravel()],
                         "mu": mu.ravel(), "sigma": sg.ravel()})
