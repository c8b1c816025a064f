"""Batched point-based POMDP solver with a lower and an upper bound, in JAX.

One solve keeps, per model, a fixed-capacity belief set ``B`` (slot 0 is ``b0``)
that grows by reachable-belief expansion, and iterates:

1. **Lower bound** — a full point-based (PBVI) backup at every belief of ``B`` in
   parallel. The alpha set is one vector per belief slot plus the ``A`` blind-policy
   vectors ("always do a", exact values, so valid lower bounds). A belief keeps its
   previous vector when the backup is not better there (Perseus' rule), so the
   value at every belief of ``B`` never decreases. Every vector is the value of a
   conditional plan, so ``max_k alpha_k . b`` is a lower bound everywhere.
2. **Upper bound** — the fast informed bound (FIB, an upper bound tighter than
   QMDP, iterated from ``max r / (1 - gamma)`` downwards so every iterate is an
   upper bound) and, with ``upper="sawtooth"``, point upper values at the beliefs
   of ``B`` improved by Bellman backups through the sawtooth interpolation
   (Hauskrecht 2000) of FIB's corner values and the point values.
3. **Expansion** — ``n_walkers`` belief trajectories from ``b0`` take actions greedy
   on the upper bound (one-step lookahead, like HSVI), greedy on the lower bound,
   or random, sample observations from ``P(z | b, a)``, and add each new belief to
   a free slot of ``B`` when its L1 distance to every belief of ``B`` exceeds
   ``min_dist``. Walkers restart from ``b0`` after ``horizon`` steps.

The loop stops when the gap at ``b0`` is within ``atol + tol * max(|lower|, |upper|)``
or after ``max_iter`` iterations; ``Policy.converged`` tells which. Everything is
jitted with static shapes; ``solve_pomdp_batch`` vmaps the solve over a stacked batch
of models of equal shape inside one ``jit``.

Cost per iteration and model: O(B·A·Z·K·S) for the lower backup (K = B + A) and,
with the sawtooth, O(B·A·Z·B·S) for the upper backup; beliefs are processed in
chunks of ``chunk`` to bound memory.
"""

from __future__ import annotations

import dataclasses
import functools
import math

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


