"""Human-type fitting: the trait vector in [0, 1]^4 that best explains logged observation codes.

The data are what the robot sees of one human: per decision step the 9-bit observation
code (``fabric_jax.models.observations``) and the robot action before it; the model is
the human's trait-blended MDP, its solved noisy policy and the recognition model of
``fabric_jax.humans.likelihood`` (forward algorithm over the hidden human state).

The fit is a coarse grid over the trait cube (one batched solve) followed by Adam on
logit-parameterised traits, ``traits = sigmoid(theta)``. Gradients go through the blend
and through the solved policy: policy iteration (a ``while_loop`` of exact 12x12
evaluations, a few iterations where value iteration needs hundreds) runs on stopped
gradients and only picks the optimal policy pi*; the returned Q is then the exact policy
evaluation of pi* (a 12x12 linear solve), which equals the value-iteration fixed point of
``fabric_jax.humans.model.make_params`` and is differentiable in T and R (pi* is piecewise
constant in the traits).
One jitted value-and-gradient function of all logged humans together (``fit_types``) serves
the refinement and the curvature (central differences of the exact gradient), and its
forward part the grid start, so a fit compiles a few functions once per data layout and
steps every human at once.

Uncertainty: the Laplace standard deviation sqrt(diag(H^-1)), H the curvature of the total
negative log-likelihood in trait space (where H is not positive definite, e.g. a trait the
data do not inform or a fit on the cube's boundary: the conditional 1 / sqrt(H_ii) where
H_ii > 0, else NaN), and the spread of the grid posterior (uniform prior over the grid
points, weights proportional to the likelihood; it collapses to 0 once the data single
out one grid point, so it is a coarse measure for little data only).

Responsive dynamics: each sequence may carry its human's history (k_t tasks handled, n_r
of them with robot interference); the blend then uses the effective traits, as the
simulator does.
"""

from __future__ import annotations

import dataclasses
import functools
import itertools
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax

from fabric_jax.humans import spec
from fabric_jax.humans.likelihood import EmissionConfig, emission_table, sequence_loglik_one
from fabric_jax.humans.model import (
    HumanConfig, HumanParams, HumanState, TERMINAL_STATES, action_probs, drop_impossible_transitions,
    effective_traits,
    robot_tables,
)
from fabric_jax.humans.tables import blend, trait_basis
from fabric_jax.models.observations import N_CODES

__all__ = ["TypeFit", "differentiable_params", "type_loglik", "trait_grid", "fit_type", "fit_types",
           "check_type_data", "type_data_from_table"]

_EDGE = 1e-3  # traits are kept in [_EDGE, 1 - _EDGE] (sigmoid never reaches 0 or 1)


@dataclasses.dataclass(frozen=True)
class TypeFit:
    """Result of ``fit_type``.

    traits: (4,) fitted trait vector (``spec.TRAITS`` order); std: (4,) Laplace standard
    deviation (NaN where the curvature is not positive); grid_traits / grid_std: (4,) mean
    and spread of the grid posterior; loglik: total log-likelihood of the data at ``traits``;
    grid_loglik: (G,) total log-likelihood of every grid point (``grid``: (G, 4));
    history: (steps,) total log-likelihood along the refinement; hessian: (4, 4) of the
    negative total log-likelihood; n_sequences, n_steps: the data size.
    """

    traits: Any
    std: Any
    grid_traits: Any
    grid_std: Any
    loglik: float
    grid: Any
    grid_loglik: Any
    history: Any
    hessian: Any
    n_sequences: int
    n_steps: int


