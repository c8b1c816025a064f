"""ABPS type belief: log-space Bayes update, hazard (forgetting), collapse recovery, bad codes."""

import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fabric_jax.abps.observation_model import ObservationModel, load_original_models
from fabric_jax.abps.type_belief import (
    apply_hazard,
    belief_from_prefix,
    type_belief_update,
    uniform_log_belief,
)


@pytest.fixture(scope="module")
def sim(reference_dir):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return load_original_models(reference_dir / "abps" / "sim_exp4_7000t.mat")


def _probs(sim):
    p = sim.raw_observation_model
    return p / p.sum(-1, keepdims=True)


def _sample(sim, rng, policy, type_, n):
    return rng.choice(64, size=n, p=_probs(sim)[policy, type_])


def _np_log_update(sim, logb, policy, codes):
    lp = np.log(_probs(sim))[policy][:, codes].sum(-1)
    x = logb + lp
    x = x - x.max()
    return x - np.log(np.exp(x).sum())


def test_update_matches_float64_log_space_on_a_long_task_where_raw_products_underflow(sim):
    rng = np.random.default_rng(0)
    codes = _sample(sim, rng, 0, 2, 10_000)
    raw = np.prod(_probs(sim)[0][:, codes], axis=-1)  # the original's raw product
    assert np.all(raw == 0.0)  # underflows for every type: the original would divide 0 by 0
    lb, info = type_belief_update(sim.obs, uniform_log_belief(10), 0, codes)
    b = np.exp(np.asarray(lb))
    assert np.all(np.isfinite(np.asarray(lb))) and b.sum() == pytest.approx(1.0, abs=1e-5)
    assert int(np.argmax(b)) == 2 and not bool(info.recovered) and int(info.n_steps) == 10_000
    ref = np.exp(_np_log_update(sim, np.log(np.full(10, 0.1)), 0, codes))
    np.testing.assert_allclose(b, ref, atol=1e-5)
    assert np.all(np.isfinite(np.asarray(info.log_likelihood)))


def test_masked_steps_carry_no_evidence_and_segments_fold_like_the_prefix(sim):
    rng = np.random.default_rng(1)
    codes = _sample(sim, rng, 3, 5, 60)
    pols = np.repeat([3, 7, 1], 20)
    lb0 = uniform_log_belief(10)
    full, _ = type_belief_update(sim.obs, lb0, pols, codes)
    lb = lb0
    for s in range(3):
        lb, _ = type_belief_update(sim.obs, lb, pols[20 * s], codes[20 * s : 20 * (s + 1)])
    np.testing.assert_allclose(np.exp(np.asarray(lb)), np.exp(np.asarray(full)), atol=1e-5)
    pre, info = belief_from_prefix(sim.obs, lb0, pols, codes, None, 20)
    first, _ = type_belief_update(sim.obs, lb0, 3, codes[:20])
    assert int(info.n_steps) == 20
    np.testing.assert_allclose(np.asarray(pre), np.asarray(first), atol=1e-5)
    none, _ = type_belief_update(sim.obs, lb0, 3, codes, np.zeros(60, bool))
    np.testing.assert_allclose(np.asarray(none), np.asarray(lb0), atol=1e-6)


def _tasks_to_recognise(sim, hazard, rng):
    lb = uniform_log_belief(10)
    for _ in range(10):  # a long stretch with type 2 under policy 0
        lb, _ = type_belief_update(sim.obs, lb, 0, _sample(sim, rng, 0, 2, 40), hazard=hazard)
    assert int(np.argmax(np.asarray(lb))) == 2
    for k in range(1, 41):  # then a new human of type 9 arrives
        lb, _ = type_belief_update(sim.obs, lb, 0, _sample(sim, rng, 0, 9, 40), hazard=hazard)
        if int(np.argmax(np.asarray(lb))) == 9:
            return k
    return 99


def test_hazard_lets_the_belief_recognise_a_new_human_within_a_few_tasks(sim):
    with_hazard = _tasks_to_recognise(sim, 0.05, np.random.default_rng(2))
    without = _tasks_to_recognise(sim, 0.0, np.random.default_rng(2))
    assert with_hazard <= 3
    assert without > with_hazard + 2  # without forgetting the old evidence must be outweighed first


def test_apply_hazard_mixes_toward_uniform():
    lb = jnp.log(jnp.array([1.0, 0.0, 0.0, 0.0]))
    out = np.exp(np.asarray(apply_hazard(lb, 0.2)))
    np.testing.assert_allclose(out, [0.8 + 0.05, 0.05, 0.05, 0.05], atol=1e-6)
    np.testing.assert_array_equal(np.asarray(apply_hazard(lb, 0.0)), np.asarray(lb))
    np.testing.assert_allclose(np.exp(np.asarray(apply_hazard(lb, 1.0))), 0.25, atol=1e-6)