def _solve_core(T, O, R, gamma, b0, key, config: PBVIConfig):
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
    blind = blind_alphas(T, r, gamma)  # (A, S)
    Qf, _, _ = fib_bound(T, O, r, gamma, config.fib_iter, config.fib_tol)
    vc0 = jnp.max(Qf, axis=0)  # corner upper values (S,), improved by backups at the corners
    ar_a = jnp.arange(A)

    def tau_of(Bc):
        """Unnormalised successor beliefs (C, A, Z, S') = O[a,s',z] sum_s b(s) T[a,s,s']."""
        bt = jnp.einsum("cs,ast->cat", Bc, T)
        return bt[:, :, None, :] * Oz[None]

    def u_hom(tau, B, bvalid, ub, vc):
        """Upper bound, positively homogeneous, at unnormalised beliefs tau (..., S) -> (...)."""
        fib = jnp.max(jnp.einsum("...s,as->...a", tau, Qf), axis=-1)
        if not sawtooth:
            return fib
        corner = tau @ vc
        coef = jnp.where(bvalid, ub - B @ vc, 0.0)  # (NB,) <= 0 up to rounding
        pos = B > 0
        inv = jnp.where(pos, 1.0 / jnp.where(pos, B, 1.0), 0.0)  # (NB, S)
        ratio = jnp.min(jnp.where(pos, tau[..., None, :] * inv, jnp.inf), axis=-1)  # (..., NB)
        term = jnp.where(bvalid, coef * jnp.where(jnp.isfinite(ratio), ratio, 0.0), 0.0)
        saw = corner + jnp.minimum(0.0, jnp.min(term, axis=-1))
        return jnp.minimum(fib, saw)

    def upper_q(Bc, B, bvalid, ub, vc):
        """Upper-bound action values at beliefs Bc: (C, A)."""
        tau = tau_of(Bc)
        return Bc @ r.T + gamma * jnp.sum(u_hom(tau, B, bvalid, ub, vc), axis=-1)

    def all_alphas(alphas, acts, bvalid):
        return (jnp.concatenate([alphas, blind]), jnp.concatenate([acts, ar_a.astype(jnp.int32)]),
                jnp.concatenate([bvalid, jnp.ones((A,), bool)]))

    def best_alpha(beliefs, al, ac, av):
        v = jnp.where(av, beliefs @ al.T, _NEG)
        k = jnp.argmax(v, axis=-1)
        return al[k], ac[k], jnp.max(v, axis=-1)

    def lower_backup(B, bvalid, alphas, acts):
        al, ac, av = all_alphas(alphas, acts, bvalid)
        proj = gamma * jnp.einsum("astz,kt->azks", M, al)  # (A, Z, K, S)

        def chunk_fn(Bc):
            vals = jnp.where(av, jnp.einsum("azks,cs->cazk", proj, Bc), _NEG)
            idx = jnp.argmax(vals, axis=-1)  # (C, A, Z)
            sel = proj[ar_a[None, :, None], jnp.arange(Z)[None, None, :], idx]  # (C, A, Z, S)
            alpha_ca = r[None] + jnp.sum(sel, axis=2)  # (C, A, S)
            q = jnp.einsum("cas,cs->ca", alpha_ca, Bc)
            a_new = jnp.argmax(q, axis=-1)
            new_alpha = jnp.take_along_axis(alpha_ca, a_new[:, None, None], axis=1)[:, 0]
            new_val = jnp.max(q, axis=-1)
            old_alpha, old_act, old_val = best_alpha(Bc, al, ac, av)
            keep = old_val > new_val
            return (jnp.where(keep[:, None], old_alpha, new_alpha),
                    jnp.where(keep, old_act, a_new.astype(jnp.int32)))

        na, nc = jax.lax.map(chunk_fn, B.reshape(NB // C, C, S))
        na, nc = na.reshape(NB, S), nc.reshape(NB)
        return jnp.where(bvalid[:, None], na, alphas), jnp.where(bvalid, nc, acts)

    def upper_backup(B, bvalid, ub, vc):
        q = jax.lax.map(lambda Bc: upper_q(Bc, B, bvalid, ub, vc), B.reshape(NB // C, C, S)).reshape(NB, A)
        ub_new = jnp.where(bvalid, jnp.minimum(ub, jnp.max(q, axis=-1)), ub)
        # the corners are beliefs too: back them up so the interpolation's anchors tighten
        qc = upper_q(jnp.eye(S, dtype=dt), B, bvalid, ub, vc)
        return ub_new, jnp.minimum(vc, jnp.max(qc, axis=-1))

    def expand(st, key):
        B, bvalid, nfill, alphas, acts, ub, vc, wb, wt = st
        k_u, k_a, k_z = jax.random.split(key, 3)
        al, ac, av = all_alphas(alphas, acts, bvalid)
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
        nb_alpha, nb_act, _ = best_alpha(nb, al, ac, av)
        nb_ub = u_hom(nb, B, bvalid, ub, vc) if sawtooth else jnp.zeros((NW,), dt)

        def add(i, c):
            B, bvalid, nfill, alphas, acts, ub = c
            d = jnp.min(jnp.where(bvalid, jnp.sum(jnp.abs(B - nb[i]), axis=-1), jnp.inf))
            ok = (d > config.min_dist) & (nfill < NB)
            slot = jnp.minimum(nfill, NB - 1)
            B = jnp.where(ok, B.at[slot].set(nb[i]), B)
            bvalid = jnp.where(ok, bvalid.at[slot].set(True), bvalid)
            alphas = jnp.where(ok, alphas.at[slot].set(nb_alpha[i]), alphas)
            acts = jnp.where(ok, acts.at[slot].set(nb_act[i]), acts)
            ub = jnp.where(ok, ub.at[slot].set(nb_ub[i]), ub)
            return B, bvalid, nfill + ok.astype(jnp.int32), alphas, acts, ub

        B, bvalid, nfill, alphas, acts, ub = jax.lax.fori_loop(0, NW, add, (B, bvalid, nfill, alphas, acts, ub))
        wt = wt + 1
        restart = wt >= config.horizon
        wb = jnp.where(restart[:, None], b0[None], nb)
        wt = jnp.where(restart, 0, wt)
        return B, bvalid, nfill, alphas, acts, ub, vc, wb, wt

    def bounds(alphas, acts, bvalid, ub):
        al, ac, av = all_alphas(alphas, acts, bvalid)
        lo = best_alpha(b0[None], al, ac, av)[2][0]
        up = jnp.max(Qf @ b0)
        if sawtooth:
            up = jnp.minimum(up, ub[0])
        return lo, up

    def done(lo, up):
        return (up - lo) <= config.atol + config.tol * jnp.maximum(jnp.abs(lo), jnp.abs(up))

    # initial state: b0 alone in the set, its best blind vector, FIB upper value
    B = jnp.zeros((NB, S), dt).at[0].set(b0)
    bvalid = jnp.zeros((NB,), bool).at[0].set(True)
    k0 = jnp.argmax(blind @ b0)
    alphas = jnp.zeros((NB, S), dt).at[0].set(blind[k0])
    acts = jnp.zeros((NB,), jnp.int32).at[0].set(k0.astype(jnp.int32))
    ub = jnp.zeros((NB,), dt).at[0].set(jnp.max(Qf @ b0))
    wb = jnp.broadcast_to(b0, (NW, S))
    wt = jnp.zeros((NW,), jnp.int32)
    lo, up = bounds(alphas, acts, bvalid, ub)
    state0 = (B, bvalid, jnp.int32(1), alphas, acts, ub, vc0, wb, wt, key, jnp.int32(0), lo, up)

    def cond(st):
        it, lo, up = st[-3], st[-2], st[-1]
        return (it < config.max_iter) & ~done(lo, up)

    def body(st):
        B, bvalid, nfill, alphas, acts, ub, vc, wb, wt, key, it, _, _ = st
        key, k_e = jax.random.split(key)
        alphas, acts = lower_backup(B, bvalid, alphas, acts)
        if sawtooth:
            ub, vc = upper_backup(B, bvalid, ub, vc)
        B, bvalid, nfill, alphas, acts, ub, vc, wb, wt = expand((B, bvalid, nfill, alphas, acts, ub, vc, wb, wt), k_e)
        lo, up = bounds(alphas, acts, bvalid, ub)
        return B, bvalid, nfill, alphas, acts, ub, vc, wb, wt, key, it + 1, lo, up

    B, bvalid, nfill, alphas, acts, ub, vc, wb, wt, key, it, lo, up = jax.lax.while_loop(cond, body, state0)
    al, ac, av = all_alphas(alphas, acts, bvalid)
    al, ac, av = _compact(al, ac, av, B, bvalid, b0, config.n_alphas)
    lo = jnp.max(jnp.where(av, al @ b0, _NEG))
    return Policy(alphas=al, actions=ac, valid=av, lower=lo, upper=up, iterations=it, converged=done(lo, up)), nfill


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


# --------------------------------------------------------------------------- public API


def _check_solvable(model: POMDP, source: str | None = None):
    check(model, source=source)
    g = float(np.asarray(model.gamma))
    if not g < 1.0:
        raise ModelError([Problem("gamma", "", f"discount is {g:g}; the point-based solver needs gamma < 1")],
                         source or model.name or None)


def _leaves(model: POMDP):
    return model.T, model.O, model.R, model.gamma, model.b0


def solve_pomdp(model: POMDP, config: PBVIConfig | None = None, key=None) -> Policy:
    """Solve one POMDP: a ``Policy`` with its lower and upper bound at ``b0``.

    The model is validated first (``models.pomdp.check``; ``ModelError`` on wrong shapes,
    non-stochastic rows or ``gamma >= 1``). ``key`` (default ``PRNGKey(0)``) drives expansion.
    """
    config = config or PBVIConfig()
    if not isinstance(model, POMDP):
        raise TypeError(f"solve_pomdp: expected a POMDP, got {type(model).__name__}")
    if model.batch_shape:
        raise ValueError(f"solve_pomdp: model has batch shape {model.batch_shape}; use solve_pomdp_batch")
    _check_solvable(model)
    key = jax.random.PRNGKey(0) if key is None else key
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
