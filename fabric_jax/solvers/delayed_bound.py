"""Two-step delayed-state upper bound on a POMDP's value (an information relaxation), in JAX.

Tell the agent, at time t, the state of time t - 2. More information cannot lower the optimal value, so the
relaxed problem's value bounds V* from above; the fast informed bound (FIB) is the same relaxation with the state
of time t - 1. The relaxed problem's information state I = (s_{t-2}, (a_{t-2}, o_{t-1}), (a_{t-1}, o_t)) takes
S (A Z)^2 values, so its value V2 is a table, iterated from above (``delayed_table``: every iterate is an upper
bound). At a belief b the relaxation in which s_t is told at t + 2 gives (``delayed_value``)

    U2(b) = max_a1 [ b . r_a1 + gamma sum_o1 max_a2 b . W[a1, o1, a2] ],
    W[a1, o1, a2](s) = sum_x T[a1,s,x] O[a1,x,o1] (r(x,a2) + gamma sum_o2 P(o2 | x, a2) V2(s, (a1,o1), (a2,o2))),

positively homogeneous (read at unnormalised beliefs as FIB is). Where the observations are noisy and every state
can follow every other, FIB is loose at every belief (the state it reveals after one step is worth a lot);
knowing it one step later is worth less: user-study A-POMDP at b0, FIB 161.52 -> U2 147.80 (the optimum is about
139-140). Cost: the table has S (A Z)^2 entries, a sweep O(S^2 (A Z)^2 A); for small dense models only
(``delayed_fits``).

Kernels (pure, jit-able, one model, dense T (A, S, S') and O (A, S', Z)): ``delayed_table``, ``delayed_vectors``,
``delayed_value``; ``delayed_fits`` (host) says whether a model's table is small enough.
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


def delayed_table(T, O, r, gamma, Qf, max_iter: int = 5000, tol: float = 1e-7):
    """The relaxed problem's value V2 (S, P, P) over I = (s_{t-2}, p_{t-2}, p_{t-1}), pairs p = a Z + o;
    T (A, S, S'), O (A, S', Z), r (A, S) expected rewards, Qf (A, S) FIB (an upper bound). Iterated from the
    expectation of FIB's one-step-delayed value (an upper bound on V2), keeping the minimum, so every iterate
    is an upper bound. Returns (V2, sweeps, last residual)."""
    A, S, _ = T.shape
    Z = O.shape[-1]
    P = A * Z
    TO, M = _pieces(T, O)
    Aa = jnp.transpose(TO, (1, 0, 2))  # (s0, p1, x1)
    Zn = jnp.einsum("spx,hx->sph", Aa, jnp.sum(TO, axis=-1))  # (s0, p1, p2) P(p1, p2 observations | s0, actions)
    pos = Zn > 0
    Zs = jnp.where(pos, Zn, 1.0)
    # start: E[V1(s_{t-1}, p_{t-1}) | I], V1 the FIB relaxation's value, >= V2 (it knows more)
    V1 = jnp.max(jnp.einsum("hxy,ay->xha", TO, Qf), axis=-1)  # (x1, p2) unnormalised by P(p2 | x1)
    V0 = jnp.where(pos, jnp.einsum("spx,xh->sph", Aa, V1) / Zs, 0.0)
    rT = r.T  # (y, a)

    def body(c):
        V, _, it = c
        Vn = V.reshape(S, P, A, Z)  # next information state [x1, p2, (a, o)]
        G = rT[None, None] + gamma * jnp.einsum("ayo,xhao->xhya", M, Vn)  # (x1, p2, y, a)
        H = jnp.einsum("hxy,xhya->xha", TO, G)  # (x1, p2, a)
        Q = jnp.einsum("spx,xha->spha", Aa, H)  # (s0, p1, p2, a) unnormalised
        Vnew = jnp.minimum(jnp.where(pos, jnp.max(Q, axis=-1) / Zs, 0.0), V)
        return Vnew, jnp.max(jnp.abs(Vnew - V)), it + 1

    def cond(c):
        V, res, it = c
        return (it < max_iter) & (res > tol * jnp.maximum(1.0, jnp.max(jnp.abs(V))))

    V, res, it = jax.lax.while_loop(cond, body, (V0, jnp.asarray(jnp.inf, V0.dtype), jnp.int32(0)))
    return V, it, res


def delayed_vectors(T, O, r, gamma, V2):
    """W (A, Z, A, S): W[a1, o1, a2](s), the value of doing a1, seeing o1, doing a2 from state s (unnormalised
    by the observations' probability), with the relaxed value V2 (S, P, P) once s is told."""
    A, S, _ = T.shape
    Z = O.shape[-1]
    TO, M = _pieces(T, O)
    Aa = jnp.transpose(TO, (1, 0, 2)).reshape(S, A, Z, S)  # (s, a1, o1, x)
    V = V2.reshape(S, A, Z, A, Z)  # (s, a1, o1, a2, o2)
    cont = r.T[None, None, None] + gamma * jnp.einsum("bxo,sacbo->sacxb", M, V)  # (s, a1, o1, x, a2)
    W = jnp.einsum("sacx,sacxb->acbs", Aa, cont)
    return W


def delayed_value(W, r, gamma, tau):
    """U2 at unnormalised beliefs tau (N, S) -> (N,); W (A, Z, A, S) from ``delayed_vectors``, r (A, S)."""
    inner = jnp.einsum("ns,acbs->nacb", tau, W)  # (N, a1, o1, a2)
    return jnp.max(tau @ r.T + gamma * jnp.sum(jnp.max(inner, axis=-1), axis=-1), axis=-1)
