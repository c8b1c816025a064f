"""The MJX backend's tasks side by side (``mjx_backend.rollout_pairs_parallel``): a task's result
depends only on its key and history, not on the batch it ran in, so another first guess (other
rounds, other batches) gives the same logs; ``train_abps`` with the MJX backend trains from them.
(That the side-by-side logs equal ``rollout_pairs``' sequential ones is tested on the event backend
in test_mjx_backend.py: the round logic and ``run_task`` are shared by both backends.)

Tiny: 3 library policies x 2 types x 3 tasks of at most 12 decisions on a short belt; one MJX
compile (the side-by-side batch of 18 tasks, one width).
"""

import dataclasses

import jax
import numpy as np
import pytest

from fabric_jax.abps.library import library_from_files
from fabric_jax.abps.training import train_abps
from fabric_jax.humans.model import known_types
from fabric_jax.sim import mjx_backend
from fabric_jax.sim.rollout import Scenario, pair_grid
from fabric_jax.sim.scene import SceneConfig
from test_abps_library import cheap_solve

SCENE = SceneConfig(belt_start=-0.4, belt_end=0.3, wait_time=4.0)
N_TASKS = 3
SC = Scenario(n_tasks=N_TASKS, max_steps=12, backend="mjx", scene=SCENE, log_steps=False, log_poses=False,
              task_ids=(0, 5, 11))
TYPE_IDS = [0, 15]


@pytest.fixture(scope="module")
def lib(reference_dir):
    d = reference_dir / "robot_models" / "sim_library"
    return library_from_files([d / "base.pomdpx", d / "policy3.pomdpx", d / "reactive.pomdpx"], solve_fn=cheap_solve)


@pytest.fixture(scope="module")
def traits():
    return np.asarray(known_types().traits)[TYPE_IDS]


@pytest.fixture(scope="module")
def grid(lib, traits):
    return pair_grid(lib.n_policies, len(TYPE_IDS))[:2]


def _run(lib, traits, grid, guess):
    sc = dataclasses.replace(SC, obs_model=lib.obs_model)
    return mjx_backend.rollout_pairs_parallel(jax.random.key(7), lib.robot_policies, traits, *grid, sc,
                                              small_fraction=1.0, guess=guess)


@pytest.fixture(scope="module")
def side_by_side(lib, traits, grid):
    return _run(lib, traits, grid, "robot")


def test_side_by_side_mjx_results_do_not_depend_on_the_batches(lib, traits, grid, side_by_side):
    steps, tasks, info = side_by_side
    n = len(grid[0]) * N_TASKS
    assert info["converged"] and 1 <= info["rounds"] <= N_TASKS and info["settled"][-1] == n
    steps_0, tasks_0, info_0 = _run(lib, traits, grid, "none")  # other n_r guesses, other rounds and batches
    assert info_0["converged"] and (info_0["tasks_run"] != info["tasks_run"] or info_0["settled"] != info["settled"])
    # the robot's grasps matter here: a wrong first guess had tasks re-run at other histories
    assert max(info["rounds"], info_0["rounds"]) >= 2
    for f in ("utility", "task_success", "n_steps", "warnings", "n_subtasks", "duration", "policy_id", "type_id"):
        np.testing.assert_array_equal(getattr(tasks_0, f), getattr(tasks, f), err_msg=f)
    for f in ("valid", "code6", "code9", "robot_action", "duration"):
        np.testing.assert_array_equal(getattr(steps_0, f), getattr(steps, f), err_msg=f)
    # the physics ran: decisions took several ticks, and the executed ticks cover the needed ones
    assert info["useful_ticks"] > steps.valid.sum() and info["executed_physics_steps"] >= info["useful_physics_steps"]


def test_train_abps_with_mjx_rolls_the_tasks_out_side_by_side(lib, traits, grid, side_by_side, monkeypatch):
    calls = []
    real = mjx_backend.rollout_pairs_parallel

    def recorder(key, robot_policies, humans, pid, tid, scenario, *args, **kw):
        calls.append((np.asarray(pid), np.asarray(tid), scenario))
        return real(key, robot_policies, humans, pid, tid, scenario, *args, **{**kw, "small_fraction": 1.0})

    monkeypatch.setattr(mjx_backend, "rollout_pairs_parallel", recorder)
    perf, obs, tt = train_abps(jax.random.key(7), lib, traits, scenario=SC, n_tasks=N_TASKS)
    assert len(calls) == 1
    np.testing.assert_array_equal(calls[0][0], grid[0])
    np.testing.assert_array_equal(calls[0][1], grid[1])
    assert calls[0][2].backend == "mjx"
    # the models come from those logs
    u = np.asarray(side_by_side[1].utility).reshape(lib.n_policies, len(TYPE_IDS), N_TASKS)
    np.testing.assert_allclose(np.asarray(perf.mu), u.mean(-1).T, rtol=1e-5, atol=1e-5)
    np.testing.assert_array_equal(np.sort(tt.utility.to_numpy()), np.sort(u.ravel()))


def test_train_abps_bounded_rounds_fit_the_models_from_that_run(lib, traits, grid, monkeypatch):
    """train_abps(max_rounds=N) (``abps.mjx_rounds``) stops the side-by-side rounds after N, unsettled
    tasks kept at their latest run, and fits the models from exactly those logs; other backends refuse it."""
    calls = []
    real = mjx_backend.rollout_pairs_parallel

    def recorder(*args, **kw):
        calls.append(kw)
        out = real(*args, **{**kw, "small_fraction": 1.0})
        calls.append(out)
        return out

    monkeypatch.setattr(mjx_backend, "rollout_pairs_parallel", recorder)
    perf, _, _ = train_abps(jax.random.key(7), lib, traits, scenario=SC, n_tasks=N_TASKS, max_rounds=1)
    assert calls[0]["max_rounds"] == 1 and calls[0]["check_fixed_point"] is False
    _, tasks, info = calls[1]
    assert info["rounds"] == 1
    u = np.asarray(tasks.utility).reshape(lib.n_policies, len(TYPE_IDS), N_TASKS)
    np.testing.assert_allclose(np.asarray(perf.mu), u.mean(-1).T, rtol=1e-5, atol=1e-5)
    with pytest.raises(ValueError, match="max_rounds"):
        train_abps(jax.random.key(7), lib, traits, scenario=dataclasses.replace(SC, backend="event"),
                   n_tasks=N_TASKS, max_rounds=1)