def _policy_iteration(T, R, gamma, max_iter: int = 100):
    """Optimal deterministic policy (S,) of the MDP by policy iteration, and whether it converged.

    Each iteration is one exact evaluation (an S x S linear solve) and a greedy improvement that
    keeps the current action unless another is better by more than a relative 1e-6 (no cycling
    on ties); on small MDPs it ends in a handful of iterations where value iteration at
    gamma = 0.98 and tol 1e-5 needs several hundred. Works under vmap.
    """
    A, S = T.shape[0], T.shape[-1]
    r = jnp.sum(T * R, axis=-1)  # (A, S)
    s = jnp.arange(S)
    eye = jnp.eye(S, dtype=T.dtype)

    def evaluate(pi):
        return jnp.linalg.solve(eye - gamma * T[pi, s], r[pi, s])

    def improve(pi, V):
        Q = r + gamma * jnp.einsum("ast,t->as", T, V)
        best = Q.max(0)
        keep = Q[pi, s] >= best - 1e-6 * (1.0 + jnp.abs(best))
        return jnp.where(keep, pi, jnp.argmax(Q, 0).astype(pi.dtype)), ~keep.all()

    def cond(c):
        return c[2] & (c[3] < max_iter)

    def body(c):
        pi, _, _, it = c
        pi2, changed = improve(pi, evaluate(pi))
        return pi2, pi, changed, it + 1

    pi0 = jnp.argmax(r, 0).astype(jnp.int32)
    pi, _, changed, _ = jax.lax.while_loop(cond, body, (pi0, pi0, jnp.bool_(True), jnp.int32(0)))
    return pi, ~changed


def _solve_differentiable(T, R, gamma, config: HumanConfig):
    """Q (A, S) of the MDP, exact and differentiable: the optimal policy by policy iteration (on
    stopped gradients), then its exact evaluation, which equals the value-iteration fixed point."""
    if config.episodic:
        R = R.at[:, jnp.asarray(TERMINAL_STATES), :].set(0.0)
    sg = jax.lax.stop_gradient
    pi, conv = _policy_iteration(sg(T), sg(R), sg(gamma))
    r = jnp.sum(T * R, axis=-1)  # (A, S)
    s = jnp.arange(T.shape[-1])
    P = T[pi, s]  # (S, S')
    V = jnp.linalg.solve(jnp.eye(T.shape[-1], dtype=T.dtype) - gamma * P, r[pi, s])
    return r + gamma * jnp.einsum("ast,t->as", T, V), conv


def differentiable_params(traits, history: HumanState | None = None, config: HumanConfig = HumanConfig(),
                          basis=None) -> HumanParams:
    """``make_params`` for a trait vector (4,), differentiable in ``traits`` (also through the solve)."""
    basis = trait_basis() if basis is None else basis
    traits = jnp.asarray(traits, jnp.float32)
    if traits.shape != (len(spec.TRAITS),):
        raise ValueError(f"differentiable_params: traits of shape {traits.shape} (expected ({len(spec.TRAITS)},))")
    k_t, n_r = (0, 0) if history is None else (history.k_t, history.n_r)
    eff = effective_traits(traits, k_t, n_r, config)
    T, R_next = blend(basis, eff)
    R = jnp.broadcast_to(R_next[:, None, :], T.shape)
    if config.rules.drop_impossible:
        T = drop_impossible_transitions(T, config.rules.impossible_eps)
    gamma = jnp.asarray(basis.gamma, jnp.float32)
    Q, conv = _solve_differentiable(T, R, gamma, config)
    T_r, pre = robot_tables(T, config.rules)
    temp, eps = jnp.float32(config.temperature), jnp.float32(config.epsilon)
    return HumanParams(traits=traits, eff_traits=eff, T=T, R=R, gamma=gamma, T_r=T_r, pre=pre, Q=Q,
                       pi=action_probs(Q, temp, eps), vi_converged=conv, temperature=temp, epsilon=eps,
                       rules=config.rules)


