"""The batched human-type fit: each human's result is its own fit, the policy-iteration solve
equals value iteration's, and progress is reported up to the announced total."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fabric_jax.humans import likelihood as HL
from fabric_jax.humans import model as HM
from fabric_jax.learning import types as TY

TRAITS = (np.array([0.2, 0.8, 0.7, 0.3], np.float32), np.array([0.9, 0.3, 0.2, 0.8], np.float32))


def _logs(traits, seed, n, length):
    prm = HM.make_params(jnp.asarray(traits))
    ra = jax.random.categorical(jax.random.key(seed), jnp.log(jnp.asarray(HL.DEFAULT_ROBOT_PROBS)),
                                shape=(n, length)).astype(jnp.int32)
    codes = jax.vmap(lambda k, r: HL.simulate(k, prm, r)[2])(jax.random.split(jax.random.key(seed + 1), n), ra)
    mask = np.ones((n, length), bool)
    mask[::3, length // 2:] = False  # sequences of two lengths
    return dict(codes=np.asarray(codes), mask=mask, robot_actions=np.asarray(ra),
                k_t=np.arange(n) % 3, n_r=(np.arange(n) % 3) // 2)


@pytest.fixture(scope="module")
def humans():
    return [_logs(TRAITS[0], 20, 24, 20), _logs(TRAITS[1], 30, 16, 12)]


def test_batched_fit_of_two_humans_is_each_humans_own_fit(humans):
    calls = []
    both = TY.fit_types(humans, grid_points=2, steps=8, progress=lambda d, t, p: calls.append((d, t)))
    for d, fit in zip(humans, both):
        alone = TY.fit_type(d["codes"], d["mask"], d["robot_actions"], k_t=d["k_t"], n_r=d["n_r"],
                            grid_points=2, steps=8)
        np.testing.assert_allclose(fit.grid_loglik, alone.grid_loglik, rtol=1e-4)
        np.testing.assert_allclose(fit.traits, alone.traits, atol=1e-3)
        assert fit.loglik == pytest.approx(alone.loglik, rel=1e-4)
        assert fit.n_sequences == len(d["codes"]) and fit.n_steps == int(d["mask"].sum())
        ll = float(TY.type_loglik(jnp.asarray(fit.traits, jnp.float32), d["codes"], d["mask"], d["robot_actions"],
                                  k_t=d["k_t"], n_r=d["n_r"]))
        assert fit.loglik == pytest.approx(ll, rel=1e-4, abs=1e-2)  # the reported value is the data's likelihood
        assert fit.loglik >= fit.grid_loglik.max() - 1e-3
    done = [c[0] for c in calls]
    assert done == sorted(done) and calls[-1][0] == calls[-1][1] == 16 + 8 + 8


def test_early_stop_freezes_a_human_once_it_stops_gaining(humans):
    fit = TY.fit_types(humans[:1], grid_points=2, steps=30, tol=1e9)[0]  # any gain is "too small"
    assert len(fit.history) == 6  # patience 5: stops after 5 steps without enough gain (+ the first)


def test_policy_iteration_solve_equals_value_iteration():
    rng = np.random.default_rng(3)
    X = rng.uniform(0, 1, (24, 4)).astype(np.float32)
    for x in X:
        ref, got = HM.make_params(jnp.asarray(x)), TY.differentiable_params(jnp.asarray(x))
        scale = float(jnp.abs(ref.Q).max())
        np.testing.assert_allclose(np.asarray(got.Q), np.asarray(ref.Q), atol=1e-3 * scale)
        assert bool(got.vi_converged)


def test_no_humans_refused():
    with pytest.raises(ValueError, match="no humans"):
        TY.fit_types([])
