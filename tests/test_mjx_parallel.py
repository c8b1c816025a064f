"""The MJX backend's tasks side by side (``mjx_backend.rollout_pairs_parallel``) give exactly the
sequential rollout's logs, and ``train_abps`` with the MJX backend trains from them.

Tiny: 3 library policies x 2 types x 3 tasks of at most 12 decisions on a short belt. One compile
of the sequential rollout (6 pairs) and one of the side-by-side batch (18 tasks, one width).
"""

import dataclasses

import jax
import numpy as np
import pytest

from fabric_jax.abps.library import library_from_files
from fabric_jax.abps.training import train_abps
from fabric_jax.humans.model import known_types
from fabric_jax.sim import mjx_backend
from fabric_jax.sim.rollout import Scenario, pair_grid, rollout_pairs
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


@pytest.fixture(scope="module")
def sequential(lib, traits, grid):
    sc = dataclasses.replace(SC, obs_model=lib.obs_model)
    steps, tasks = rollout_pairs(jax.random.key(7), lib.robot_policies, traits, *grid, sc)
    return jax.tree_util.tree_map(np.asarray, (steps, tasks))


@pytest.fixture(scope="module")
def side_by_side(lib, traits, grid):
    sc = dataclasses.replace(SC, obs_model=lib.obs_model)
    return mjx_backend.rollout_pairs_parallel(jax.random.key(7), lib.robot_policies, traits, *grid, sc,
                                              small_fraction=1.0)


def test_side_by_side_equals_the_sequential_mjx_rollout(sequential, side_by_side):
    (seq_steps, seq_tasks), (steps, tasks, info) = sequential, side_by_side
    assert info["converged"] and 1 <= info["rounds"] <= N_TASKS
    assert info["settled"][-1] == seq_tasks.utility.size
    for f in ("utility", "task_success", "n_steps", "warnings", "n_subtasks", "duration", "policy_id", "type_id"):
        np.testing.assert_array_equal(getattr(tasks, f), getattr(seq_tasks, f), err_msg=f)
    for f in ("valid", "code6", "code9", "robot_action"):
        np.testing.assert_array_equal(getattr(steps, f), getattr(seq_steps, f), err_msg=f)
    # the physics ran: decisions took several ticks, and the executed ticks cover the needed ones
    assert info["useful_ticks"] > seq_steps.valid.sum() and info["executed_physics_steps"] >= info["useful_physics_steps"]


def test_train_abps_with_mjx_rolls_the_tasks_out_side_by_side(lib, traits, grid, sequential, monkeypatch):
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
    # the models come from the same logs as the sequential MJX rollout's
    seq_tasks = sequential[1]
    u = np.asarray(seq_tasks.utility).reshape(lib.n_policies, len(TYPE_IDS), N_TASKS)
    np.testing.assert_allclose(np.asarray(perf.mu), u.mean(-1).T, rtol=1e-5, atol=1e-5)
    np.testing.assert_array_equal(np.sort(tt.utility.to_numpy()), np.sort(seq_tasks.utility.ravel()))