def check_type_data(codes, mask=None, robot_actions=None, source: str = "type data"):
    """Validate and convert (codes (N, L), mask, robot_actions) to int32/bool numpy; errors name the cell."""
    c = np.asarray(codes)
    if c.ndim != 2 or c.shape[0] == 0 or c.shape[1] == 0:
        raise ValueError(f"{source}: observation codes of shape {c.shape} (expected (N, L) with N, L >= 1)")
    if c.dtype.kind not in "iu":
        raise ValueError(f"{source}: observation codes must be integers (got {c.dtype})")
    m = np.ones(c.shape, bool) if mask is None else np.asarray(mask, bool)
    r = np.zeros(c.shape, np.int32) if robot_actions is None else np.asarray(robot_actions)
    for name, x in (("mask", m), ("robot_actions", r)):
        if x.shape != c.shape:
            raise ValueError(f"{source}: {name} of shape {x.shape} does not match the codes {c.shape}")
    bad = np.argwhere(m & ((c < 0) | (c >= N_CODES)))
    if len(bad):
        i, t = bad[0]
        raise ValueError(f"{source}: sequence {i} step {t}: observation code {c[i, t]} (expected 0..{N_CODES - 1})")
    bad = np.argwhere(m & ((r < 0) | (r >= spec.R_A)))
    if len(bad):
        i, t = bad[0]
        raise ValueError(f"{source}: sequence {i} step {t}: unknown robot action {r[i, t]} "
                         f"(expected 0..{spec.R_A - 1}: {', '.join(spec.ROBOT_ACTIONS)})")
    if not m.any():
        raise ValueError(f"{source}: no unmasked steps")
    return np.where(m, c, 0).astype(np.int32), m, np.where(m, r, 0).astype(np.int32)


def _history_index(k_t, n_r, n: int):
    """Unique (k_t, n_r) histories (H,), (H,) and the index (n,) of each sequence's history."""
    if k_t is None and n_r is None:
        return np.zeros(1, np.int32), np.zeros(1, np.int32), np.zeros(n, np.int32)
    k = np.zeros(n, np.int64) if k_t is None else np.broadcast_to(np.asarray(k_t), (n,)).astype(np.int64)
    r = np.zeros(n, np.int64) if n_r is None else np.broadcast_to(np.asarray(n_r), (n,)).astype(np.int64)
    if np.any(k < 0) or np.any(r < 0) or np.any(r > np.maximum(k, 0)):
        i = int(np.flatnonzero((k < 0) | (r < 0) | (r > k))[0])
        raise ValueError(f"history of sequence {i}: k_t={k[i]}, n_r={r[i]} (need 0 <= n_r <= k_t)")
    pairs, inv = np.unique(np.stack([k, r], 1), axis=0, return_inverse=True)
    return pairs[:, 0].astype(np.int32), pairs[:, 1].astype(np.int32), inv.reshape(-1).astype(np.int32)


@functools.partial(jax.jit, static_argnames=("config", "emission"))
def _loglik_hist(traits, codes, mask, robot_actions, hk, hr, hidx, config, emission, basis):
    def params(k, r):
        h = HumanState(s=jnp.int32(0), k_t=k, n_r=r, interfered=jnp.bool_(False), n_fail=jnp.int32(0), t=jnp.int32(0))
        return differentiable_params(traits, h, config, basis)

    P = jax.vmap(params)(hk, hr)
    E = emission_table(emission)

    def one(i, z, m, ra):
        p = jax.tree_util.tree_map(lambda x: x[i], P)
        return sequence_loglik_one(p, z, m, ra, E)

    return jax.vmap(one)(hidx, codes, mask, robot_actions).sum()


def type_loglik(traits, codes, mask=None, robot_actions=None, config: HumanConfig = HumanConfig(),
                emission: EmissionConfig = EmissionConfig(), k_t=None, n_r=None, basis=None):
    """Total log P(codes | traits) over the N sequences (scalar); differentiable in ``traits``.

    k_t, n_r: (N,) or scalar history of each sequence's human (tasks handled before it, tasks
    with robot interference among them); None: a fresh human.
    """
    codes = jnp.asarray(codes, jnp.int32)
    mask = jnp.ones(codes.shape, bool) if mask is None else jnp.asarray(mask, bool)
    ra = jnp.zeros(codes.shape, jnp.int32) if robot_actions is None else jnp.asarray(robot_actions, jnp.int32)
    hk, hr, hidx = _history_index(k_t, n_r, codes.shape[0])
    basis = trait_basis() if basis is None else basis
    return _loglik_hist(jnp.asarray(traits, jnp.float32), codes, mask, ra, jnp.asarray(hk), jnp.asarray(hr),
                        jnp.asarray(hidx), config, emission, basis)