def _toy():
    # 1 policy, 2 types, 3 codes; code 0 impossible for type 0, code 1 impossible for type 1
    p = np.array([[[0.0, 0.5, 0.5], [0.5, 0.0, 0.5]]])
    with np.errstate(divide="ignore"):
        return ObservationModel(jnp.asarray(np.log(p), jnp.float32))


def test_collapse_restarts_from_uniform_with_the_evidence_and_is_reported():
    om = _toy()
    certain0 = jnp.log(jnp.array([1.0, 0.0]))
    lb, info = type_belief_update(om, certain0, 0, np.array([0, 2]))  # impossible for type 0
    assert bool(info.recovered) and int(info.recovery) == 1
    np.testing.assert_allclose(np.exp(np.asarray(lb)), [0.0, 1.0], atol=1e-6)
    lb, info = type_belief_update(om, certain0, 0, np.array([2, 2]))
    assert not bool(info.recovered)
    np.testing.assert_allclose(np.exp(np.asarray(lb)), [1.0, 0.0], atol=1e-6)


def test_evidence_ruling_out_every_type_resets_to_uniform():
    lb, info = type_belief_update(_toy(), uniform_log_belief(2), 0, np.array([0, 1]))
    assert int(info.recovery) == 2 and bool(info.recovered)
    np.testing.assert_allclose(np.exp(np.asarray(lb)), [0.5, 0.5], atol=1e-6)


def test_nan_belief_is_recovered_not_propagated():
    lb, info = type_belief_update(_toy(), jnp.array([jnp.nan, 0.0]), 0, np.array([2]))
    assert bool(info.recovered) and np.all(np.isfinite(np.asarray(lb)))


def test_a_step_impossible_for_every_type_is_skipped_and_counted():
    p = np.array([[[0.5, 0.5, 0.0], [0.2, 0.8, 0.0]]])
    with np.errstate(divide="ignore"):
        om = ObservationModel(jnp.asarray(np.log(p), jnp.float32))
    lb, info = type_belief_update(om, uniform_log_belief(2), 0, np.array([1, 2, 1]))
    assert int(info.n_impossible_steps) == 1 and int(info.n_steps) == 2 and not bool(info.recovered)
    np.testing.assert_allclose(np.exp(np.asarray(lb)), np.array([0.25, 0.64]) / 0.89, atol=1e-6)


def test_out_of_alphabet_code_refused_eagerly_and_counted_under_jit(sim):
    codes = np.array([1, 5, 64, 3])
    with pytest.raises(ValueError, match=r"codes\[2\] = 64 is outside the model's observation alphabet \[0, 64\)"):
        type_belief_update(sim.obs, uniform_log_belief(10), 0, codes)
    # masked-out bad steps are not refused
    type_belief_update(sim.obs, uniform_log_belief(10), 0, codes, np.array([1, 1, 0, 1], bool))
    f = jax.jit(lambda c: type_belief_update(sim.obs, uniform_log_belief(10), 0, c))
    lb, info = f(jnp.asarray(codes))
    assert int(info.n_bad_codes) == 1 and int(info.n_steps) == 3
    ref, _ = type_belief_update(sim.obs, uniform_log_belief(10), 0, codes[[0, 1, 3]])
    np.testing.assert_allclose(np.asarray(lb), np.asarray(ref), atol=1e-5)


def test_other_bad_inputs_are_refused(sim):
    with pytest.raises(ValueError, match="log_belief has shape \\(8,\\), the observation model has 10 types"):
        type_belief_update(sim.obs, uniform_log_belief(8), 0, np.array([1]))
    with pytest.raises(ValueError, match="policy 14 outside the model's 14 policies"):
        type_belief_update(sim.obs, uniform_log_belief(10), 14, np.array([1]))
    with pytest.raises(ValueError, match=r"hazard must be in \[0, 1\]"):
        type_belief_update(sim.obs, uniform_log_belief(10), 0, np.array([1]), hazard=1.5)
    with pytest.raises(ValueError, match="mask shape"):
        type_belief_update(sim.obs, uniform_log_belief(10), 0, np.array([1, 2]), np.ones(3, bool))


def test_update_vmaps_over_seeds(sim):
    rng = np.random.default_rng(3)
    codes = np.stack([_sample(sim, rng, 4, t, 30) for t in range(10)])
    f = jax.jit(jax.vmap(lambda c: type_belief_update(sim.obs, uniform_log_belief(10), 4, c, hazard=0.01)))
    lb, info = f(jnp.asarray(codes))
    assert lb.shape == (10, 10) and info.n_steps.shape == (10,)
    for i in (0, 7):
        one, _ = type_belief_update(sim.obs, uniform_log_belief(10), 4, codes[i], hazard=0.01)
        np.testing.assert_allclose(np.asarray(lb[i]), np.asarray(one), atol=1e-4)
