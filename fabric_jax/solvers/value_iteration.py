"""Value iteration for finite MDPs, jitted with ``lax.while_loop``, vmappable over models.

Conventions of ``fabric_jax.models.pomdp``: ``Q[a, s] = sum_s' T[a,s,s'] (R[a,s,s'] + gamma V[s'])``.
The loop stops when the Bellman residual ``max_s |V_{n+1}(s) - V_n(s)|`` is at most
``tol * max(1, max_s |V_n(s)|)`` (absolute below value scale 1, relative above it,
so that float32 can reach it), or after ``max_iter`` sweeps; ``converged`` says which.
With ``gamma == 1`` the loop is capped by ``max_iter`` and reports ``converged=False``
unless the residual does fall below the tolerance (e.g. absorbing zero-reward states).
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from fabric_jax import struct
from fabric_jax.models.pomdp import MDP, POMDP, check

__all__ = ["MDPSolution", "value_iteration", "value_iteration_batch", "bellman_q"]


@struct.dataclass
class MDPSolution:
    """Solution of an MDP (arrays may carry leading batch axes)."""

    V: Any           # (..., S) float: state values
    Q: Any           # (..., A, S) float: action values
    policy: Any      # (..., S) int32: greedy action
    residual: Any    # (...,) float: last Bellman residual (max-norm)
    iterations: Any  # (...,) int32: sweeps done
    converged: Any   # (...,) bool: residual within tolerance


def _is_traced(x) -> bool:
    return isinstance(x, jax.core.Tracer)


def _float(x):
    return jnp.asarray(x, dtype=jnp.result_type(float))


def bellman_q(r, T, gamma, V):
    """Q[a, s] = r[a, s] + gamma sum_s' T[a,s,s'] V[s']. r: (A, S), T: (A, S, S), V: (S,)."""
    return r + gamma * jnp.einsum("ast,t->as", T, V)


def _vi_core(T, R, gamma, tol, max_iter):
    T, R, gamma = _float(T), _float(R), _float(gamma)
    r = jnp.sum(T * R, axis=-1)
    V0 = jnp.max(r, axis=0)

    def cond(c):
        _, res, it, _ = c
        return (it < max_iter) & ~_done(res, c[3])

    def _done(res, V):
        return res <= tol * jnp.maximum(1.0, jnp.max(jnp.abs(V)))

    def body(c):
        V, _, it, _ = c
        V_new = jnp.max(bellman_q(r, T, gamma, V), axis=0)
        res = jnp.max(jnp.abs(V_new - V))
        return V_new, res, it + 1, V

    inf = jnp.asarray(jnp.inf, V0.dtype)
    V, res, it, V_prev = jax.lax.while_loop(cond, body, (V0, inf, jnp.int32(0), V0))
    Q = bellman_q(r, T, gamma, V)
    converged = _done(res, V_prev) & jnp.isfinite(res)
    return MDPSolution(V=V, Q=Q, policy=jnp.argmax(Q, axis=0).astype(jnp.int32), residual=res,
                       iterations=it, converged=converged)


_vi_jit = jax.jit(_vi_core)
_vi_batch_jit = jax.jit(jax.vmap(_vi_core, in_axes=(0, 0, 0, None, None)))


def _validate(mdp: MDP | POMDP, batched: bool):
    leaves = (mdp.T, mdp.R, mdp.gamma, mdp.b0)
    if any(_is_traced(x) for x in leaves):
        return  # inside jit/vmap: the caller validated the concrete models
    if not batched:
        check(mdp)
        return
    n = np.shape(mdp.T)[0]
    for i in range(n):
        m = jax.tree_util.tree_map(lambda x, i=i: np.asarray(x[i]), mdp)
        check(m, source=f"{mdp.name or 'model'} (batch index {i})")


def value_iteration(mdp: MDP | POMDP, tol: float = 1e-6, max_iter: int = 10_000, validate: bool = True) -> MDPSolution:
    """Solve one MDP (a POMDP's underlying MDP too). Works under ``jax.vmap`` over a stacked batch.

    Concrete (not traced) unbatched models are checked with ``models.pomdp.check`` first
    (``ModelError`` on wrong shapes or non-stochastic rows).
    """
    if validate:
        _validate(mdp, batched=False)
    return _vi_jit(mdp.T, mdp.R, mdp.gamma, tol, jnp.int32(max_iter))


def value_iteration_batch(mdps: MDP | POMDP, tol: float = 1e-6, max_iter: int = 10_000,
                          validate: bool = True) -> MDPSolution:
    """Solve a stacked batch of MDPs (leading axis) in one jitted, vmapped call."""
    if np.ndim(mdps.T) != 4:
        raise ValueError(f"value_iteration_batch: T has shape {np.shape(mdps.T)} (expected (N, A, S, S))")
    if validate:
        _validate(mdps, batched=True)
    return _vi_batch_jit(mdps.T, mdps.R, mdps.gamma, tol, jnp.int32(max_iter))
