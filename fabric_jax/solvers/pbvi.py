"""Batched point-based POMDP solver with a lower and an upper bound, in JAX.

One solve keeps, per model, a fixed-capacity belief set ``B`` (slot 0 is ``b0``)
that grows by reachable-belief expansion, and iterates:

1. **Lower bound** — a full point-based (PBVI) backup at every belief of ``B`` in
   parallel. The alpha set is one vector per belief slot plus the ``A`` blind-policy
   vectors ("always do a", exact values, so valid lower bounds). A belief keeps its
   previous vector when the backup is not better there (Perseus' rule), so the
   value at every belief of ``B`` never decreases. Each vector remembers its action
   and, per observation, the vector it continues with: a policy graph. ``sweeps``
   cheap Jacobi sweeps then evaluate that graph (alpha_k <- r_a + gamma sum_z
   P_a,z alpha_succ(k,z), O(K Z S^2) each instead of the backup's O(B A Z K S)),
   kept where better at the vector's own belief (point-based policy iteration).
   Every vector is the value of a conditional plan, so ``max_k alpha_k . b`` is a
   lower bound everywhere. With gamma near 1 (the A-POMDP: 0.98) this is what
   makes the lower bound converge in tens of iterations instead of hundreds.
2. **Upper bound** — the fast informed bound (FIB, an upper bound tighter than
   QMDP, iterated from ``max r / (1 - gamma)`` downwards so every iterate is an
   upper bound) and, with ``upper="sawtooth"``, point upper values at the beliefs
   of ``B`` improved by Bellman backups through a sawtooth interpolation
   (Hauskrecht 2000): at a successor belief t, anchor j with ratio
   rho = min_s t(s) / b_j(s) gives V(t) <= rho ub_j + U(t - rho b_j), with U the
   corner values (classic sawtooth) or FIB (tighter where the remainder is
   interior); the best anchor per successor is chosen in the full backup, then
   ``sweeps`` cheap sweeps reuse those anchors with the improving point values.
3. **Expansion** — ``n_walkers`` belief trajectories from ``b0`` take actions greedy
   on the upper bound (one-step lookahead, like HSVI), greedy on the lower bound,
   or random, sample observations from ``P(z | b, a)``, and add each new belief to
   a free slot of ``B`` when its L1 distance to every belief of ``B`` exceeds
   ``min_dist``. Walkers restart from ``b0`` after ``horizon`` steps.

The loop stops when the gap at ``b0`` is within ``atol + tol * max(|lower|, |upper|)``,
when neither bound at ``b0`` moved by more than ``stall_tol`` (relative) for
``stall_iter`` iterations, or after ``max_iter`` iterations; ``Policy.converged`` says
whether the gap was reached, ``Policy.iterations`` how many iterations ran. Everything
is jitted with static shapes; ``solve_pomdp_batch`` vmaps the solve over a stacked batch
of models of equal shape inside one ``jit``. ``solve_pomdp(..., time_limit=S)`` runs the
same iterations in chunks (one compile) and stops when S seconds of solving are spent.

Cost per iteration and model: O(B·A·Z·K·S) for the lower backup (K = B + A) and,
with the sawtooth, O(B·A·Z·B·S) for the upper backup; beliefs are processed in
chunks of ``chunk`` to bound memory. Sweeps cost O(K·Z·S²) (lower) and O(B·A·Z)
(upper) each.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import time

import jax
import jax.numpy as jnp
import numpy as np

from fabric_jax.models.pomdp import POMDP, ModelError, Problem, check
from fabric_jax.solvers.policy import Policy

__all__ = ["PBVIConfig", "solve_pomdp", "solve_pomdp_batch", "fib_bound", "blind_alphas"]

_NEG = -1e30


@dataclasses.dataclass(frozen=True)
class PBVIConfig:
    """Solver settings (hashable: static under ``jit``; each distinct config compiles once).

    n_beliefs: belief-set capacity (slot 0 is b0).
    n_alphas: alpha capacity of the returned policy; None keeps every distinct vector
        (n_beliefs + A slots). Smaller: the vectors maximal at most beliefs are kept
        (always the one maximal at b0).
    max_iter: iterations (one lower backup, one upper backup, one expansion step each).
    tol, atol: stop when upper - lower <= atol + tol * max(|lower|, |upper|) at b0.
    upper: "sawtooth" (FIB + point-set sawtooth updates) or "fib" (FIB only; cheaper).
    n_walkers, horizon: expansion trajectories and their length before restarting at b0.
    explore: probability of a random action in expansion; ub_greedy: probability of the
        upper-bound-greedy action (else lower-bound-greedy).
    min_dist: L1 distance under which a new belief counts as already in the set.
    chunk: beliefs per backup chunk (memory O(chunk·A·Z·K) per model).
    sweeps: policy-graph evaluation sweeps per iteration, for both bounds (0: plain PBVI).
    stall_iter, stall_tol: stop (unconverged) when neither bound at b0 moved by more than
        stall_tol * max(1, |bound|) for stall_iter iterations.
    fib_iter, fib_tol: FIB iteration cap and relative residual tolerance.
    """

    n_beliefs: int = 256
    n_alphas: int | None = None
    max_iter: int = 300
    tol: float = 1e-3
    atol: float = 1e-6
    upper: str = "sawtooth"
    n_walkers: int = 16
    horizon: int = 60
    explore: float = 0.1
    ub_greedy: float = 0.5
    min_dist: float = 1e-3
    chunk: int = 64
    sweeps: int = 30
    stall_iter: int = 25
    stall_tol: float = 1e-4
    fib_iter: int = 5000
    fib_tol: float = 1e-7

    def __post_init__(self):
        errs = []
        if self.n_beliefs < 1:
            errs.append(f"n_beliefs={self.n_beliefs} (expected >= 1)")
        if self.n_alphas is not None and self.n_alphas < 1:
            errs.append(f"n_alphas={self.n_alphas} (expected >= 1 or None)")
        if self.max_iter < 0:
            errs.append(f"max_iter={self.max_iter} (expected >= 0)")
        if self.upper not in ("sawtooth", "fib"):
            errs.append(f"upper={self.upper!r} (expected 'sawtooth' or 'fib')")
        if not (0.0 <= self.explore <= 1.0 and 0.0 <= self.ub_greedy <= 1.0 and self.explore + self.ub_greedy <= 1.0):
            errs.append(f"explore={self.explore}, ub_greedy={self.ub_greedy} (expected probabilities summing to <= 1)")
        if self.n_walkers < 1 or self.horizon < 1 or self.chunk < 1:
            errs.append(f"n_walkers={self.n_walkers}, horizon={self.horizon}, chunk={self.chunk} (expected >= 1)")
        if self.stall_iter < 1 or self.stall_tol < 0:
            errs.append(f"stall_iter={self.stall_iter}, stall_tol={self.stall_tol} (expected >= 1, >= 0)")
        if self.sweeps < 0:
            errs.append(f"sweeps={self.sweeps} (expected >= 0)")
        if self.tol < 0 or self.atol < 0:
            errs.append(f"tol={self.tol}, atol={self.atol} (expected >= 0)")
        if errs:
            raise ValueError("PBVIConfig: " + "; ".join(errs))

    @property
    def chunk_size(self) -> int:
        return math.gcd(self.n_beliefs, min(self.chunk, self.n_beliefs))


# --------------------------------------------------------------------------- bounds used for initialisation


def blind_alphas(T, r, gamma):
    """Values of the blind policies "always do a": (A, S), solving (I - gamma T_a) alpha_a = r_a."""
    S = T.shape[-1]
    eye = jnp.eye(S, dtype=T.dtype)
    return jax.vmap(lambda Ta, ra: jnp.linalg.solve(eye - gamma * Ta, ra))(T, r)


def fib_bound(T, O, r, gamma, max_iter=5000, tol=1e-7):
    """Fast informed bound Q_F (A, S), iterated from max r / (1-gamma) (an upper bound at every step).

    Q[a,s] = r[a,s] + gamma sum_z max_a' sum_s' T[a,s,s'] O[a,s',z] Q[a',s'].
    Returns (Q, iterations, residual).
    """
    M = T[..., None] * O[:, None, :, :]  # (A, S, S', Z)
    q0 = jnp.full_like(r, jnp.max(r) / (1.0 - gamma))

    def body(c):
        Q, _, it = c
        nxt = jnp.einsum("astz,bt->aszb", M, Q)  # (A, S, Z, A')
        Qn = r + gamma * jnp.sum(jnp.max(nxt, axis=-1), axis=-1)
        Qn = jnp.minimum(Qn, Q)  # monotone from above; min keeps float noise from rising
        return Qn, jnp.max(jnp.abs(Qn - Q)), it + 1

    def cond(c):
        Q, res, it = c
        return (it < max_iter) & (res > tol * jnp.maximum(1.0, jnp.max(jnp.abs(Q))))

    Q, res, it = jax.lax.while_loop(cond, body, (q0, jnp.asarray(jnp.inf, r.dtype), jnp.int32(0)))
    return Q, it, res


# --------------------------------------------------------------------------- the solver core (one model)


def _parts(T, O, R, gamma, b0, config: PBVIConfig, pre=None):
    """The solver as (init(key) -> state, run(state, it_limit) -> state, finish(state) -> (Policy, n_beliefs),
    pre = (blind, Qf)): ``run`` can be called repeatedly (anytime solving under a wall-clock limit)."""
    dt = jnp.result_type(float)
    T, O, R, gamma, b0 = (jnp.asarray(x, dt) for x in (T, O, R, gamma, b0))
    A, S, _ = T.shape
    Z = O.shape[-1]
    NB = config.n_beliefs
    C = config.chunk_size
    NW = config.n_walkers
    K = NB + A
    sawtooth = config.upper == "sawtooth"

    r = jnp.sum(T * R, axis=-1)  # (A, S)
    M = T[..., None] * O[:, None, :, :]  # (A, S, S', Z)
    Oz = jnp.transpose(O, (0, 2, 1))  # (A, Z, S')
    if pre is None:
        blind = blind_alphas(T, r, gamma)  # (A, S)
        Qf, _, _ = fib_bound(T, O, r, gamma, config.fib_iter, config.fib_tol)
    else:
        blind, Qf = (jnp.asarray(x, dt) for x in pre)
    vc0 = jnp.max(Qf, axis=0)  # corner upper values (S,), improved by backups at the corners
    ar_a = jnp.arange(A)
    blind_succ = jnp.broadcast_to((NB + ar_a)[:, None], (A, Z)).astype(jnp.int32)  # "always a" loops on itself

    def tau_of(Bc):
        """Unnormalised successor beliefs (C, A, Z, S') = O[a,s',z] sum_s b(s) T[a,s,s']."""
        bt = jnp.einsum("cs,ast->cat", Bc, T)
        return bt[:, :, None, :] * Oz[None]

    def saw_terms(tau, B, bvalid, ub, vc):
        """Sawtooth pieces at unnormalised beliefs tau (..., S).

        With anchor point j and ratio rho_j = min_s tau(s) / b_j(s), convexity gives
        V(tau) <= rho_j ub_j + U(tau - rho_j b_j) for any upper bound U of the remainder:
        the corner values (classic sawtooth) or FIB. Returns the FIB value at tau, the
        corner value tau . vc, FIB's action values at tau (..., A), and the best anchor
        j with its ratio (the anchor minimising the FIB-remainder bound).
        """
        tq = jnp.einsum("...s,as->...a", tau, Qf)  # (..., A)
        fib = jnp.max(tq, axis=-1)
        corner = tau @ vc
        pos = B > 0
        inv = jnp.where(pos, 1.0 / jnp.where(pos, B, 1.0), 0.0)  # (NB, S)
        ratio = jnp.min(jnp.where(pos, tau[..., None, :] * inv, jnp.inf), axis=-1)  # (..., NB)
        ratio = jnp.where(bvalid & jnp.isfinite(ratio), ratio, 0.0)
        bq = B @ Qf.T  # (NB, A)
        rem = ratio * ub + jnp.max(tq[..., None, :] - ratio[..., None] * bq, axis=-1)  # (..., NB)
        coef = jnp.where(bvalid, ub - B @ vc, 0.0)
        rem = jnp.minimum(rem, corner[..., None] + jnp.minimum(0.0, ratio * coef))
        rem = jnp.where(bvalid, rem, jnp.inf)
        j = jnp.argmin(rem, axis=-1).astype(jnp.int32)
        rj = jnp.take_along_axis(ratio, j[..., None], axis=-1)[..., 0]
        return fib, corner, tq, j, rj

    def saw_value(fib, corner, tq, j, rj, ub, coef, bq):
        """The upper bound from the pieces of ``saw_terms`` with (possibly newer) point values ub;
        coef = ub - B @ vc (valid slots), bq = B @ Qf.T."""
        rem_fib = rj * ub[j] + jnp.max(tq - rj[..., None] * bq[j], axis=-1)
        rem_cor = corner + jnp.minimum(0.0, rj * coef[j])
        return jnp.minimum(fib, jnp.minimum(rem_fib, rem_cor))

    def u_hom(tau, B, bvalid, ub, vc):
        """Upper bound, positively homogeneous, at unnormalised beliefs tau (..., S) -> (...)."""
        if not sawtooth:
            return jnp.max(jnp.einsum("...s,as->...a", tau, Qf), axis=-1)
        coef = jnp.where(bvalid, ub - B @ vc, 0.0)
        return saw_value(*saw_terms(tau, B, bvalid, ub, vc), ub, coef, B @ Qf.T)

    def upper_q(Bc, B, bvalid, ub, vc):
        """Upper-bound action values at beliefs Bc: (C, A)."""
        tau = tau_of(Bc)
        return Bc @ r.T + gamma * jnp.sum(u_hom(tau, B, bvalid, ub, vc), axis=-1)

    def all_alphas(alphas, acts, bvalid):
        return (jnp.concatenate([alphas, blind]), jnp.concatenate([acts, ar_a.astype(jnp.int32)]),
                jnp.concatenate([bvalid, jnp.ones((A,), bool)]))

    def best_index(beliefs, al, av):
        v = jnp.where(av, beliefs @ al.T, _NEG)
        return jnp.argmax(v, axis=-1), jnp.max(v, axis=-1)

    def best_alpha(beliefs, al, ac, av):
        k, v = best_index(beliefs, al, av)
        return al[k], ac[k], v

    # ---- lower bound: full point-based backup, then cheap sweeps over the fixed policy graph

    def lower_backup(B, bvalid, alphas, acts, succ):
        al, ac, av = all_alphas(alphas, acts, bvalid)
        sc = jnp.concatenate([succ, blind_succ])
        proj = gamma * jnp.einsum("astz,kt->azks", M, al)  # (A, Z, K, S)

        def chunk_fn(Bc):
            vals = jnp.where(av, jnp.einsum("azks,cs->cazk", proj, Bc), _NEG)
            idx = jnp.argmax(vals, axis=-1)  # (C, A, Z)
            sel = proj[ar_a[None, :, None], jnp.arange(Z)[None, None, :], idx]  # (C, A, Z, S)
            alpha_ca = r[None] + jnp.sum(sel, axis=2)  # (C, A, S)
            q = jnp.einsum("cas,cs->ca", alpha_ca, Bc)
            a_new = jnp.argmax(q, axis=-1)
            new_alpha = jnp.take_along_axis(alpha_ca, a_new[:, None, None], axis=1)[:, 0]
            new_succ = jnp.take_along_axis(idx, a_new[:, None, None], axis=1)[:, 0].astype(jnp.int32)  # (C, Z)
            new_val = jnp.max(q, axis=-1)
            k_old, old_val = best_index(Bc, al, av)
            keep = old_val > new_val
            return (jnp.where(keep[:, None], al[k_old], new_alpha),
                    jnp.where(keep, ac[k_old], a_new.astype(jnp.int32)),
                    jnp.where(keep[:, None], sc[k_old], new_succ))

        na, nc, ns = jax.lax.map(chunk_fn, B.reshape(NB // C, C, S))
        na, nc, ns = na.reshape(NB, S), nc.reshape(NB), ns.reshape(NB, Z)
        return (jnp.where(bvalid[:, None], na, alphas), jnp.where(bvalid, nc, acts),
                jnp.where(bvalid[:, None], ns, succ))

    def lower_sweeps(B, bvalid, alphas, acts, succ):
        """Evaluate the policy graph (action, successor vector per observation) by ``sweeps`` Jacobi
        sweeps; a node takes its new vector only where that is better at its own belief."""
        Ta, Oa, ra = T[acts], O[acts], r[acts]  # (NB, S, S'), (NB, S', Z), (NB, S)

        def sweep(_, al_nb):
            al = jnp.concatenate([al_nb, blind])
            G = jnp.einsum("kzt,ktz->kt", al[succ], Oa)  # (NB, S')
            cand = ra + gamma * jnp.einsum("kst,kt->ks", Ta, G)
            better = bvalid & (jnp.sum(cand * B, -1) >= jnp.sum(al_nb * B, -1))
            return jnp.where(better[:, None], cand, al_nb)

        return jax.lax.fori_loop(0, config.sweeps, sweep, alphas)

    # ---- upper bound: full sawtooth backup (choosing each successor's anchor), then cheap sweeps

    def upper_backup(B, bvalid, ub, vc):
        def structure(Bc):
            return saw_terms(tau_of(Bc), B, bvalid, ub, vc)

        fib, cor, tq, j, rj = jax.lax.map(structure, B.reshape(NB // C, C, S))
        fib, cor, j, rj = (x.reshape((NB, A, Z)) for x in (fib, cor, j, rj))
        tq = tq.reshape((NB, A, Z, A))
        cstruct = structure(jnp.eye(S, dtype=dt))  # the corners are beliefs too
        rb, rc = B @ r.T, r.T  # (NB, A), (S, A)
        bq = B @ Qf.T

        def sweep(_, ub):
            coef = jnp.where(bvalid, ub - B @ vc, 0.0)
            q = rb + gamma * jnp.sum(saw_value(fib, cor, tq, j, rj, ub, coef, bq), axis=-1)
            return jnp.where(bvalid, jnp.minimum(ub, jnp.max(q, axis=-1)), ub)

        ub = jax.lax.fori_loop(0, max(1, config.sweeps), sweep, ub)
        coef = jnp.where(bvalid, ub - B @ vc, 0.0)
        qc = rc + gamma * jnp.sum(saw_value(*cstruct, ub, coef, bq), axis=-1)
        return ub, jnp.minimum(vc, jnp.max(qc, axis=-1))

    def expand(st, key):
        B, bvalid, nfill, alphas, acts, succ, ub, vc, wb, wt = st
        k_u, k_a, k_z = jax.random.split(key, 3)
        al, ac, av = all_alphas(alphas, acts, bvalid)
        sc = jnp.concatenate([succ, blind_succ])
        # action choice per walker
        a_lb = best_alpha(wb, al, ac, av)[1]
        a_ub = jnp.argmax(upper_q(wb, B, bvalid, ub, vc), axis=-1).astype(jnp.int32)
        a_rand = jax.random.randint(k_a, (NW,), 0, A, dtype=jnp.int32)
        u = jax.random.uniform(k_u, (NW,))
        a = jnp.where(u < config.explore, a_rand, jnp.where(u < config.explore + config.ub_greedy, a_ub, a_lb))
        tau = tau_of(wb)[jnp.arange(NW), a]  # (NW, Z, S)
        pz = jnp.sum(tau, axis=-1)  # (NW, Z)
        z = jax.random.categorical(k_z, jnp.log(jnp.maximum(pz, 0.0)), axis=-1)
        nb = tau[jnp.arange(NW), z] / jnp.maximum(pz[jnp.arange(NW), z], 1e-30)[:, None]  # (NW, S)
        nb_k, _ = best_index(nb, al, av)
        nb_ub = u_hom(nb, B, bvalid, ub, vc) if sawtooth else jnp.zeros((NW,), dt)

        def add(i, c):
            B, bvalid, nfill, alphas, acts, succ, ub = c
            d = jnp.min(jnp.where(bvalid, jnp.sum(jnp.abs(B - nb[i]), axis=-1), jnp.inf))
            ok = (d > config.min_dist) & (nfill < NB)
            slot = jnp.minimum(nfill, NB - 1)
            k = nb_k[i]
            B = jnp.where(ok, B.at[slot].set(nb[i]), B)
            bvalid = jnp.where(ok, bvalid.at[slot].set(True), bvalid)
            alphas = jnp.where(ok, alphas.at[slot].set(al[k]), alphas)
            acts = jnp.where(ok, acts.at[slot].set(ac[k]), acts)
            succ = jnp.where(ok, succ.at[slot].set(sc[k]), succ)
            ub = jnp.where(ok, ub.at[slot].set(nb_ub[i]), ub)
            return B, bvalid, nfill + ok.astype(jnp.int32), alphas, acts, succ, ub

        B, bvalid, nfill, alphas, acts, succ, ub = jax.lax.fori_loop(
            0, NW, add, (B, bvalid, nfill, alphas, acts, succ, ub))
        wt = wt + 1
        restart = wt >= config.horizon
        wb = jnp.where(restart[:, None], b0[None], nb)
        wt = jnp.where(restart, 0, wt)
        return B, bvalid, nfill, alphas, acts, succ, ub, vc, wb, wt

    def bounds(alphas, acts, bvalid, ub):
        al, ac, av = all_alphas(alphas, acts, bvalid)
        lo = best_alpha(b0[None], al, ac, av)[2][0]
        up = jnp.max(Qf @ b0)
        if sawtooth:
            up = jnp.minimum(up, ub[0])
        return lo, up

    def done(lo, up):
        return (up - lo) <= config.atol + config.tol * jnp.maximum(jnp.abs(lo), jnp.abs(up))

    def init(key):
        """Initial state: b0 alone in the set, its best blind vector, FIB upper value."""
        B = jnp.zeros((NB, S), dt).at[0].set(b0)
        bvalid = jnp.zeros((NB,), bool).at[0].set(True)
        k0 = jnp.argmax(blind @ b0)
        alphas = jnp.zeros((NB, S), dt).at[0].set(blind[k0])
        acts = jnp.zeros((NB,), jnp.int32).at[0].set(k0.astype(jnp.int32))
        succ = jnp.zeros((NB, Z), jnp.int32).at[0].set(blind_succ[k0])
        ub = jnp.zeros((NB,), dt).at[0].set(jnp.max(Qf @ b0))
        wb = jnp.broadcast_to(b0, (NW, S))
        wt = jnp.zeros((NW,), jnp.int32)
        lo, up = bounds(alphas, acts, bvalid, ub)
        stall0 = (lo, up, jnp.int32(0))
        return (B, bvalid, jnp.int32(1), alphas, acts, succ, ub, vc0, wb, wt, stall0, key, jnp.int32(0), lo, up)

    def finished(st):
        """Converged (gap within tolerance) or stalled (no bound moved for ``stall_iter`` iterations)."""
        it, lo, up = st[-3], st[-2], st[-1]
        _, _, it_ref = st[-5]
        return done(lo, up) | (it - it_ref >= config.stall_iter)

    def body(st):
        B, bvalid, nfill, alphas, acts, succ, ub, vc, wb, wt, stall, key, it, _, _ = st
        key, k_e = jax.random.split(key)
        alphas, acts, succ = lower_backup(B, bvalid, alphas, acts, succ)
        if config.sweeps > 0:
            alphas = lower_sweeps(B, bvalid, alphas, acts, succ)
        if sawtooth:
            ub, vc = upper_backup(B, bvalid, ub, vc)
        B, bvalid, nfill, alphas, acts, succ, ub, vc, wb, wt = expand(
            (B, bvalid, nfill, alphas, acts, succ, ub, vc, wb, wt), k_e)
        lo, up = bounds(alphas, acts, bvalid, ub)
        # stall detection: reference bounds move on when either bound moved by more than stall_tol
        lo_ref, up_ref, it_ref = stall
        moved = (jnp.abs(lo - lo_ref) + jnp.abs(up - up_ref)) > config.stall_tol * jnp.maximum(
            1.0, jnp.maximum(jnp.abs(lo), jnp.abs(up)))
        stall = (jnp.where(moved, lo, lo_ref), jnp.where(moved, up, up_ref), jnp.where(moved, it + 1, it_ref))
        return B, bvalid, nfill, alphas, acts, succ, ub, vc, wb, wt, stall, key, it + 1, lo, up

    def run(st, it_limit):
        return jax.lax.while_loop(lambda st: (st[-3] < it_limit) & ~finished(st), body, st)

    def finish(st):
        B, bvalid, nfill, alphas, acts, succ, ub, vc, wb, wt, _, key, it, lo, up = st
        al, ac, av = all_alphas(alphas, acts, bvalid)
        al, ac, av = _compact(al, ac, av, B, bvalid, b0, config.n_alphas)
        lo = jnp.max(jnp.where(av, al @ b0, _NEG))
        pol = Policy(alphas=al, actions=ac, valid=av, lower=lo, upper=up, iterations=it, converged=done(lo, up))
        return pol, nfill

    return init, run, finish, finished, (blind, Qf)


def _solve_core(T, O, R, gamma, b0, key, config: PBVIConfig):
    init, run, finish, _, _ = _parts(T, O, R, gamma, b0, config)
    return finish(run(init(key), config.max_iter))


def _compact(al, ac, av, B, bvalid, b0, n_alphas):
    """Drop duplicate vectors; with ``n_alphas`` keep the most-supported ones (b0's best always)."""
    K, S = al.shape
    scale = jnp.maximum(1.0, jnp.max(jnp.abs(jnp.where(av[:, None], al, 0.0))))
    same = jnp.max(jnp.abs(al[:, None, :] - al[None, :, :]), axis=-1) <= 1e-7 * scale  # (K, K)
    earlier = jnp.tril(jnp.ones((K, K), bool), k=-1)  # j < i
    dup = jnp.any(same & earlier & av[None, :], axis=-1)
    av = av & ~dup
    if n_alphas is None or n_alphas >= K:
        return al, ac, av
    v = jnp.where(av[None, :], B @ al.T, _NEG)  # (NB, K)
    win = jnp.argmax(v, axis=-1)
    support = jnp.zeros((K,), jnp.float32).at[win].add(bvalid.astype(jnp.float32))
    k0 = jnp.argmax(jnp.where(av, al @ b0, _NEG))
    prio = jnp.where(av, support + 0.5, -1.0).at[k0].set(1e9)  # unsupported but valid vectors last
    _, keep = jax.lax.top_k(prio, n_alphas)
    return al[keep], ac[keep], av[keep]


@functools.lru_cache(maxsize=None)
def _single(config: PBVIConfig):
    return jax.jit(functools.partial(_solve_core, config=config))


@functools.lru_cache(maxsize=None)
def _batched(config: PBVIConfig):
    return jax.jit(jax.vmap(functools.partial(_solve_core, config=config)))


@functools.lru_cache(maxsize=None)
def _anytime(config: PBVIConfig):
    """Jitted (init, run, finish) for a solve in chunks of iterations (one compile for any chunk size)."""

    def init(T, O, R, gamma, b0, key):
        f_init, _, _, _, pre = _parts(T, O, R, gamma, b0, config)
        return f_init(key), pre

    def run(T, O, R, gamma, b0, pre, st, it_limit):
        _, f_run, _, f_done, _ = _parts(T, O, R, gamma, b0, config, pre)
        st = f_run(st, it_limit)
        return st, f_done(st)

    def finish(T, O, R, gamma, b0, pre, st):
        return _parts(T, O, R, gamma, b0, config, pre)[2](st)[0]

    return jax.jit(init), jax.jit(run), jax.jit(finish)


def _solve_timed(leaves, config: PBVIConfig, key, time_limit: float):
    """Iterate in chunks until converged, stalled, ``max_iter`` or ``time_limit`` seconds of solving (the
    clock starts after compilation; at least one iteration is done). Chunks last about a second so the
    time per iteration is re-measured as the belief set grows. Returns (policy, compile seconds)."""
    tc = time.perf_counter()
    init, run, finish = _anytime(config)
    st, pre = init(*leaves, key)
    run_c = run.lower(*leaves, pre, st, jnp.int32(1)).compile()
    compile_s = time.perf_counter() - tc
    t0 = time.perf_counter()
    it, n = 0, 1
    while it < config.max_iter:
        ts = time.perf_counter()
        st, fin = run_c(*leaves, pre, st, jnp.int32(it + n))
        fin = bool(fin)
        dt_it = (time.perf_counter() - ts) / max(1, int(st[-3]) - it)
        it = int(st[-3])
        left = time_limit - (time.perf_counter() - t0)
        if fin or left <= dt_it:
            break
        n = int(max(1, min(left / dt_it * 0.9, max(1.0, 1.0 / dt_it), config.max_iter - it)))
    return finish(*leaves, pre, st), compile_s


# --------------------------------------------------------------------------- public API


def _check_solvable(model: POMDP, source: str | None = None):
    check(model, source=source)
    g = float(np.asarray(model.gamma))
    if not g < 1.0:
        raise ModelError([Problem("gamma", "", f"discount is {g:g}; the point-based solver needs gamma < 1")],
                         source or model.name or None)


def _leaves(model: POMDP):
    return model.T, model.O, model.R, model.gamma, model.b0


def solve_pomdp(model: POMDP, config: PBVIConfig | None = None, key=None, time_limit: float | None = None) -> Policy:
    """Solve one POMDP: a ``Policy`` with its lower and upper bound at ``b0``.

    The model is validated first (``models.pomdp.check``; ``ModelError`` on wrong shapes,
    non-stochastic rows or ``gamma >= 1``). ``key`` (default ``PRNGKey(0)``) drives expansion.
    ``time_limit`` (seconds of solving, compilation not counted): stop iterating when it is
    spent (at least one iteration); the result is the same as a run with that many iterations.
    """
    config = config or PBVIConfig()
    if not isinstance(model, POMDP):
        raise TypeError(f"solve_pomdp: expected a POMDP, got {type(model).__name__}")
    if model.batch_shape:
        raise ValueError(f"solve_pomdp: model has batch shape {model.batch_shape}; use solve_pomdp_batch")
    _check_solvable(model)
    key = jax.random.PRNGKey(0) if key is None else key
    if time_limit is not None:
        if not time_limit > 0:
            raise ValueError(f"solve_pomdp: time_limit={time_limit} (expected a positive number of seconds)")
        pol, _ = _solve_timed(_leaves(model), config, key, float(time_limit))
    else:
        pol, _ = _single(config)(*_leaves(model), key)
    return pol.replace(action_names=tuple(model.actions))


def solve_pomdp_batch(models: POMDP, config: PBVIConfig | None = None, key=None) -> Policy:
    """Solve a stacked batch of POMDPs (leading axis N) in one jitted vmap.

    Model i uses ``jax.random.split(key, N)[i]``, so its result equals
    ``solve_pomdp(model_i, config, that key)`` up to float rounding.
    """
    config = config or PBVIConfig()
    if not isinstance(models, POMDP) or len(models.batch_shape) != 1:
        raise ValueError(f"solve_pomdp_batch: expected a POMDP batch with one leading axis, "
                         f"got batch shape {getattr(models, 'batch_shape', None)}")
    n = models.batch_shape[0]
    for i in range(n):
        m = jax.tree_util.tree_map(lambda x, i=i: np.asarray(x[i]), models)
        _check_solvable(m, source=f"{models.name or 'model'} (batch index {i})")
    key = jax.random.PRNGKey(0) if key is None else key
    keys = jax.random.split(key, n)
    pol, _ = _batched(config)(*_leaves(models), keys)
    return pol.replace(action_names=tuple(models.actions))
