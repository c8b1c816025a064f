"""Training the ABPS models from the (policy, type) rollout grid, and the parquet tables built from it."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fabric_jax.abps.library import LibraryError, library_from_files
from fabric_jax.abps.tables import (PERFORMANCE_COLUMNS, TASK_COLUMNS, evaluation_table, performance_table,
                                    step_table, task_table)
from fabric_jax.abps.training import train_abps
from fabric_jax.humans.model import known_types
from fabric_jax.sim.rollout import Scenario
from test_abps_library import cheap_solve

SC = Scenario(max_steps=24)
N_TASKS = 2
TYPE_IDS = [0, 9, 15]


@pytest.fixture(scope="module")
def lib(reference_dir):
    d = reference_dir / "robot_models" / "sim_library"
    return library_from_files([d / "base.pomdpx", d / "policy3.pomdpx", d / "reactive.pomdpx"], solve_fn=cheap_solve)


@pytest.fixture(scope="module")
def types():
    kt = known_types()
    return np.asarray(kt.traits)[TYPE_IDS], tuple(kt.names[i] for i in TYPE_IDS)


@pytest.fixture(scope="module")
def trained(lib, types):
    traits, names = types
    return train_abps(jax.random.key(0), lib, traits, scenario=SC, n_tasks=N_TASKS, return_logs=True,
                      type_names=names)


def test_models_have_the_grid_shape_and_are_valid(trained, lib):
    perf, obs, tt, _ = trained
    assert perf.mu.shape == (3, lib.n_policies) and perf.sigma.shape == (3, lib.n_policies)
    assert obs.log_probs.shape == (lib.n_policies, 3, 64)
    np.testing.assert_allclose(np.asarray(jax.scipy.special.logsumexp(obs.log_probs, -1)), 0.0, atol=1e-5)
    assert np.all(np.asarray(perf.sigma) > 0)


def test_task_table_follows_the_contract_and_the_model_is_its_mean(trained, lib, types):
    perf, _, tt, _ = trained
    assert list(tt.columns) == list(TASK_COLUMNS)
    assert len(tt) == lib.n_policies * 3 * N_TASKS
    assert set(tt.policy) == set(lib.names) and set(tt.type) == set(types[1])
    # the performance model is the per-(type, policy) mean (ddof=1 std) of the task utilities
    g = tt.groupby(["type_id", "policy_id"]).utility
    np.testing.assert_allclose(np.asarray(perf.mu), g.mean().unstack().to_numpy(), rtol=1e-5, atol=1e-4)
    np.testing.assert_allclose(np.asarray(perf.sigma), np.maximum(g.std(ddof=1).unstack().to_numpy(), 1e-3),
                               rtol=1e-4, atol=1e-4)


def test_observation_model_is_the_smoothed_code_histogram(trained, lib):
    _, obs, _, (steps, _) = trained
    codes = np.asarray(steps.code6).reshape(lib.n_policies, 3, -1)
    valid = np.asarray(steps.valid).reshape(lib.n_policies, 3, -1)
    p, t = 1, 2
    hist = np.bincount(codes[p, t][valid[p, t]], minlength=64) + 1.0
    np.testing.assert_allclose(np.exp(np.asarray(obs.log_probs[p, t])), hist / hist.sum(), rtol=1e-5)


def test_training_is_reproducible_and_the_options_work(trained, lib, types):
    perf, obs, _, _ = trained
    again = train_abps(jax.random.key(0), lib, types[0], scenario=SC, n_tasks=N_TASKS, return_logs=True)
    np.testing.assert_array_equal(np.asarray(again[0].mu), np.asarray(perf.mu))
    assert list(again[2].type) == [str(i) for i in again[2].type_id]  # no names given: ids
    p9, o9, _, _ = train_abps(jax.random.key(0), lib, types[0], scenario=SC, n_tasks=N_TASKS, return_logs=True,
                              obs_code="code9", perf_kind="ecdf")
    assert o9.log_probs.shape == (lib.n_policies, 3, 512)
    assert p9.kind == "ecdf" and p9.samples.shape[:2] == (3, lib.n_policies)
    np.testing.assert_allclose(np.asarray(p9.mu), np.asarray(perf.mu), rtol=1e-5, atol=1e-4)


@pytest.mark.parametrize("kw, msg", [
    (dict(obs_code="code7"), "obs_code"),
    (dict(perf_kind="beta"), "perf_kind"),
    (dict(n_tasks=0), "n_tasks"),
    (dict(type_names=("a",)), "type names"),
])
def test_bad_training_arguments_are_refused(lib, types, kw, msg):
    args = dict(scenario=SC, n_tasks=N_TASKS)
    args.update(kw)
    with pytest.raises(ValueError, match=msg):
        train_abps(jax.random.key(0), lib, types[0], **args)


def test_bad_types_and_nan_library_are_refused(lib, types):
    bad = np.array(types[0])
    bad[1, 2] = np.nan
    with pytest.raises(ValueError, match=r"types\[1, 2\]"):
        train_abps(jax.random.key(0), lib, bad, scenario=SC, n_tasks=N_TASKS)
    with pytest.raises(ValueError, match=r"\(n_types, 4\)"):
        train_abps(jax.random.key(0), lib, np.zeros((3, 3)), scenario=SC, n_tasks=N_TASKS)
    nan_lib = dataclasses.replace(lib, policies=lib.policies.replace(lower=lib.policies.lower.at[0].set(jnp.nan)))
    with pytest.raises(LibraryError, match="NaN lower"):
        train_abps(jax.random.key(0), nan_lib, types[0], scenario=SC, n_tasks=N_TASKS)


def test_step_and_performance_tables(trained, lib, types):
    perf, _, tt, (steps, tasks) = trained
    st = step_table(steps, ids={"policy_id": np.repeat(np.arange(lib.n_policies), 3)})
    assert len(st) == int(np.asarray(steps.valid).sum())
    for c in ("pair", "task", "subtask", "step", "robot_action", "obs_class", "true_state", "code6", "obs_0",
              "belief_0", "policy_id"):
        assert c in st.columns
    assert (st.groupby(["pair", "task"]).size().to_numpy() == tt.n_steps.to_numpy()).all()
    pt = performance_table(perf, lib.names, types[1])
    assert list(pt.columns) == list(PERFORMANCE_COLUMNS) and len(pt) == 3 * lib.n_policies
    row = pt[(pt.policy_id == 1) & (pt.type_id == 2)].iloc[0]
    assert row.mu == pytest.approx(float(perf.mu[2, 1])) and row.policy == lib.names[1]
    with pytest.raises(ValueError, match="one value per pair"):
        task_table(tasks, ids={"seed": np.zeros(2)})
    with pytest.raises(ValueError, match="policy names"):
        performance_table(perf, lib.names[:2], types[1])


def test_evaluation_table_belief_true():
    log = {"utility": np.zeros((2, 3)), "true_type": np.array([[0, 1, -1], [2, 2, 2]]),
           "belief": np.tile(np.array([0.2, 0.3, 0.5]), (2, 3, 1))}
    df = evaluation_table(log, "ei", extra={"scenario": "known"})
    assert len(df) == 6 and (df.method == "ei").all() and (df.scenario == "known").all()
    np.testing.assert_allclose(df.belief_true.to_numpy(), [0.2, 0.3, np.nan, 0.5, 0.5, 0.5])
