"""Fixed-grid (Freudenthal) upper bound on a POMDP's value (Lovejoy 1991), in JAX.

The grid is every belief whose entries are multiples of ``1 / M`` (``M`` the resolution):
``C(M + S - 1, S - 1)`` points, the corners among them. Any belief b lies in one simplex of
Freudenthal's triangulation of that grid, with S vertices g_k and barycentric weights
lambda_k (found in O(S log S)); the value function is convex, so upper values u_k at the
vertices give ``V(b) <= sum_k lambda_k u_k``. Backing up the grid points through that
interpolation (from an upper bound downwards, keeping the minimum) keeps every iterate an
upper bound. Unlike the sawtooth, whose one anchor with ratio rho < 1 passes on only a
fraction rho of its improvement, the interpolation passes all of it, so improvements
propagate over the whole horizon; the price is the grid's resolution (coarse cells are loose).

Host side: ``grid_size``, ``grid_points``, ``grid_resolution``, ``corner_indices``. Kernels (pure, jit/vmap-able):
``interpolation`` (vertex indices and weights of unnormalised beliefs), ``interpolate``.
"""

from __future__ import annotations

import functools
import itertools
from math import comb

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["grid_size", "grid_resolution", "grid_points", "corner_indices", "interpolation", "interpolate"]


def grid_size(n_states: int, resolution: int) -> int:
    """Number of grid beliefs: compositions of ``resolution`` into ``n_states`` parts."""
    return comb(resolution + n_states - 1, n_states - 1)


def grid_resolution(n_states: int, max_points: int) -> int:
    """The largest resolution M >= 2 whose grid has at most ``max_points`` beliefs; 0 when even M = 2
    does not fit (M = 1 is the corners alone, which the sawtooth already keeps)."""
    M = 0
    while grid_size(n_states, M + 1) <= max_points and M < 1 << 16:
        M += 1
    return M if M >= 2 else 0


def _rank_table(S: int, M: int) -> np.ndarray:
    """H (S, M + 2): the rank of a grid point with cumulative counts v (v_i = M * sum_{j >= i} b_j, v_0 = M)
    is sum_{i >= 1} H[i, v_i]; H[i, u] = C(u + S - i - 1, S - i) (u = M + 1 only ever has weight 0)."""
    H = np.zeros((S, M + 2), np.int64)
    for i in range(1, S):
        for u in range(1, M + 2):
            H[i, u] = comb(u + S - i - 1, S - i)
    return H


@functools.lru_cache(maxsize=8)
def _grid(S: int, M: int):
    G = grid_size(S, M)
    if G >= 2**31:
        raise ValueError(f"grid_points: {G} points for S={S}, resolution {M} (expected < 2**31)")
    H = _rank_table(S, M)
    pts = np.zeros((G, S), np.float64)
    for bars in itertools.combinations(range(M + S - 1), S - 1):  # stars and bars
        edges = np.array((-1,) + bars + (M + S - 1,))
        c = np.diff(edges) - 1  # (S,) counts summing to M
        v = np.cumsum(c[::-1])[::-1]  # v_i = sum_{j >= i} c_j
        pts[int(H[np.arange(1, S), v[1:]].sum())] = c / M
    return pts, H.astype(np.int32)


def grid_points(n_states: int, resolution: int) -> np.ndarray:
    """The grid beliefs (G, S) float64, row i the belief of rank i (``interpolation``'s indices)."""
    return _grid(n_states, resolution)[0]


def interpolation(tau, resolution: int):
    """Freudenthal vertices of unnormalised beliefs tau (N, S): indices (N, S) int32 into ``grid_points``
    and weights (N, S), each row summing to the mass of its tau (zero rows: weights 0)."""
    N, S = tau.shape
    M = resolution
    H = jnp.asarray(_grid(S, M)[1])
    mass = jnp.sum(tau, axis=-1)
    b = tau / jnp.where(mass > 0, mass, 1.0)[:, None]
    x = jnp.clip(M * jnp.cumsum(b[:, ::-1], axis=-1)[:, ::-1][:, 1:], 0.0, M)  # (N, S-1) non-increasing
    v = jnp.minimum(jnp.floor(x), M - 1).astype(jnp.int32)  # x = M: floor M - 1, fraction 1
    d = x - v
    # position of each coordinate in the descending order of d, ties in index order (which keeps every vertex
    # non-increasing); pairwise comparisons instead of a sort: O(S^2) but plain vector work on every backend
    n = S - 1
    ar = jnp.arange(n)
    before = (d[:, None, :] > d[:, :, None]) | ((d[:, None, :] == d[:, :, None]) & (ar[None, :] < ar[:, None]))
    pos = jnp.sum(before, axis=-1)  # (N, n): pos[i] = how many coordinates come before i
    at = pos[:, :, None] == ar  # (N, i, k): coordinate i is k-th
    ds = jnp.sum(jnp.where(at, d[:, :, None], 0.0), axis=1)  # (N, n) d in descending order
    lam = jnp.concatenate([1.0 - ds[:, :1], ds[:, :-1] - ds[:, 1:], ds[:, -1:]], axis=-1)  # (N, S)
    rows = jnp.arange(1, S)
    base = jnp.sum(H[rows, v], axis=-1)
    step = H[rows, v + 1] - H[rows, v]  # rank change of one unit more in coordinate i
    # vertex k has one unit more in the k first coordinates of the order
    taken = pos[:, :, None] < jnp.arange(S)  # (N, i, k)
    ranks = base[:, None] + jnp.sum(jnp.where(taken, step[:, :, None], 0), axis=1)
    G = grid_size(S, M)
    w = jnp.maximum(lam, 0.0) * mass[:, None]
    return jnp.clip(ranks, 0, G - 1).astype(jnp.int32), w


def interpolate(idx, w, values):
    """The interpolated upper value sum_k w_k values[idx_k]: (N, S) indices and weights -> (N,)."""
    return jnp.sum(w * values[idx], axis=-1)


def corner_indices(n_states: int, resolution: int) -> np.ndarray:
    """Grid index of each corner belief e_s: (S,) int32."""
    pts = _grid(n_states, resolution)[0]
    rows, cols = np.nonzero(pts == 1.0)
    out = np.zeros(n_states, np.int32)
    out[cols] = rows
    return out