def trait_grid(points: int = 5) -> np.ndarray:
    """(points**4, 4) grid over the trait cube, values linspace(0, 1, points)."""
    if points < 2:
        raise ValueError(f"trait_grid: points must be >= 2 (got {points})")
    v = np.linspace(0.0, 1.0, points, dtype=np.float32)
    return np.array(list(itertools.product(v, repeat=len(spec.TRAITS))), np.float32)


def fit_type(codes, mask=None, robot_actions=None, *, k_t=None, n_r=None, config: HumanConfig = HumanConfig(),
             emission: EmissionConfig = EmissionConfig(), grid_points: int = 4, steps: int = 60,
             learning_rate: float = 0.1, tol: float = 1e-3, patience: int = 5, source: str = "type data",
             progress=None) -> TypeFit:
    """The trait vector of one human from its logged sequences (``fit_types`` of one human).

    codes: (N, L) int 9-bit observation codes; mask: (N, L) bool (False = padding);
    robot_actions: (N, L) int robot action before each observation (default idle);
    k_t, n_r: (N,) history of the human at each sequence's start (default: a fresh human);
    grid_points: per-trait grid resolution of the start; steps: cap on Adam refinement steps
    (stopped earlier, see ``fit_types``).
    """
    human = dict(codes=codes, mask=mask, robot_actions=robot_actions, k_t=k_t, n_r=n_r)
    return fit_types([human], config=config, emission=emission, grid_points=grid_points, steps=steps,
                     learning_rate=learning_rate, tol=tol, patience=patience, sources=[source],
                     progress=progress)[0]


