"""Batched rollouts over sequential tasks with the event backend: shapes, reproducibility, no NaN, controllers."""

import jax
import numpy as np
import pytest

from fabric_jax.humans.model import known_types, sample_types
from fabric_jax.sim import controllers as ctl
from fabric_jax.sim.rollout import Scenario, ScenarioError, rollout, rollout_pairs
from tests.cheap_policy import controller_library

SC = Scenario(n_tasks=2, max_steps=48)


@pytest.fixture(scope="module")
def library():
    return controller_library()


@pytest.fixture(scope="module")
def result(library):
    return rollout(jax.random.key(0), library, known_types().traits, SC)


def test_grid_shapes_and_ids(result):
    steps, tasks, (pid, tid, seed) = result
    assert tasks.utility.shape == (3 * 16, SC.n_tasks)
    assert steps.obs.shape == (48, SC.n_tasks, SC.max_steps, 9)
    np.testing.assert_array_equal(np.asarray(tasks.policy_id)[:, 0], pid)
    np.testing.assert_array_equal(np.asarray(tasks.type_id)[:, 0], tid)


def test_reproducible_per_key(library, result):
    again = rollout(jax.random.key(0), library, known_types().traits, SC)
    np.testing.assert_array_equal(np.asarray(again[1].utility), np.asarray(result[1].utility))
    other = rollout(jax.random.key(1), library, known_types().traits, SC)
    assert not np.array_equal(np.asarray(other[1].utility), np.asarray(result[1].utility))


def test_no_robot_never_acts_and_reactive_takes_over(result):
    steps, tasks, (pid, _, _) = result
    ra = np.asarray(steps.robot_action)
    valid = np.asarray(steps.valid)
    assert np.all(ra[pid == ctl.NONE][valid[pid == ctl.NONE]] == ctl.IDLE)
    assert np.any(ra[pid == ctl.REACTIVE][valid[pid == ctl.REACTIVE]] == ctl.GRASP)


def test_task_metrics_consistent(result):
    steps, tasks, _ = result
    t = {k: np.asarray(v) for k, v in tasks._asdict().items()}
    assert np.all((t["success_rate"] >= 0) & (t["success_rate"] <= 1))
    assert np.all((t["human_contribution"] >= 0) & (t["human_contribution"] <= 1))
    np.testing.assert_allclose(t["efficiency"], t["success_rate"] * t["human_contribution"], rtol=1e-6)
    assert np.all(t["n_subtasks"] <= 10)
    # utility = discounted sum of the logged rewards
    r = np.asarray(steps.reward)
    disc = 0.98 ** np.arange(SC.max_steps)
    np.testing.assert_allclose(t["utility"], (r * disc).sum(-1), rtol=1e-4, atol=1e-4)
    # warnings are the logged warning gestures of the human (true action, not recognised)
    ha = np.asarray(steps.human_action)
    np.testing.assert_array_equal(t["warnings"], ((ha == 4) & np.asarray(steps.valid)).sum(-1))


def test_no_nan_in_1000_pairs(library):
    types = sample_types(jax.random.key(3), 125)
    pid = np.repeat(np.arange(3, dtype=np.int32), 334)[:1000]
    tid = np.tile(np.arange(125, dtype=np.int32), 8)[:1000]
    steps, tasks = rollout_pairs(jax.random.key(4), library, types.traits, pid, tid, Scenario(n_tasks=1, max_steps=48))
    for leaf in jax.tree_util.tree_leaves((steps, tasks)):
        a = np.asarray(leaf)
        if np.issubdtype(a.dtype, np.floating):
            assert np.all(np.isfinite(a))
    assert np.asarray(tasks.utility).shape == (1000, 1)


@pytest.mark.parametrize("kw, field", [
    (dict(n_tasks=0), "n_tasks"), (dict(gamma=1.5), "gamma"), (dict(recognition_accuracy=-0.1), "recognition_accuracy"),
    (dict(task_ids=(99,)), "task_ids[0]"), (dict(backend="morse"), "backend"),
])
def test_bad_scenarios_name_the_field(kw, field):
    with pytest.raises(ScenarioError, match=rf"field '{field.replace('[', '[[]')}'"):
        Scenario(**kw)


def test_mismatched_batch_refused(library):
    with pytest.raises(ScenarioError, match="policy_ids out of range"):
        rollout_pairs(jax.random.key(0), library, known_types().traits, np.array([5]), np.array([0]), SC)
    with pytest.raises(ScenarioError, match="differ in shape"):
        rollout_pairs(jax.random.key(0), library, known_types().traits, np.array([0, 1]), np.array([0]), SC)
