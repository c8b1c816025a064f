"""Belief update: distribution, float64 reference, Bayes consistency, recovery, batching (hypothesis)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from fabric_jax.models.pomdp import POMDP, stack
from fabric_jax.solvers.belief import (
    BeliefUpdate,
    belief_update,
    log_belief_update,
    obs_probs,
    predict,
)

A, S, Z = 3, 6, 5
NAMES = dict(states=tuple(f"s{i}" for i in range(S)), actions=("a0", "a1", "a2"),
             observations=tuple(f"z{i}" for i in range(Z)))
HYP = settings(max_examples=60, deadline=None)

# compiled once per module: fixed shapes, all models share names (static metadata)
bu = jax.jit(belief_update)
lbu = jax.jit(log_belief_update)
pred_j = jax.jit(predict)
all_z = jax.jit(jax.vmap(belief_update, in_axes=(None, None, None, 0)))
probs_j = jax.jit(obs_probs)


def random_model(seed: int, sparsity: float = 0.5) -> POMDP:
    rng = np.random.default_rng(seed)

    def rows(shape):
        x = rng.gamma(0.7, size=shape) * (rng.random(shape) >= sparsity)
        idx = rng.integers(0, shape[-1], size=shape[:-1])
        np.put_along_axis(x, idx[..., None], 1.0 + np.take_along_axis(x, idx[..., None], -1), -1)
        return x / x.sum(-1, keepdims=True)

    return POMDP(T=rows((A, S, S)), O=rows((A, S, Z)), R=np.zeros((A, S, S)), gamma=np.float64(0.95),
                 b0=rng.dirichlet(np.ones(S)), **NAMES)


def random_belief(seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed + 1)
    b = rng.dirichlet(np.full(S, 0.5)) * (rng.random(S) < 0.7)
    b[rng.integers(S)] += 0.1
    return b / b.sum()


def reference(model: POMDP, b, a, z):
    """float64 numpy Bayes filter: (posterior or None if P(z)=0, P(z))."""
    T = np.asarray(model.T, np.float64)
    O = np.asarray(model.O, np.float64)
    pred = np.asarray(b, np.float64) @ T[a]
    joint = pred * O[a, :, z]
    p = joint.sum()
    return (joint / p if p > 0 else None), p, pred


seeds = st.integers(0, 2**31 - 1)
acts = st.integers(0, A - 1)
obss = st.integers(0, Z - 1)


@HYP
@given(seed=seeds, a=acts, z=obss)
def test_posterior_is_a_distribution(seed, a, z):
    m = random_model(seed).as_jax()
    out = bu(m, jnp.asarray(random_belief(seed)), a, z)
    b = np.asarray(out.belief, np.float64)
    assert np.all(np.isfinite(b)) and np.all(b >= 0)
    assert abs(b.sum() - 1.0) < 1e-5
    assert np.isfinite(float(out.prob_obs)) and 0.0 <= float(out.prob_obs) <= 1.0 + 1e-6


@HYP
@given(seed=seeds, a=acts, z=obss)
def test_equals_float64_reference(seed, a, z):
    m = random_model(seed)
    b = random_belief(seed)
    ref, p, _ = reference(m, b, a, z)
    out = bu(m.as_jax(), jnp.asarray(b, jnp.float32), a, z)
    np.testing.assert_allclose(float(out.prob_obs), p, rtol=1e-4, atol=1e-7)
    if ref is not None:
        assert not bool(out.recovered)
        np.testing.assert_allclose(np.asarray(out.belief), ref, atol=1e-5)
    else:
        assert bool(out.recovered)


@HYP
@given(seed=seeds, a=acts)
def test_bayes_consistency_over_all_observations(seed, a):
    m = random_model(seed).as_jax()
    b = jnp.asarray(random_belief(seed))
    outs = all_z(m, b, a, jnp.arange(Z))
    p = np.asarray(outs.prob_obs, np.float64)
    np.testing.assert_allclose(p.sum(), 1.0, atol=1e-5)
    np.testing.assert_allclose(p, np.asarray(probs_j(m, b, a)), atol=1e-6)
    # observations with P(z)=0 are recovered but contribute 0 to the mixture
    mix = (p[:, None] * np.asarray(outs.belief, np.float64)).sum(0)
    np.testing.assert_allclose(mix, np.asarray(pred_j(m, b, a)), atol=1e-5)
    np.testing.assert_array_equal(np.asarray(outs.recovered), p == 0)


@HYP
@given(seed=seeds, a=acts, z=obss)
def test_log_space_variant_agrees(seed, a, z):
    m = random_model(seed).as_jax()
    b = random_belief(seed)
    lin = bu(m, jnp.asarray(b), a, z)
    with np.errstate(divide="ignore"):
        lb = jnp.asarray(np.log(b), jnp.float32)
    log = lbu(m, lb, a, z)
    np.testing.assert_allclose(np.exp(np.asarray(log.log_belief)), np.asarray(lin.belief), atol=1e-5)
    np.testing.assert_allclose(np.exp(float(log.log_prob_obs)), float(lin.prob_obs), rtol=1e-4, atol=1e-7)
    assert bool(log.recovered) == bool(lin.recovered)
    assert not np.any(np.isnan(np.asarray(log.log_belief)))


def impossible_case(seed):
    """A model, belief, action and obs with P(z|b,a) = 0 but some state able to emit z."""
    m = random_model(seed)
    rng = np.random.default_rng(seed + 7)
    a, z = int(rng.integers(A)), int(rng.integers(Z))
    b = random_belief(seed)
    reach = (b @ m.T[a]) > 0
    O = m.O.copy()
    if reach.all():  # make one state unreachable and let only it emit z
        s_far = int(rng.integers(S))
        T = m.T.copy()
        T[a][:, s_far] = 0.0
        T[a][:, (s_far + 1) % S] += 1e-3
        T[a] /= T[a].sum(-1, keepdims=True)
        m = m.replace(T=T)
        reach = (b @ m.T[a]) > 0
    far = int(np.flatnonzero(~reach)[0])
    O[a][reach, z] = 0.0
    O[a][far, z] = max(O[a][far, z], 0.2)
    empty = O[a].sum(-1) == 0  # rows that lost all mass: put it on another observation
    O[a][empty, (z + 1) % Z] = 1.0
    O[a] /= O[a].sum(-1, keepdims=True)
    return m.replace(O=O), b, a, z


@HYP
@given(seed=seeds)
def test_zero_probability_observation_recovers_without_nan(seed):
    m, b, a, z = impossible_case(seed)
    assert reference(m, b, a, z)[1] == 0.0
    out = bu(m.as_jax(), jnp.asarray(b, jnp.float32), a, z)
    post = np.asarray(out.belief, np.float64)
    assert bool(out.recovered) and float(out.prob_obs) == 0.0
    assert np.all(np.isfinite(post)) and abs(post.sum() - 1) < 1e-5
    # recovery rule 2: the mass goes to the states that can emit z
    emit = m.O[a, :, z] > 0
    assert post[emit].sum() > 1 - 1e-5
    log = lbu(m.as_jax(), jnp.log(jnp.asarray(b, jnp.float32)), a, z)
    assert bool(log.recovered) and not np.any(np.isnan(np.asarray(log.log_belief)))
    np.testing.assert_allclose(np.exp(np.asarray(log.log_belief)), post, atol=1e-5)


def test_unemittable_observation_keeps_the_prediction():
    m = random_model(3)
    O = m.O.copy()
    O[1, :, 2] = 0.0
    O[1, :, 0] += 1e-9
    O[1] /= O[1].sum(-1, keepdims=True)
    m = m.replace(O=O).as_jax()
    b = jnp.asarray(random_belief(3))
    out = bu(m, b, 1, 2)
    assert bool(out.recovered) and float(out.prob_obs) == 0.0
    np.testing.assert_allclose(np.asarray(out.belief), np.asarray(pred_j(m, b, 1)), atol=1e-6)


def test_tiny_probabilities_do_not_trigger_recovery():
    """Products below float32 range are handled in log space: exact Bayes, no recovery."""
    T = np.broadcast_to(np.eye(S), (A, S, S)).copy()
    O = np.full((A, S, Z), 1.0 / Z)
    O[:, 0, :] = [0.0, 1 - 1e-30, 1e-30, 0.0, 0.0]  # z=0 impossible from s0
    O[:, 1, :] = [1e-20, 1 - 1e-20, 0.0, 0.0, 0.0]
    O[:, 2:, 0] = 0.0
    O[:, 2:, 1] += 1.0 / Z
    m = POMDP(T=T, O=O, R=np.zeros((A, S, S)), gamma=np.float64(0.9), b0=np.full(S, 1 / S), **NAMES).as_jax()
    b = jnp.asarray([1.0, 1e-25, 0, 0, 0, 0], jnp.float32)
    out = bu(m, b, 0, 0)
    assert not bool(out.recovered)
    np.testing.assert_allclose(np.asarray(out.belief), np.eye(S)[1], atol=1e-7)
    log = lbu(m, jnp.log(b), 0, 0)
    assert not bool(log.recovered)
    assert float(log.log_prob_obs) == pytest.approx(np.log(1e-25) + np.log(1e-20), rel=1e-4)
    np.testing.assert_allclose(np.exp(np.asarray(log.log_belief)), np.eye(S)[1], atol=1e-7)


def test_unusable_belief_is_reset_to_b0():
    m = random_model(5).as_jax()
    for bad in (jnp.zeros(S), jnp.full(S, jnp.nan), -jnp.ones(S)):
        out = bu(m, bad, 0, 1)
        ref = bu(m, m.b0, 0, 1)
        assert bool(out.recovered)
        np.testing.assert_allclose(np.asarray(out.belief), np.asarray(ref.belief), atol=1e-6)
        assert not np.any(np.isnan(np.asarray(out.belief)))
    out = lbu(m, jnp.full(S, -jnp.inf), 0, 1)
    assert bool(out.recovered) and not np.any(np.isnan(np.asarray(out.log_belief)))


def test_unnormalised_belief_is_normalised_first():
    m = random_model(9).as_jax()
    b = jnp.asarray(random_belief(9))
    np.testing.assert_allclose(np.asarray(bu(m, 3.0 * b, 2, 3).belief), np.asarray(bu(m, b, 2, 3).belief), atol=1e-6)


def test_vmap_over_stacked_models_and_beliefs():
    models = [random_model(s) for s in range(8)]
    batch = stack([x.as_jax() for x in models])
    beliefs = np.stack([random_belief(s) for s in range(8)])
    f = jax.jit(jax.vmap(belief_update, in_axes=(0, 0, None, None)))
    out = f(batch, jnp.asarray(beliefs), 1, 2)
    assert isinstance(out, BeliefUpdate) and out.belief.shape == (8, S) and out.prob_obs.shape == (8,)
    for i, m in enumerate(models):
        ref, p, _ = reference(m, beliefs[i], 1, 2)
        np.testing.assert_allclose(float(out.prob_obs[i]), p, rtol=1e-4, atol=1e-7)
        if ref is not None:
            np.testing.assert_allclose(np.asarray(out.belief[i]), ref, atol=1e-5)
    # models x beliefs grid
    g = jax.jit(jax.vmap(jax.vmap(belief_update, in_axes=(None, 0, None, None)), in_axes=(0, None, None, None)))
    grid = g(batch, jnp.asarray(beliefs), 0, 1)
    assert grid.belief.shape == (8, 8, S)
    np.testing.assert_allclose(np.asarray(grid.belief[3, 5]), np.asarray(bu(models[3].as_jax(), beliefs[5], 0, 1).belief),
                               atol=1e-6)


def test_broadcast_beliefs_actions_observations():
    m = random_model(11).as_jax()
    beliefs = jnp.asarray(np.stack([random_belief(s) for s in range(4)]))
    out = belief_update(m, beliefs, 1, 3)  # (4, S) beliefs, scalar a, z
    assert out.belief.shape == (4, S) and out.recovered.shape == (4,)
    zs = jnp.arange(Z)
    out2 = belief_update(m, beliefs[0], 2, zs)  # one belief, all observations
    assert out2.belief.shape == (Z, S)
    out3 = belief_update(m, beliefs[:, None, :], jnp.array([0, 1, 2])[None, :], 0)  # (4, 3) grid
    assert out3.belief.shape == (4, 3, S)
    np.testing.assert_allclose(np.asarray(out3.belief[2, 1]), np.asarray(bu(m, beliefs[2], 1, 0).belief), atol=1e-6)


def test_numpy_model_and_bad_inputs():
    m = random_model(13)
    out = belief_update(m, random_belief(13), 0, 0)  # numpy model works
    assert abs(float(np.sum(out.belief)) - 1) < 1e-5
    with pytest.raises(ValueError, match="action 3 out of range"):
        belief_update(m, random_belief(13), 3, 0)
    with pytest.raises(ValueError, match="observation 5 out of range"):
        belief_update(m, random_belief(13), 0, 5)
    with pytest.raises(ValueError, match=r"shape \(\.\.\., S=6\)"):
        belief_update(m, np.ones(4) / 4, 0, 0)
    with pytest.raises(ValueError, match="unbatched"):
        belief_update(stack([m, m]), random_belief(13), 0, 0)
    with pytest.raises(TypeError, match="integer"):
        belief_update(m, random_belief(13), 0.5, 0)


def test_filter_on_the_shipped_user_study_model_with_observation_classes():
    """A short episode: sensed observables -> class -> belief; warnings make WarningReceived most likely."""
    from fabric_jax.models import observations as ob
    from fabric_jax.models.library import user_study_apomdp

    m = user_study_apomdp().as_jax()
    assert m.n_obs == len(ob.class_names(ob.model_for_n_obs(m.n_obs)))
    names = ob.OBSERVABLES
    warn = np.array([n in ("human_detected", "warning") for n in names])
    z = int(ob.obs_to_class(warn, m.n_obs))
    b = m.b0
    idle = m.action_index("idle")
    for _ in range(2):
        out = belief_update(m, b, idle, z)
        b = out.belief
        assert not bool(out.recovered) and abs(float(b.sum()) - 1) < 1e-5
    assert m.states[int(jnp.argmax(b))] == "WarningReceived"