def fit_types(humans, *, config: HumanConfig = HumanConfig(), emission: EmissionConfig = EmissionConfig(),
              grid_points: int = 4, steps: int = 60, learning_rate: float = 0.1, tol: float = 1e-3,
              patience: int = 5, sources=None, progress=None) -> list[TypeFit]:
    """Trait fits of several humans at once; each result is that human's own fit (``TypeFit``).

    humans: a sequence of dicts with ``codes`` (N_b, L_b) and optionally ``mask``,
    ``robot_actions``, ``k_t``, ``n_r`` (as for ``fit_type``); sources: one name per human for
    error messages. The work is batched across humans:

    - one jitted negative log-likelihood of all humans (B,) at traits (B, 4): the params of
      every (human, history) pair by policy iteration, then every sequence of every human
      under its own history, sequences grouped by length (little padding), sums per human;
    - grid start: that function at each grid point for all humans at once (G calls);
    - refinement: Adam on every human's logit traits with its jitted value and gradient; a
      human stops (its traits frozen) once its best total log-likelihood gained less than
      ``tol`` nats per logged step over ``patience`` steps; all stop after ``steps``;
    - curvature: central differences of the same batched exact gradient (8 evaluations).

    progress: optional ``callable(done, total, phase)`` called as the work advances (units:
    grid points, refinement steps, curvature evaluations; total G + steps + 8).
    """
    humans = list(humans)
    if not humans:
        raise ValueError("fit_types: no humans to fit")
    sources = [f"type data (human {i})" for i in range(len(humans))] if sources is None else list(sources)
    prep = []
    for d, src in zip(humans, sources):
        c, m, r = check_type_data(d["codes"], d.get("mask"), d.get("robot_actions"), src)
        hk, hr, hidx = _history_index(d.get("k_t"), d.get("n_r"), c.shape[0])
        prep.append((c, m, r, hk, hr, hidx))
    B = len(prep)
    Bp, H = _bucket(B, 1), _bucket(max(len(p[3]) for p in prep), 1)
    HK = np.zeros((Bp, H), np.int32)
    HR = np.zeros((Bp, H), np.int32)
    for b, (_c, _m, _r, hk, hr, _h) in enumerate(prep):
        HK[b], HR[b] = np.pad(hk, (0, H - len(hk)), mode="edge"), np.pad(hr, (0, H - len(hr)), mode="edge")
    seqs = _length_buckets(prep)
    n_steps_b = np.array([p[1].sum() for p in prep] + [0] * (Bp - B))
    grid = trait_grid(grid_points)
    n_hess = 2 * len(spec.TRAITS)
    total = len(grid) + int(steps) + n_hess
    tick = progress if progress is not None else (lambda done, total, phase: None)
    basis = trait_basis()
    args = (jnp.asarray(HK), jnp.asarray(HR), seqs, basis)

    gll = np.zeros((Bp, len(grid)))
    for g, point in enumerate(grid):  # every human at grid point g in one call
        tick(g, total, f"grid start: point {g}/{len(grid)}")
        X = jnp.asarray(np.broadcast_to(point, (Bp, point.size)), jnp.float32)
        gll[:, g] = -np.asarray(_batch_nll(X, *args, config, emission), np.float64)
    gll = np.where(np.isfinite(gll), gll, -np.inf)
    w = np.exp(gll - gll.max(1, keepdims=True))
    w /= w.sum(1, keepdims=True)
    g_mean = np.einsum("bg,gt->bt", w, grid)
    g_std = np.sqrt(np.maximum(np.einsum("bg,bgt->bt", w, (grid[None] - g_mean[:, None]) ** 2), 0.0))
    best_g = np.argmax(gll, 1)
    x0 = np.clip(grid[best_g], 0.05, 0.95)
    theta0 = jnp.asarray(np.log(x0 / (1 - x0)), jnp.float32)
    theta, hist, done = _refine_batch(theta0, args, config, emission, int(steps), float(learning_rate),
                                      float(tol) * np.maximum(n_steps_b, 1), int(patience),
                                      lambda i: tick(len(grid) + i, total, f"refining: step {i}/{int(steps)}"))
    x = _EDGE + (1 - 2 * _EDGE) * jax.nn.sigmoid(theta)
    ll = -np.asarray(_batch_nll(x, *args, config, emission), np.float64)
    worse = ~(ll >= gll.max(1))  # the refinement must never end below its start
    x = np.where(worse[:, None], grid[best_g], np.asarray(x))
    ll = np.where(worse, gll.max(1), ll)
    Hs = _hessian_batch(x, args, config, emission,
                        lambda j: tick(len(grid) + done + j, total, f"curvature {j}/{n_hess}"))
    tick(total, total, "done")
    out = []
    for b, (c, m, *_rest) in enumerate(prep):
        out.append(TypeFit(traits=np.asarray(x[b], np.float64), std=_laplace_std(Hs[b]), grid_traits=g_mean[b],
                           grid_std=g_std[b], loglik=float(ll[b]), grid=grid, grid_loglik=gll[b],
                           history=np.asarray(hist[b], np.float64), hessian=Hs[b], n_sequences=int(c.shape[0]),
                           n_steps=int(m.sum())))
    return out


_LEN_STEP = 8  # sequences are grouped by length rounded up to a multiple of this (padding kept small)
_SEQ_STEP = 32  # each group's sequence count is padded to a multiple of this (few compiled shapes)


