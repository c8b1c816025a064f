"""The lookahead search is one implementation (fabric_jax.online_search): the numpy runtime's
Lookahead and the JAX solvers.lookahead give the same action and Q values on random models."""

import subprocess
import sys

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fabric_jax import online_search
from fabric_jax.models.generators import random_sparse
from fabric_jax.runtime import core
from fabric_jax.solvers.lookahead import lookahead_q, lookahead_value, make_tables
from fabric_jax.solvers.policy import Policy

EPS = 1e-12  # the runtime's cut-off; the JAX tables are built with the same


def _random_policy(rng, model, k=7):
    S, A = model.n_states, model.n_actions
    alphas = rng.normal(size=(k, S)) * 3.0
    valid = np.ones(k, bool)
    valid[k - 1] = False  # an invalid slot that would win everywhere if it counted
    alphas[k - 1] = 100.0
    actions = rng.integers(0, A, size=k).astype(np.int32)
    return Policy(alphas=alphas, actions=actions, valid=valid, lower=np.float64(0), upper=np.float64(0),
                  iterations=np.int32(0), converged=np.bool_(False))


def _cases():
    for seed in range(3):
        m = random_sparse(5 + seed, 3, 4, nnz_t=2, nnz_o=2, seed=seed, gamma=0.9)  # sparse O: impossible z
        rng = np.random.default_rng(100 + seed)
        p = _random_policy(rng, m)
        beliefs = [m.b0, rng.dirichlet(np.full(m.n_states, 0.5)), np.eye(m.n_states)[0]]
        yield m, p, beliefs


@pytest.mark.parametrize("depth", [0, 1, 2])
def test_runtime_and_jax_lookahead_agree_on_action_and_q(depth):
    for m, p, beliefs in _cases():
        tab = make_tables(m, p, eps=EPS, prune=False)
        scale = float(np.max(np.abs(p.alphas[p.valid]))) / (1 - float(m.gamma))
        tol = 1e-5 * scale  # float32 (JAX) against float64 (runtime)
        for b in beliefs:
            bj = jnp.asarray(b, jnp.float32)
            if depth == 0:
                a_rt, v_rt, _ = core.policy_lookup(p.alphas, p.actions, p.valid, b)
                a_jx, v_jx = lookahead_value(tab, bj, 0)
                assert int(a_jx) == a_rt
                assert float(v_jx) == pytest.approx(v_rt, abs=tol)
                continue
            a_rt, v_rt, st = core.Lookahead(m, p, budget_s=1e9, max_depth=depth, eps=EPS).decide(b)
            assert st["depth"] == depth and not st["aborted"]
            q_jx = np.asarray(lookahead_q(tab, bj, depth))
            np.testing.assert_allclose(st["q"], q_jx, rtol=0, atol=tol)
            a_jx, v_jx = lookahead_value(tab, bj, depth)
            gap = np.sort(st["q"])[-1] - np.sort(st["q"])[-2]
            if gap > 2 * tol:  # a clear best action: both pick it
                assert int(a_jx) == a_rt
            assert float(v_jx) == pytest.approx(v_rt, abs=tol)


def test_compact_expansion_equals_fixed_shape_expansion():
    # the runtime's numpy-only shortcut (kept rows only) computes the same values as the zero-row batch
    m, p, beliefs = next(_cases())
    valid = np.asarray(p.valid, bool)
    tab = online_search.search_tables(m.T, m.O, m.R, m.gamma, p.alphas, valid, 1e-3)
    B = np.stack(beliefs)
    for depth in (1, 2, 3):
        full = online_search.q_values(tab, B, depth, xp=np)
        compact = online_search.q_values(tab, B, depth, xp=np, compact=True)
        np.testing.assert_allclose(compact, full, rtol=1e-12, atol=1e-12)
    # a dropped branch contributes nothing: with eps near 1 every child is cut and Q is the immediate reward
    cut = online_search.search_tables(m.T, m.O, m.R, m.gamma, p.alphas, valid, 0.999999)
    np.testing.assert_allclose(online_search.q_values(cut, B, 2, xp=np), B @ cut.r.T, rtol=1e-12)


def test_jax_search_compiles_once_for_every_model_and_policy_of_equal_shapes():
    # LookaheadTables is a struct pytree: switching model/policy (ABPS does per task) reuses the program
    @jax.jit
    @chex.assert_max_traces(n=1)
    def q2(tab, b):
        return lookahead_q(tab, b, 2)

    chex.clear_trace_counter()
    for seed in range(3):
        m = random_sparse(5, 3, 4, nnz_t=2, nnz_o=2, seed=10 + seed, gamma=0.9)  # equal shapes, new numbers
        p = _random_policy(np.random.default_rng(seed), m)
        tab = make_tables(m, p, eps=EPS, prune=False)
        q = q2(tab, jnp.asarray(m.b0, jnp.float32))
        np.testing.assert_allclose(np.asarray(q), np.asarray(lookahead_q(tab, jnp.asarray(m.b0, jnp.float32), 2)),
                                   rtol=1e-5, atol=1e-5)


def test_q_values_refuses_depth_zero():
    m, p, _ = next(_cases())
    tab = online_search.search_tables(m.T, m.O, m.R, m.gamma, p.alphas, p.valid, EPS)
    with pytest.raises(ValueError, match="depth=0"):
        online_search.q_values(tab, m.b0[None], 0, xp=np)


def test_runtime_imports_neither_jax_nor_the_struct_module():
    code = ("import sys, fabric_jax.runtime, fabric_jax.runtime.core, fabric_jax.online_search; "
            "bad = [m for m in sys.modules if m == 'jax' or m.startswith('jax.') or m == 'fabric_jax.struct']; "
            "assert not bad, bad")
    subprocess.run([sys.executable, "-c", code], check=True, timeout=60)
