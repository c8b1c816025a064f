"""MDP value iteration: float32 JAX against a float64 numpy reference, vmap, non-convergence, bad input."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fabric_jax.models.pomdp import MDP, ModelError, stack
from fabric_jax.solvers.value_iteration import value_iteration, value_iteration_batch


def random_mdp(seed, A=3, S=6, gamma=0.9):
    rng = np.random.default_rng(seed)
    T = rng.dirichlet(np.ones(S) * 0.5, size=(A, S))
    R = rng.normal(size=(A, S, S))
    b0 = np.full(S, 1.0 / S)
    return MDP(T=T, R=R, gamma=np.float64(gamma), b0=b0, name="random")


def numpy_vi(mdp, tol=1e-12, max_iter=100_000):
    T, R, g = np.asarray(mdp.T, np.float64), np.asarray(mdp.R, np.float64), float(mdp.gamma)
    r = (T * R).sum(-1)
    V = np.zeros(T.shape[-1])
    for _ in range(max_iter):
        Q = r + g * T @ V
        Vn = Q.max(0)
        if np.max(np.abs(Vn - V)) < tol:
            V = Vn
            break
        V = Vn
    Q = r + g * T @ V
    return V, Q


@pytest.fixture(scope="module")
def mdps():
    return [random_mdp(i) for i in range(4)]


def test_matches_float64_reference(mdps):
    for m in mdps:
        sol = value_iteration(m, tol=1e-6)
        V, Q = numpy_vi(m)
        assert bool(sol.converged)
        np.testing.assert_allclose(np.asarray(sol.V), V, rtol=1e-4, atol=1e-4)
        np.testing.assert_allclose(np.asarray(sol.Q), Q, rtol=1e-4, atol=1e-4)
        # the greedy policy is optimal: its Q equals V up to tolerance
        q_pol = Q[np.asarray(sol.policy), np.arange(Q.shape[1])]
        np.testing.assert_allclose(q_pol, V, atol=1e-3)
        assert float(sol.residual) <= 1e-6 * max(1.0, np.abs(V).max())


def test_batch_and_vmap_equal_single(mdps):
    batch = stack(mdps)
    sb = value_iteration_batch(batch)
    sv = jax.vmap(lambda m: value_iteration(m))(batch.as_jax())
    for i, m in enumerate(mdps):
        s1 = value_iteration(m)
        np.testing.assert_allclose(np.asarray(sb.V[i]), np.asarray(s1.V), rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(np.asarray(sv.V[i]), np.asarray(s1.V), rtol=1e-5, atol=1e-5)
        np.testing.assert_array_equal(np.asarray(sb.policy[i]), np.asarray(s1.policy))
    assert sb.V.shape == (4, 6) and sb.Q.shape == (4, 3, 6) and sb.converged.shape == (4,)


def test_iteration_cap_reports_not_converged(mdps):
    sol = value_iteration(mdps[0], tol=1e-6, max_iter=5)
    assert int(sol.iterations) == 5
    assert not bool(sol.converged)
    assert float(sol.residual) > 1e-6


def test_undiscounted_without_absorption_is_not_converged():
    # gamma == 1, positive reward forever: values grow without bound, the cap must say so
    m = random_mdp(7, gamma=1.0)
    m = m.replace(R=np.abs(np.asarray(m.R)) + 0.1)
    sol = value_iteration(m, max_iter=200)
    assert not bool(sol.converged)
    assert int(sol.iterations) == 200


def test_undiscounted_absorbing_converges():
    # chain 0 -> 1 -> 2 (absorbing, zero reward), reward -1 per move: V = [-2, -1, 0]
    T = np.zeros((1, 3, 3))
    T[0, 0, 1] = T[0, 1, 2] = T[0, 2, 2] = 1.0
    R = np.zeros((1, 3, 3))
    R[0, 0, 1] = R[0, 1, 2] = -1.0
    m = MDP(T=T, R=R, gamma=np.float64(1.0), b0=np.array([1.0, 0, 0]))
    sol = value_iteration(m)
    assert bool(sol.converged)
    np.testing.assert_allclose(np.asarray(sol.V), [-2, -1, 0], atol=1e-6)


def test_bad_models_refused(mdps):
    T = np.array(mdps[0].T, copy=True)
    T[1, 2, 0] += 0.3  # row does not sum to 1
    with pytest.raises(ModelError, match=r"T\[a=a1, s=s2\]"):
        value_iteration(mdps[0].replace(T=T))
    with pytest.raises(ModelError, match="shape"):
        value_iteration(mdps[0].replace(R=np.zeros((3, 6))))
    batch = stack([mdps[0], mdps[1].replace(T=T)])
    with pytest.raises(ModelError, match="batch index 1"):
        value_iteration_batch(batch)