def _length_buckets(prep) -> tuple:
    """All humans' sequences, flattened and grouped by length: a tuple of (human (S,), history
    index (S,), codes (S, L), mask (S, L), robot actions (S, L)) per length group; padding
    sequences are fully masked (log-likelihood 0) and belong to human 0."""
    rows = []  # (human, history, codes, mask, robot actions, length) per sequence
    for b, (c, m, r, _hk, _hr, hidx) in enumerate(prep):
        last = np.where(m.any(1), m.shape[1] - np.argmax(m[:, ::-1], 1), 0)
        for i in range(c.shape[0]):
            rows.append((b, hidx[i], c[i], m[i], r[i], int(last[i])))
    groups = {}
    for row in rows:
        groups.setdefault(max(-(-row[5] // _LEN_STEP), 1) * _LEN_STEP, []).append(row)
    out = []
    for L, g in sorted(groups.items()):
        S = -(-len(g) // _SEQ_STEP) * _SEQ_STEP
        hb, hh = np.zeros(S, np.int32), np.zeros(S, np.int32)
        C, M, R = np.zeros((S, L), np.int32), np.zeros((S, L), bool), np.zeros((S, L), np.int32)
        for i, (b, h, c, m, r, n) in enumerate(g):
            hb[i], hh[i] = b, h
            C[i, :n], M[i, :n], R[i, :n] = c[:n], m[:n], r[:n]
        out.append(tuple(jnp.asarray(a) for a in (hb, hh, C, M, R)))
    return tuple(out)


def _nll_per_human(X, HK, HR, seqs, basis, config, emission):
    """Negative total log-likelihood (B,) of each human at its traits X (B, 4): the params of every
    (human, history) pair (B, H), then every sequence under its own human and history."""
    def params(x, hk, hr):
        def one(k, r):
            h = HumanState(s=jnp.int32(0), k_t=k, n_r=r, interfered=jnp.bool_(False), n_fail=jnp.int32(0),
                           t=jnp.int32(0))
            return differentiable_params(x, h, config, basis)

        return jax.vmap(one)(hk, hr)

    P = jax.vmap(params)(X, HK, HR)  # leaves (B, H, ...)
    E = emission_table(emission)
    total = jnp.zeros(X.shape[0], jnp.float32)
    for hb, hh, C, M, R in seqs:
        def one_seq(b, h, c, m, r):
            return sequence_loglik_one(jax.tree_util.tree_map(lambda v: v[b, h], P), c, m, r, E)

        ll = jax.vmap(one_seq)(hb, hh, C, M, R)
        total = total + jax.ops.segment_sum(ll, hb, num_segments=X.shape[0])
    return -total


@functools.partial(jax.jit, static_argnames=("config", "emission"))
def _batch_nll(X, HK, HR, seqs, basis, config, emission):
    """``_nll_per_human`` jitted (B,)."""
    return _nll_per_human(X, HK, HR, seqs, basis, config, emission)


@functools.partial(jax.jit, static_argnames=("config", "emission"))
def _batch_nll_and_grad(X, HK, HR, seqs, basis, config, emission):
    """Negative total log-likelihoods (B,) at X (B, 4) and their gradients (B, 4) (each human's
    value depends on its own row of X only, so the gradient of the sum is per human)."""
    def f(y):
        v = _nll_per_human(y, HK, HR, seqs, basis, config, emission)
        return v.sum(), v

    (_, v), g = jax.value_and_grad(f, has_aux=True)(X)
    return v, g


@functools.partial(jax.jit, static_argnames=("learning_rate",))
def _adam_update(theta, state, gx, active, learning_rate):
    """One Adam step on theta (B, 4) of the active humans, from the gradient gx in trait space."""
    sig = jax.nn.sigmoid(theta)
    g = jnp.nan_to_num(gx * (1 - 2 * _EDGE) * sig * (1 - sig)) * active[:, None]
    upd, state = optax.adam(learning_rate).update(g, state, theta)
    return optax.apply_updates(theta, upd), state


def _adam_step(theta, state, active, args, config, emission, learning_rate):
    """One Adam step of every active human on theta (B, 4), traits = _EDGE + (1 - 2 _EDGE) sigmoid(theta);
    returns (new theta, new state, negative log-likelihood (B,) at the old theta). The value and
    gradient are the jitted ``_batch_nll_and_grad`` the curvature uses too (compiled once)."""
    val, gx = _batch_nll_and_grad(_EDGE + (1 - 2 * _EDGE) * jax.nn.sigmoid(theta), *args, config, emission)
    theta, state = _adam_update(theta, state, gx, active, learning_rate)
    return theta, state, val


def _refine_batch(theta0, args, config, emission, steps, learning_rate, tol_b, patience, tick):
    """Adam on all humans together; each keeps its best theta and stops (frozen) once its best value
    improved by less than ``tol_b`` (B,) over ``patience`` steps. Returns (best theta (B, 4),
    histories (list of (steps_b,) log-likelihoods), steps taken)."""
    state = optax.adam(learning_rate).init(theta0)
    B = theta0.shape[0]
    theta, best = theta0, np.array(theta0)
    best_val = np.full(B, np.inf)
    active = np.ones(B, bool)
    hist = [[] for _ in range(B)]
    trail = []  # best values per step, for the stopping rule
    i = 0
    for i in range(steps):
        tick(i)
        th_old = np.asarray(theta)
        theta, state, val = _adam_step(theta, state, jnp.asarray(active, jnp.float32), args, config, emission,
                                       learning_rate)
        val = np.asarray(val, np.float64)
        for b in np.flatnonzero(active):
            hist[b].append(-val[b])
        better = active & (val < best_val)
        best[better], best_val[better] = th_old[better], val[better]
        trail.append(best_val.copy())
        if len(trail) > patience:
            stalled = (trail[-patience - 1] - trail[-1]) < tol_b
            active &= ~stalled
        if not active.any():
            i += 1
            break
    else:
        i = steps
    if steps:
        # the value at the last theta: counted like the original loop's final evaluation
        val = np.asarray(_batch_nll(_EDGE + (1 - 2 * _EDGE) * jax.nn.sigmoid(theta), *args, config, emission),
                         np.float64)
        better = active & (val < best_val)
        best[better] = np.asarray(theta)[better]
    return jnp.asarray(best), [np.asarray(h) for h in hist], i


def _hessian_batch(x, args, config, emission, tick, h: float = 1e-2) -> np.ndarray:
    """(B, 4, 4) Hessians of the negative log-likelihoods at x (B, 4) by central differences of the
    exact batched gradient; steps kept inside [0, 1] (one-sided at the cube's faces). Symmetrised."""
    x = np.asarray(x, np.float64)
    B, D = x.shape
    Hs = np.zeros((B, D, D))
    for j in range(D):
        lo, hi = x.copy(), x.copy()
        lo[:, j], hi[:, j] = np.maximum(x[:, j] - h, 0.0), np.minimum(x[:, j] + h, 1.0)
        tick(2 * j)
        g_hi = np.asarray(_batch_nll_and_grad(jnp.asarray(hi, jnp.float32), *args, config, emission)[1], np.float64)
        tick(2 * j + 1)
        g_lo = np.asarray(_batch_nll_and_grad(jnp.asarray(lo, jnp.float32), *args, config, emission)[1], np.float64)
        Hs[:, :, j] = (g_hi - g_lo) / (hi[:, j] - lo[:, j])[:, None]
    return 0.5 * (Hs + np.swapaxes(Hs, 1, 2))


def _bucket(n: int, lo: int) -> int:
    """The next power of two >= max(n, lo)."""
    return 1 << max(int(np.ceil(np.log2(max(n, lo, 1)))), 0)


def _laplace_std(H) -> np.ndarray:
    """sqrt(diag(H^-1)) per trait; NaN where H is not finite or not positive definite."""
    if not np.all(np.isfinite(H)):
        return np.full(H.shape[0], np.nan)
    H = 0.5 * (H + H.T)
    ev = np.linalg.eigvalsh(H)
    if ev.min() <= 1e-9 * max(1.0, abs(ev).max()):
        # not positive definite: per trait the conditional std 1 / sqrt(H_ii) where H_ii > 0
        d = np.diag(H)
        return np.where(d > 0, 1.0 / np.sqrt(np.where(d > 0, d, 1.0)), np.nan)
    return np.sqrt(np.diag(np.linalg.inv(H)))


def type_data_from_table(df, source: str = "table") -> dict:
    """Per logged human, the inputs of ``fit_type`` from a step table.

    Needs ``code9`` and ``robot_action`` (a name of ``spec.ROBOT_ACTIONS`` or its index) and
    ``step``; the human is ``type_id`` (rollout tables; its pairs pooled), else ``pair``, else one
    human; a sequence is (pair, task) or ``sequence``. With a ``task`` column the history of a
    sequence is k_t = task and n_r = the earlier tasks of its pair with a robot grasp.
    Returns {human id: dict(codes, mask, robot_actions, k_t, n_r)}.
    """
    import pandas as pd

    missing = [k for k in ("code9", "robot_action", "step") if k not in df.columns]
    if missing:
        raise ValueError(f"{source}: type fitting needs column(s) {', '.join(missing)} (have: {', '.join(map(str, df.columns))})")
    df = df.reset_index(drop=True)
    ra = df["robot_action"].to_numpy()
    if ra.dtype.kind in "iu":
        r = ra.astype(np.int64)
    else:
        lookup = {n: i for i, n in enumerate(spec.ROBOT_ACTIONS)}
        r = np.array([lookup.get(v, -1) if isinstance(v, str) else int(v) for v in ra], np.int64)
    bad = np.flatnonzero((r < 0) | (r >= spec.R_A))
    if len(bad):
        raise ValueError(f"{source}: row {int(bad[0])}: unknown robot action {ra[bad[0]]!r} "
                         f"(known: {', '.join(spec.ROBOT_ACTIONS)})")
    code = pd.to_numeric(df["code9"], errors="coerce").to_numpy()
    bad = np.flatnonzero(~np.isfinite(code) | (code < 0) | (code >= N_CODES))
    if len(bad):
        raise ValueError(f"{source}: row {int(bad[0])}: observation code {df['code9'].iloc[bad[0]]!r} (expected 0..{N_CODES - 1})")
    df = df.assign(_r=r, _z=code.astype(np.int64))
    human = "type_id" if "type_id" in df.columns else ("pair" if "pair" in df.columns else None)
    pair = "pair" if "pair" in df.columns else None
    seq_cols = [c for c in (pair, "task") if c is not None and c in df.columns] or (
        ["sequence"] if "sequence" in df.columns else [])
    if not seq_cols:
        raise ValueError(f"{source}: no sequence id (columns pair/task or sequence)")
    out = {}
    for hid, g in (df.groupby(human, sort=True) if human else [(0, df)]):
        codes, ras, kt, nr = [], [], [], []
        for _pid, gp in (g.groupby(pair, sort=True) if pair else [(0, g)]):
            grasped_before = 0
            for key, gs in gp.groupby(seq_cols, sort=True):
                gs = gs.sort_values("step", kind="stable")
                if gs["step"].duplicated().any():
                    raise ValueError(f"{source}: row {int(gs.index[gs['step'].duplicated()][0])}: sequence {key!r} "
                                     "repeats a step number")
                codes.append(gs["_z"].to_numpy())
                ras.append(gs["_r"].to_numpy())
                task = int(gs["task"].iloc[0]) if "task" in gs.columns else 0
                kt.append(task)
                nr.append(min(grasped_before, task))
                grasped_before += int((gs["_r"] == spec.robot_action("grasp")).any())
        L = max(len(x) for x in codes)
        n = len(codes)
        C = np.zeros((n, L), np.int32)
        Rr = np.zeros((n, L), np.int32)
        M = np.zeros((n, L), bool)
        for i, (z, a) in enumerate(zip(codes, ras)):
            C[i, : len(z)], Rr[i, : len(a)], M[i, : len(z)] = z, a, True
        out[hid.item() if hasattr(hid, "item") else hid] = dict(codes=C, mask=M, robot_actions=Rr, k_t=np.array(kt),
                                                                n_r=np.array(nr))
    return out
