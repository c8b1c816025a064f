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
after one step is worth a lot); knowing it later is worth less: user-study A-POMDP at b0, k = 1, 2, 3, 4: 161.52,
147.80, 142.72, 140.70 (the best policies simulate at about 139.7). Cost: the table has S (A Z)^k entries (user
study: 58,800, 4.1e6 and 2.9e8), a sweep O(S^2 (A Z)^k A), a read O((A Z)^(k-1) A S) per belief; for small dense
models only (``delayed_fits``, ``delayed_bytes``). With MacQueen's shifts (``delayed_table``) and each table started
from the one before, the user study's tables to a relative residual of 1e-5 take 38, 32 and 26 sweeps (k = 4:
140.696 at b0, about 300 CPU s on the 2-core VM; without the shifts 200 sweeps, 1,905 s, gave 140.70).

Kernels (pure, jit-able, one model, dense T (A, S, S') and O (A, S', Z)): ``delayed_table``, ``delayed_vectors``,
``delayed_value``; ``delayed_fits`` (host) says whether a model's two-step table is small enough, ``delayed_bytes``
(host) how big the k-step one is and what its build holds.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

__all__ = ["delayed_fits", "delayed_bytes", "delayed_table", "delayed_vectors", "delayed_value", "DELAYED_WORK"]

DELAYED_WORK = 1 << 24  # S^2 (A Z)^2 A: multiply-adds of one sweep of the table ("auto" uses it below this)


def delayed_fits(n_states: int, n_actions: int, n_obs: int, work: int = DELAYED_WORK) -> bool:
    """Whether one sweep of the two-step table costs at most ``work`` multiply-adds (user study: 3.5e6)."""
    P = n_actions * n_obs
    return n_states * n_states * P * P * n_actions <= work


def delayed_bytes(n_states: int, n_actions: int, n_obs: int, k: int, itemsize: int = 4,
                  chunk_elems: int = None) -> tuple[int, int, int]:
    """Sizes of the k-step bound, host arithmetic: (values of its table S (A Z)^k, peak bytes of building it,
    bytes of its vectors). The build holds the table and the sweep's new one, then the table beside the vectors'
    table-sized product; with them the later pairs' product ((A Z)^(k-1), S, S) and their observations'
    probabilities, the (k-1)-step table, and a block's temporaries (a few ``chunk_elems``); four tables in all,
    with room (user study, k = 4: 2.9e8 values, 5.5 GB estimated; the process peaked at 5.3 GB RSS building
    k = 2, 3, 4 in ``benchmarks/bench_delayed_bound.py``)."""
    S, P = int(n_states), int(n_actions) * int(n_obs)
    H = P ** (k - 1)
    n = S * P ** k
    chunk = CHUNK_ELEMS if chunk_elems is None else chunk_elems
    peak = itemsize * (4 * n + H * S * S + S * H + S * H + 4 * min(chunk, n * int(n_actions)))
    vec = itemsize * sum(P ** (j - 1) * int(n_actions) * S for j in range(1, k + 1))
    return n, peak, vec


def _pieces(T, O):
    """TO (P, S, S'): T[a] diag(O[a, :, o]) per pair p = a Z + o; M (A, S, Z): P(o | s, a)."""
    A, S, _ = T.shape
    Z = O.shape[-1]
    TO = jnp.einsum("axy,ayo->aoxy", T, O).reshape(A * Z, S, S)
    M = jnp.einsum("ayz,azo->ayo", T, O)
    return TO, M


CHUNK_ELEMS = 1 << 25  # (s0, p1, later pairs, a) elements of one block of a sweep's action values
SHIFT_MARGIN = 2e-6  # relative: float32 rounding of one sweep, with room (user study k = 3: 5.8e-7 measured, f64)


