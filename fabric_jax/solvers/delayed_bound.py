"""Delayed-state upper bounds on a POMDP's value (information relaxations), in JAX.

Tell the agent, at time t, the state of time t - k. More information cannot lower the optimal value, so the
relaxed problem's value bounds V* from above; the fast informed bound (FIB) is k = 1. The relaxed problem's
information state I = (s_{t-k}, (a_{t-k}, o_{t-k+1}), ..., (a_{t-1}, o_t)) takes S (A Z)^k values, so its value
V_k is a table, iterated from above (``delayed_table``: every iterate is an upper bound). At a belief b the
relaxation in which s_t is told at t + k gives (``delayed_vectors``, ``delayed_value``), for k = 2,

    U2(b) = max_a1 [ b . r_a1 + gamma sum_o1 max_a2 b . W[a1, o1, a2] ],
    W[a1, o1, a2](s) = sum_x T[a1,s,x] O[a1,x,o1] (r(x,a2) + gamma sum_o2 P(o2 | x, a2) V2(s, (a1,o1), (a2,o2))),

(k levels of max and sum for k steps), positively homogeneous (read at unnormalised beliefs as FIB is). Where the
observations are noisy and every state can follow every other, FIB is loose at every belief (the state it reveals
after one step is worth a lot); knowing it later is worth less: user-study A-POMDP at b0, k = 1, 2, 3: 161.52,
147.80, 142.72 (the best policies simulate at about 139.7). Cost: the table has S (A Z)^k entries (user study:
58,800 and 4.1e6; k = 3 takes 364 sweeps from the two-step table lifted), a sweep O(S^2 (A Z)^k A), a read
O((A Z)^(k-1) A S) per belief; for small dense models only (``delayed_fits``).

Kernels (pure, jit-able, one model, dense T (A, S, S') and O (A, S', Z)): ``delayed_table``, ``delayed_vectors``,
``delayed_value``; ``delayed_fits`` (host) says whether a model's two-step table is small enough.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

__all__ = ["delayed_fits", "delayed_table", "delayed_vectors", "delayed_value", "DELAYED_WORK"]

DELAYED_WORK = 1 << 24  # S^2 (A Z)^2 A: multiply-adds of one sweep of the table ("auto" uses it below this)


def delayed_fits(n_states: int, n_actions: int, n_obs: int, work: int = DELAYED_WORK) -> bool:
    """Whether one sweep of the two-step table costs at most ``work`` multiply-adds (user study: 3.5e6)."""
    P = n_actions * n_obs
    return n_states * n_states * P * P * n_actions <= work


def _pieces(T, O):
    """TO (P, S, S'): T[a] diag(O[a, :, o]) per pair p = a Z + o; M (A, S, Z): P(o | s, a)."""
    A, S, _ = T.shape
    Z = O.shape[-1]
    TO = jnp.einsum("axy,ayo->aoxy", T, O).reshape(A * Z, S, S)
    M = jnp.einsum("ayz,azo->ayo", T, O)
    return TO, M


CHUNK_ELEMS = 1 << 25  # (s0, p1, later pairs, a) elements of one block of a sweep's action values


def delayed_table(T, O, r, gamma, Qf, max_iter: int = 5000, tol: float = 1e-7, k: int = 2, prev=None,
                  chunk_elems: int = CHUNK_ELEMS):
    """The relaxed problem's value V (S, P, ..., P) (k pair axes) over I = (s_{t-k}, p_{t-k}, ..., p_{t-1}), pairs
    p = a Z + o; T (A, S, S'), O (A, S', Z), r (A, S) expected rewards, Qf (A, S) FIB (an upper bound). Iterated
    from above, keeping the minimum, so every iterate is an upper bound: from E[max_a Qf(s_t, a) | I] (the
    relaxation that tells s_t now), or with ``prev`` (an upper bound on the (k-1)-step table, e.g. this function's
    result for k - 1) from E[prev(s_{t-k+1}, p_{t-k+1}, ...) | I], which knows more and is nearer (user study, k = 3:
    364 sweeps instead of 637). A sweep's action values are formed in blocks of (A Z)^j later pairs, at most
    ``chunk_elems`` elements each (k = 4 on the user study: 70 blocks of 2.1e7, a 288e6-value table). Returns
    (V, sweeps, last residual)."""
    A, S, _ = T.shape
    Z = O.shape[-1]
    P = A * Z
    TO, M = _pieces(T, O)
    F = jnp.eye(S, dtype=T.dtype)[None]  # (h', x1, y): the k - 1 later pairs' product
    for _ in range(k - 1):
        F = jnp.einsum("hxy,pyz->hpxz", F, TO).reshape(-1, S, S)
    Hn = F.shape[0]
    Aa = jnp.transpose(TO, (1, 0, 2))  # (s0, p1, x1)
    Zn = jnp.einsum("spx,hx->sph", Aa, jnp.sum(F, axis=-1))  # (s0, p1, h') P(observations | s0, actions)
    pos = Zn > 0
    Zs = jnp.where(pos, Zn, 1.0)
    if prev is None:
        V0 = jnp.einsum("spx,hxy,y->sph", Aa, F, jnp.max(Qf, axis=0))
    else:  # prev[x1, h'] is normalised given (x1, h'): weight it by P(h' | x1)
        V0 = jnp.einsum("spx,hx,xh->sph", Aa, jnp.sum(F, axis=-1), prev.reshape(S, Hn))
    V0 = jnp.where(pos, V0 / Zs, 0.0)
    rT = r.T  # (y, a)
    CH = 1
    while CH * P <= Hn and S * P * CH * P * A <= chunk_elems:
        CH *= P
    NC = Hn // CH

    def q_max(Vn, h0, n):  # (s0, p1, n): max_a of the unnormalised action values for later pairs h0 .. h0 + n
        Vc, Fc = jax.lax.dynamic_slice_in_dim(Vn, h0, n, axis=1), jax.lax.dynamic_slice_in_dim(F, h0, n, axis=0)
        G = rT[None, None] + gamma * jnp.einsum("ayo,xhao->xhya", M, Vc)  # (x1, h', y, a)
        H = jnp.einsum("hxy,xhya->xha", Fc, G)  # (x1, h', a)
        return jnp.max(jnp.einsum("spx,xha->spha", Aa, H), axis=-1)

    def body(c):
        V, _, it = c
        Vn = V.reshape(S, Hn, A, Z)  # next information state [x1, h', (a, o)]
        if NC == 1:
            Qm = q_max(Vn, 0, Hn)
        else:
            Qm = jax.lax.map(lambda i: q_max(Vn, i * CH, CH), jnp.arange(NC))  # (NC, s0, p1, CH)
            Qm = jnp.moveaxis(Qm, 0, 2).reshape(S, P, Hn)
        Vnew = jnp.minimum(jnp.where(pos, Qm / Zs, 0.0), V)
        return Vnew, jnp.max(jnp.abs(Vnew - V)), it + 1

    def cond(c):
        V, res, it = c
        return (it < max_iter) & (res > tol * jnp.maximum(1.0, jnp.max(jnp.abs(V))))

    V, res, it = jax.lax.while_loop(cond, body, (V0, jnp.asarray(jnp.inf, V0.dtype), jnp.int32(0)))
    return V.reshape((S,) + (P,) * k), it, res


def delayed_vectors(T, O, r, gamma, V):
    """The bound's vectors for a table V (S, P^k) of ``delayed_table``: a tuple w_1..w_k, w_j (P^(j-1), A, S):
    w_j[h, a](s) the expected reward of doing a after the j - 1 pairs h from state s (unnormalised by their
    observations' probability), w_k also gamma times the relaxed value once s is told."""
    A, S, _ = T.shape
    Z = O.shape[-1]
    P = A * Z
    k = V.ndim - 1
    TO, M = _pieces(T, O)
    C = jnp.eye(S, dtype=T.dtype)[:, None, :]  # (s, h, y): P(s_{t+j} = y, observations of h | s_t = s, actions)
    ws = []
    for j in range(1, k + 1):
        w = jnp.einsum("shy,ya->has", C, r.T)
        if j == k:
            Vj = V.reshape(S, P ** (k - 1), A, Z)
            w = w + gamma * jnp.einsum("shy,ayo,shao->has", C, M, Vj)
        ws.append(w)
        if j < k:
            C = jnp.einsum("shx,pxy->shpy", C, TO).reshape(S, -1, S)
    return tuple(ws)


def delayed_value(ws, gamma, tau):
    """The bound at unnormalised beliefs tau (N, S) -> (N,) from ``delayed_vectors``' tuple: the depth-k
    recursion max_a1 [tau . w_1 + gamma sum_o1 max_a2 [tau . w_2 + ...]], deepest level first."""
    N = tau.shape[0]
    k = len(ws)
    A = ws[0].shape[1]
    val = None
    for j in range(k, 0, -1):
        q = jnp.einsum("ns,has->nha", tau, ws[j - 1])  # (N, P^(j-1), A)
        if val is not None:
            q = q + gamma * jnp.sum(val.reshape(N, q.shape[1], A, -1), axis=-1)
        val = jnp.max(q, axis=-1)  # (N, P^(j-1))
    return val[:, 0]
