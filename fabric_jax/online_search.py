"""The lookahead search, written once over an array namespace ``xp`` (numpy or jax.numpy).

Depth-limited exact expectimax over the belief tree, the offline policy's alpha vectors at
the leaves. From a belief b, depth d:

    V_0(b)    = max_k alpha_k . b                       (the offline policy's value)
    Q_d(b, a) = r_a . b + gamma * sum_z P(z|b,a) V_{d-1}(b'_{a,z})
    V_d(b)    = max_a Q_d(b, a)

Every V_d is positively homogeneous (V(c b) = c V(b), c >= 0), so the tree is expanded with
*unnormalised* beliefs: the child of (a, z) is tau[s'] = (sum_s b[s] T[a,s,s']) O[a,s',z],
whose mass is P(z|b,a) times the parent's, and P(z|b,a) V(b'_{a,z}) = V(tau). No division;
impossible observations contribute exactly 0. A branch whose mass is <= eps times its
parent's (P(z | parent, a) <= eps, APPL's OBS_IS_ZERO_EPS) is dropped: its child is zeroed,
and V(0) = 0.

Two callers, one set of formulas:

- ``fabric_jax.solvers.lookahead`` (``xp=jax.numpy``): fixed-shape programs, one jit per
  depth; dropped branches stay in the batch as zero rows.
- ``fabric_jax.runtime.core.Lookahead`` (``xp=numpy``, no JAX): ``compact=True`` evaluates only
  the kept children (dynamic shapes, numpy only) and ``matmul`` is its row-blocked product.

``tab`` is any object with the fields of ``SearchTables``. This module imports numpy only.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable

import numpy as np

from fabric_jax import online

__all__ = ["SearchTables", "search_arrays", "search_tables", "children", "leaf_values", "backup",
           "child_values", "values", "q_values"]

Matmul = Callable[[Any, Any], Any]


@dataclasses.dataclass(frozen=True, eq=False)
class SearchTables:
    """What the search reads (numpy here; ``solvers.lookahead.LookaheadTables`` is the JAX pytree twin).

    T_flat: (S, A*S) with T_flat[s, a*S + s'] = T[a, s, s'] (the prediction of every action in one
    product); O_azs: (A, Z, S) with O_azs[a, z, s'] = O[a, s', z]; r: (A, S) expected reward
    sum_s' T R; gamma: () discount; alphas: (K, S) leaf vectors; valid: (K,) bool, or None when
    every vector is valid (no masking);
    eps: () observation-probability cut-off (0 <= eps < 1).
    """

    T_flat: Any
    O_azs: Any
    r: Any
    gamma: Any
    alphas: Any
    valid: Any
    eps: Any


def search_arrays(T, O, R, *, xp):
    """(T_flat (S, A*S), O_azs (A, Z, S), r (A, S)) of a model T (A,S,S), O (A,S,Z), R (A,S,S)."""
    A, S, _ = T.shape
    T_flat = xp.reshape(xp.transpose(T, (1, 0, 2)), (S, A * S))
    O_azs = xp.transpose(O, (0, 2, 1))
    r = xp.sum(T * R, axis=-1)
    return T_flat, O_azs, r


def search_tables(T, O, R, gamma, alphas, valid, eps) -> SearchTables:
    """Numpy float64 ``SearchTables`` of one unbatched model and its leaf vectors (contiguous copies; valid may be None)."""
    T, O, R = (np.asarray(x, np.float64) for x in (T, O, R))
    T_flat, O_azs, r = search_arrays(T, O, R, xp=np)
    return SearchTables(
        T_flat=np.ascontiguousarray(T_flat), O_azs=np.ascontiguousarray(O_azs), r=r,
        gamma=float(gamma), alphas=np.ascontiguousarray(np.asarray(alphas, np.float64)),
        valid=None if valid is None else np.asarray(valid, bool), eps=float(eps),
    )


def _mm(matmul: Matmul | None, xp) -> Matmul:
    return xp.matmul if matmul is None else matmul


def children(tab, beta, *, xp, matmul: Matmul | None = None, compact: bool = False):
    """Unnormalised children (N, A, Z, S) of beta (N, S), dropped branches zeroed, and keep (N, A, Z) bool.

    ``compact``: dropped children are left as they are (the caller evaluates kept rows only).
    """
    n, s = beta.shape
    n_actions, n_obs = tab.O_azs.shape[0], tab.O_azs.shape[1]
    pred = xp.reshape(_mm(matmul, xp)(beta, tab.T_flat), (n, n_actions, 1, s))  # (N, A, 1, S')
    child = pred * tab.O_azs[None]  # (N, A, Z, S')
    mass = xp.sum(child, axis=-1)
    keep = mass > tab.eps * xp.sum(beta, axis=-1)[:, None, None]
    if compact:
        return child, keep
    return xp.where(keep[..., None], child, 0.0), keep


def leaf_values(tab, beta, *, xp, matmul: Matmul | None = None):
    """V_0 (N,) of unnormalised beliefs beta (N, S): max over the valid vectors of alpha_k . beta."""
    v = _mm(matmul, xp)(beta, tab.alphas.T)  # (N, K)
    if tab.valid is not None:
        v = xp.where(tab.valid, v, online.INVALID_VALUE)
    return xp.max(v, axis=-1)


def backup(tab, beta, child_v, *, xp, r=None, matmul: Matmul | None = None):
    """Q (N, A') = beta @ r.T + gamma * sum_z child_v; beta (N, S), child_v (N, A', Z), r (A', S) (default tab.r)."""
    r = tab.r if r is None else r
    return _mm(matmul, xp)(beta, r.T) + tab.gamma * xp.sum(child_v, axis=-1)


def child_values(tab, child, keep, depth: int, *, xp, matmul: Matmul | None = None, compact: bool = False):
    """V_depth of children (..., S) with their keep mask (...) -> (...); ``compact`` (numpy only) evaluates kept rows only."""
    s = child.shape[-1]
    flat = xp.reshape(child, (-1, s))
    if not compact:
        return xp.reshape(values(tab, flat, depth, xp=xp, matmul=matmul), keep.shape)
    k = np.reshape(keep, -1)
    v = np.zeros(k.shape, dtype=flat.dtype)
    if k.any():
        v[k] = values(tab, flat[k], depth, xp=xp, matmul=matmul, compact=True)
    return np.reshape(v, keep.shape)


def values(tab, beta, depth: int, *, xp, matmul: Matmul | None = None, compact: bool = False):
    """V_depth (N,) of unnormalised beliefs beta (N, S); depth >= 0 (static)."""
    if depth == 0:
        return leaf_values(tab, beta, xp=xp, matmul=matmul)
    return xp.max(q_values(tab, beta, depth, xp=xp, matmul=matmul, compact=compact), axis=-1)


def q_values(tab, beta, depth: int, *, xp, matmul: Matmul | None = None, compact: bool = False):
    """Q_depth(beta, a) (N, A) of unnormalised beliefs beta (N, S); depth >= 1 (static)."""
    if depth < 1:
        raise ValueError(f"online_search.q_values: depth={depth} (expected >= 1; depth 0 is the policy lookup)")
    child, keep = children(tab, beta, xp=xp, matmul=matmul, compact=compact)
    v = child_values(tab, child, keep, depth - 1, xp=xp, matmul=matmul, compact=compact)  # (N, A, Z)
    return backup(tab, beta, v, xp=xp, matmul=matmul)
