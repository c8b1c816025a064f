"""Monte-Carlo simulation of a policy in its own model: the empirical return agrees with the bounds."""

import jax
import numpy as np
import pytest

from fabric_jax.models.pomdp import ModelError, stack
from fabric_jax.solvers.pbvi import PBVIConfig, solve_pomdp, solve_pomdp_batch
from fabric_jax.solvers.policy import Policy
from fabric_jax.solvers.simulate import simulate, simulate_batch, truncation_bound

from test_pbvi import TIGER_CFG, tiger

N_EP, H = 1000, 120


@pytest.fixture(scope="module")
def solved():
    m = tiger()
    return m, solve_pomdp(m, TIGER_CFG)


def test_tiger_return_matches_lower_bound(solved):
    m, p = solved
    res = simulate(jax.random.PRNGKey(0), m, p, N_EP, H)
    assert res.returns.shape == (N_EP,)
    assert np.isfinite(float(res.mean_return)) and float(res.std_err) > 0
    tail = truncation_bound(m, H)
    # the lower bound is the policy's own value: the estimate lies within a few standard errors
    assert abs(float(res.mean_return) - float(p.lower)) <= 4 * float(res.std_err) + tail
    assert float(res.mean_return) <= float(p.upper) + 4 * float(res.std_err) + tail
    se = float(np.std(np.asarray(res.returns), ddof=1) / np.sqrt(N_EP))
    assert float(res.std_err) == pytest.approx(se, rel=1e-4)


def test_worse_policy_has_lower_return(solved):
    m, p = solved
    # "always listen": -1 per step forever, value -1/(1-0.95) = -20 (up to truncation)
    listen = Policy(alphas=np.zeros((1, 2), np.float32), actions=np.zeros((1,), np.int32),
                    valid=np.ones((1,), bool), lower=np.float32(-20), upper=np.float32(-20),
                    iterations=np.int32(0), converged=np.bool_(True))
    res = simulate(jax.random.PRNGKey(1), m, listen, 50, H)
    np.testing.assert_allclose(np.asarray(res.returns), -(1 - 0.95**H) / 0.05, rtol=1e-4)
    assert float(res.std_err) == pytest.approx(0.0, abs=1e-4)


def test_batch_of_models_and_policies(solved):
    models = stack([tiger(0.85), tiger(0.8)])
    pols = solve_pomdp_batch(models, TIGER_CFG, jax.random.PRNGKey(2))
    res = simulate_batch(jax.random.PRNGKey(3), models, pols, N_EP, H)
    assert res.mean_return.shape == (2,) and res.returns.shape == (2, N_EP)
    for i in range(2):
        assert abs(float(res.mean_return[i]) - float(pols.lower[i])) <= 4 * float(res.std_err[i]) + 1.0


def test_bad_input_refused(solved):
    m, p = solved
    T = np.array(m.T, copy=True)
    T[0, 0, 0] = 2.0
    with pytest.raises(ModelError):
        simulate(jax.random.PRNGKey(0), m.replace(T=T), p, 10, 5)
    with pytest.raises(ValueError, match="states"):
        simulate(jax.random.PRNGKey(0), m, p.replace(alphas=np.zeros((3, 5), np.float32)), 10, 5)
