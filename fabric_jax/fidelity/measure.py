"""Measuring a simulated study: the grid of (policy, type) rollouts reduced to the fidelity quantities.

``simulate_grid(key, library, types, scenario, n_seeds, env_params)`` rolls out every
(library policy, type, seed) for ``scenario.n_tasks`` tasks and returns ``GridStats``:
code-6 histograms [P, T, 64] as the original built its observation model
(``metrics.task_code_histograms``: the mean over tasks of each task's histogram of its recorded steps),
mean discounted task utility mu [T, P] (the original's ``mu_model`` layout), its std, the task success rate [P, T] and the
robot's grasp share of decision steps [P, T].

``simulation_task_config()`` is the simulation study's task: one package per task (success when
it is inspected and stored, failure when it is lost); ``fabric_jax.sim.study`` has the packaged study itself.
"""

from __future__ import annotations

import dataclasses
from typing import Any, NamedTuple

import jax
import numpy as np

from fabric_jax.fidelity.metrics import task_code_histograms
from fabric_jax.sim import controllers as ctl
from fabric_jax.sim.rollout import Scenario, n_humans, rollout
from fabric_jax.sim.study import RECORDED_FROM
from fabric_jax.sim.tasks import TaskConfig, default_task_config

__all__ = ["GridStats", "simulate_grid", "grid_stats", "simulation_task_config"]


class GridStats(NamedTuple):
    """hist: [P, T, 64]; mu, std: [T, P] discounted task utility; success: [P, T] task success rate;
    grasp_rate: [P, T] share of decision steps in which the robot grasped; steps: [P, T] mean decision
    steps per task; human_success: [P, T] mean human placement success rate."""

    hist: Any
    mu: Any
    std: Any
    success: Any
    grasp_rate: Any
    steps: Any
    human_success: Any


def simulation_task_config(base: TaskConfig | None = None) -> TaskConfig:
    """One package (subtask) per task: success at 1, fail at 1 (the original simulation study)."""
    b = default_task_config() if base is None else base
    return b.replace(n_subtasks=1, global_success=1, global_fail=1, colour_order=b.colour_order[:1],
                     rules=tuple(r[:1] for r in b.rules))


def grid_stats(steps, tasks, n_policies: int, n_types: int, n_seeds: int = 1) -> GridStats:
    """Reduce a policy-major grid's (StepLog, TaskLog) (leading axis P*T*S pairs) to ``GridStats``."""
    P, T, S = int(n_policies), int(n_types), int(n_seeds)
    code = np.asarray(steps.code6)
    code = code.reshape((P, T, -1) + code.shape[-1:])  # [P, T, seeds x tasks, steps]
    valid = np.asarray(steps.valid).reshape(code.shape)
    hist = task_code_histograms(code, valid, recorded_from=RECORDED_FROM)
    valid = valid.reshape(P, T, -1)
    u = np.asarray(tasks.utility, np.float64).reshape(P, T, -1)
    succ = np.asarray(tasks.task_success, np.float64).reshape(P, T, -1).mean(-1)
    nst = np.asarray(tasks.n_steps, np.float64).reshape(P, T, -1).mean(-1)
    hsr = np.asarray(tasks.human_success_rate, np.float64).reshape(P, T, -1).mean(-1)
    if steps.robot_action is not None:
        ra = np.asarray(steps.robot_action).reshape(P, T, -1)
        grasp = ((ra == ctl.GRASP) & valid).sum(-1) / np.maximum(valid.sum(-1), 1)
    else:
        grasp = np.full((P, T), np.nan)
    return GridStats(hist=hist, mu=u.mean(-1).T, std=u.std(-1).T, success=succ, grasp_rate=grasp, steps=nst,
                     human_success=hsr)


def simulate_grid(key, library, types, scenario: Scenario, n_seeds: int = 1, env_params=None) -> GridStats:
    """Every (policy, type, seed) of ``library`` x ``types`` for ``scenario.n_tasks`` tasks -> ``GridStats``
    (env_params: the world, an ``EnvParams``; default the scenario's defaults)."""
    sc = dataclasses.replace(scenario, obs_model=library.obs_model, log_steps=True)
    steps, tasks, _ = rollout(key, library.robot_policies, types, sc, n_seeds=n_seeds, env_params=env_params)
    steps = jax.device_get(steps)
    return grid_stats(steps, tasks, library.n_policies, n_humans(types), n_seeds)