def delayed_table(T, O, r, gamma, Qf, max_iter: int = 5000, tol: float = 1e-7, k: int = 2, prev=None,
                  chunk_elems: int = CHUNK_ELEMS, shift: bool = True, margin: float = SHIFT_MARGIN):
    """The relaxed problem's value V (S, P, ..., P) (k pair axes) over I = (s_{t-k}, p_{t-k}, ..., p_{t-1}), pairs
    p = a Z + o; T (A, S, S'), O (A, S', Z), r (A, S) expected rewards, Qf (A, S) FIB (an upper bound). Iterated
    from above, keeping the minimum, so every iterate is an upper bound: from E[max_a Qf(s_t, a) | I] (the
    relaxation that tells s_t now), or with ``prev`` (an upper bound on the (k-1)-step table, e.g. this function's
    result for k - 1) from E[prev(s_{t-k+1}, p_{t-k+1}, ...) | I], which knows more and is nearer.

    ``shift`` (MacQueen's bound): the relaxed problem is a discounted MDP over I, so for the sweep's Bellman image
    TV of an upper bound V, with e = max_I (TV - V) < 0, V* <= TV + gamma e / (1 - gamma): where a whole sweep
    lowers every entry, the table moves down by that constant too (e raised by ``margin`` max |V| first, for the
    sweep's float32 rounding). Every iterate stays an upper bound; on the user study the slow constant mode of
    the error (rate gamma = 0.98) goes in a few sweeps: k = 3 within 0.05 of its limit after 30 sweeps (364
    without). A sweep's action values are formed in blocks of (A Z)^j later pairs, at most ``chunk_elems``
    elements each, written into the new table in place (k = 4 on the user study: 70 blocks of 2.1e7, a 2.9e8-value
    table, two of them alive). Entries of impossible I (probability 0) hold an arbitrary finite value (never read
    with a positive weight). Returns (V, sweeps, last residual)."""
    A, S, _ = T.shape
    Z = O.shape[-1]
    P = A * Z
    TO, M = _pieces(T, O)
    F = jnp.eye(S, dtype=T.dtype)[None]  # (h', x1, y): the k - 1 later pairs' product
    for _ in range(k - 1):
        F = jnp.einsum("hxy,pyz->hpxz", F, TO).reshape(-1, S, S)
    Hn = F.shape[0]
    Fs = jnp.sum(F, axis=-1)  # (h', x1) P(observations of h' | x1, actions of h')
    Aa = jnp.transpose(TO, (1, 0, 2))  # (s0, p1, x1)
    rT = r.T  # (y, a)
    CH = 1
    while CH * P <= Hn and S * P * CH * P * A <= chunk_elems:
        CH *= P
    NC = Hn // CH
    qf = jnp.max(Qf, axis=0)
    prev_r = None if prev is None else prev.reshape(S, Hn)

    def norm(h0, n):  # (s0, p1, n): P(observations | s0, actions) > 0, and it (1 where 0)
        Zn = jnp.einsum("spx,hx->sph", Aa, jax.lax.dynamic_slice_in_dim(Fs, h0, n, axis=0))
        pos = Zn > 0
        return pos, jnp.where(pos, Zn, 1.0)

    def init_block(i, V):
        h0 = i * CH
        pos, Zs = norm(h0, CH)
        if prev_r is None:
            V0 = jnp.einsum("spx,hxy,y->sph", Aa, jax.lax.dynamic_slice_in_dim(F, h0, CH, axis=0), qf)
        else:  # prev[x1, h'] is normalised given (x1, h'): weight it by P(h' | x1)
            V0 = jnp.einsum("spx,hx,xh->sph", Aa, jax.lax.dynamic_slice_in_dim(Fs, h0, CH, axis=0),
                            jax.lax.dynamic_slice_in_dim(prev_r, h0, CH, axis=1))
        return jax.lax.dynamic_update_slice_in_dim(V, jnp.where(pos, V0 / Zs, 0.0), h0, axis=2)

    V0 = jax.lax.fori_loop(0, NC, init_block, jnp.zeros((S, P, Hn), T.dtype))

    def body(c):
        # the table is Vs + off (off a scalar, <= 0, the shifts so far): T(Vs + off) = T(Vs) + gamma off
        Vs, off, _, _, it = c
        Vn = Vs.reshape(S, Hn, A, Z)  # next information state [x1, h', (a, o)]

        def block(i, bc):
            Vout, e, drop, vmax = bc
            h0 = i * CH
            pos, Zs = norm(h0, CH)
            Vc, Fc = jax.lax.dynamic_slice_in_dim(Vn, h0, CH, axis=1), jax.lax.dynamic_slice_in_dim(F, h0, CH, axis=0)
            G = rT[None, None] + gamma * jnp.einsum("ayo,xhao->xhya", M, Vc)  # (x1, h', y, a)
            H = jnp.einsum("hxy,xhya->xha", Fc, G)  # (x1, h', a)
            tv = jnp.max(jnp.einsum("spx,xha->spha", Aa, H), axis=-1) / Zs + (gamma - 1.0) * off  # T(V) - off
            old = jax.lax.dynamic_slice_in_dim(Vs, h0, CH, axis=2)
            new = jnp.where(pos, jnp.minimum(tv, old), 0.0)
            e = jnp.maximum(e, jnp.max(jnp.where(pos, tv - old, -jnp.inf)))
            drop = jnp.maximum(drop, jnp.max(old - new))
            vmax = jnp.maximum(vmax, jnp.max(jnp.abs(old)))
            return jax.lax.dynamic_update_slice_in_dim(Vout, new, h0, axis=2), e, drop, vmax

        ninf = jnp.asarray(-jnp.inf, Vs.dtype)
        Vs, e, drop, vmax = jax.lax.fori_loop(0, NC, block, (jnp.empty_like(Vs), ninf, jnp.zeros((), Vs.dtype),
                                                             jnp.zeros((), Vs.dtype)))
        ee = e + margin * (vmax + jnp.abs(off))
        step = jnp.where(shift & (ee < 0), gamma * ee / (1.0 - gamma), 0.0)  # where e < 0, min(TV, V) is TV
        return Vs, off + step, drop - step, vmax + jnp.abs(off), it + 1

    def cond(c):
        _, _, res, scale, it = c
        return (it < max_iter) & (res > tol * jnp.maximum(1.0, scale))

    zero = jnp.zeros((), V0.dtype)
    Vs, off, res, _, it = jax.lax.while_loop(cond, body, (V0, zero, jnp.asarray(jnp.inf, V0.dtype), zero,
                                                          jnp.int32(0)))
    return (Vs + off).reshape((S,) + (P,) * k), it, res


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
