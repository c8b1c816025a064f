"""Check against the original's trained models: our belief update and EI choice equal a direct
float64 implementation of DESIGN.md's formulas (raw probability products, as the original did)
on recorded-style observation sequences, in a closed loop of tasks."""

import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.io
from scipy.stats import norm

from fabric_jax.abps.observation_model import load_original_models
from fabric_jax.abps.selection import policy_scores
from fabric_jax.abps.type_belief import type_belief_update

L_MAX = 60
KEY = jax.random.key(0)


def _reference(path):
    d = scipy.io.loadmat(path)
    om = d["observation_model"].astype(np.float64)
    om = om / om.sum(-1, keepdims=True)  # the loader's documented renormalisation
    return d["mu_model"].astype(np.float64), d["std_model"].astype(np.float64), om


def _ref_update(b, om, policy, codes):
    """beta'(tau) ∝ beta(tau) prod_l P(c_l | tau, pi): raw product, float64."""
    like = np.prod(om[policy][:, codes], axis=-1)
    assert like.max() > 1e-300, "raw product underflowed: sequence too long for the reference"
    post = b * like
    return post / post.sum()


def _ref_ei(b, mu, sd):
    """EI(pi) = sum_tau beta(tau) (1 - F(U^beta | tau, pi)), U^beta = max_pi sum_tau beta(tau) mu."""
    ub = (b @ mu).max()
    return b @ norm.sf(ub, mu, sd)


@pytest.mark.parametrize("fname", ["sim_exp4_7000t.mat", "user_study_v3.mat"])
def test_belief_and_ei_agree_with_float64_reference(reference_dir, fname):
    path = reference_dir / "abps" / fname
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        m = load_original_models(path)
    mu, sd, om = _reference(path)
    n_t, n_p = mu.shape

    @jax.jit
    def step(lb, policy, codes, mask):
        lb2, info = type_belief_update(m.obs, lb, policy, codes, mask)
        s = policy_scores("ei", KEY, jnp.exp(lb2), m.perf)
        return lb2, s, jnp.argmax(s), info.recovered

    rng = np.random.default_rng(7)
    compared = checked = 0
    max_err = 0.0
    for true_type in range(n_t):
        b = np.full(n_t, 1.0 / n_t)
        lb = jnp.log(jnp.full(n_t, 1.0 / n_t))
        policy = int(np.argmax(_ref_ei(b, mu, sd)))
        for _task in range(5):
            n = int(rng.integers(15, L_MAX + 1))
            codes = np.zeros(L_MAX, np.int64)
            codes[:n] = rng.choice(om.shape[-1], size=n, p=om[policy, true_type])
            mask = np.arange(L_MAX) < n
            b = _ref_update(b, om, policy, codes[:n])
            lb, s, choice, recovered = step(lb, jnp.int32(policy), jnp.asarray(codes), jnp.asarray(mask))
            assert not bool(recovered)
            got = np.exp(np.asarray(lb, np.float64))
            max_err = max(max_err, float(np.abs(got - b).max()))
            np.testing.assert_allclose(got, b, atol=1e-5)
            ei = _ref_ei(b, mu, sd)
            np.testing.assert_allclose(np.asarray(s), ei, atol=1e-4)
            top2 = np.sort(ei)[-2:]
            checked += 1
            if top2[1] - top2[0] > 1e-4:  # a float32 argmax is meaningful only outside near-ties
                compared += 1
                assert int(choice) == int(np.argmax(ei)), (true_type, _task, ei)
            policy = int(np.argmax(ei))  # the reference drives the loop, so both see the same sequence
    assert compared >= 0.9 * checked, f"only {compared}/{checked} EI choices were outside near-ties"
    print(f"{fname}: max |belief error| {max_err:.2e}, EI argmax compared {compared}/{checked}")
    assert max_err < 1e-5
