"""Human-type fitting: the trait vector in [0, 1]^4 that best explains logged observation codes.

The data are what the robot sees of one human: per decision step the 9-bit observation
code (``fabric_jax.models.observations``) and the robot action before it; the model is
the human's trait-blended MDP, its solved noisy policy and the recognition model of
``fabric_jax.humans.likelihood`` (forward algorithm over the hidden human state).

The fit is a coarse grid over the trait cube (one batched solve) followed by Adam on
logit-parameterised traits, ``traits = sigmoid(theta)``. Gradients go through the blend
and through the solved policy: value iteration (a ``while_loop``) runs on stopped
gradients and only picks the greedy policy pi*; the returned Q is then the exact policy
evaluation of pi* (a 12x12 linear solve), which equals the value-iteration fixed point
and is differentiable in T and R (the greedy policy is piecewise constant in the traits).
One jitted value-and-gradient function serves the refinement and the curvature (central
differences of the exact gradient), so a fit compiles once per data-shape bucket.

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
from fabric_jax.humans.likelihood import EmissionConfig, _loglik_one, emission_table, sequence_loglik
from fabric_jax.humans.model import (
    HumanConfig, HumanParams, HumanState, _TERMINAL, _drop, action_probs, effective_traits,
    make_params_batch, robot_tables,
)
from fabric_jax.humans.tables import blend, trait_basis
from fabric_jax.models.observations import N_CODES
from fabric_jax.solvers.value_iteration import value_iteration

__all__ = ["TypeFit", "differentiable_params", "type_loglik", "trait_grid", "fit_type", "check_type_data",
           "type_data_from_table"]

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


def _solve_differentiable(T, R, gamma, config: HumanConfig):
    """Q (A, S) of the MDP, exact and differentiable: greedy policy from VI, then policy evaluation."""
    if config.episodic:
        R = R.at[:, jnp.asarray(_TERMINAL), :].set(0.0)
    from fabric_jax.models.pomdp import MDP

    sg = jax.lax.stop_gradient
    mdp = MDP(T=sg(T), R=sg(R), gamma=sg(gamma), b0=jnp.zeros(T.shape[-1], T.dtype).at[0].set(1.0))
    sol = value_iteration(mdp, tol=config.vi_tol, max_iter=config.vi_max_iter, validate=False)
    r = jnp.sum(T * R, axis=-1)  # (A, S)
    pi = sol.policy  # (S,)
    s = jnp.arange(T.shape[-1])
    P = T[pi, s]  # (S, S')
    V = jnp.linalg.solve(jnp.eye(T.shape[-1], dtype=T.dtype) - gamma * P, r[pi, s])
    return r + gamma * jnp.einsum("ast,t->as", T, V), sol.converged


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
        T = _drop(T, config.rules.impossible_eps)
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
        return _loglik_one(p, z, m, ra, E)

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


@functools.partial(jax.jit, static_argnames=("config", "emission"))
def _nll_and_grad(x, codes, mask, ra, hk, hr, hidx, basis, config, emission):
    """Negative total log-likelihood at traits x (4,) and its gradient in x (one compile serves all)."""
    f = lambda y: -_loglik_hist(y, codes, mask, ra, hk, hr, hidx, config, emission, basis)  # noqa: E731
    return jax.value_and_grad(f)(x)


def _refine(theta0, args, config, emission, steps, learning_rate):
    """Adam on theta, traits = _EDGE + (1 - 2 _EDGE) sigmoid(theta); returns the best theta and the history."""
    opt = optax.adam(learning_rate)
    state = opt.init(theta0)
    theta, best, best_val, hist = theta0, theta0, np.inf, []
    for _ in range(steps + 1):
        sig = jax.nn.sigmoid(theta)
        val, gx = _nll_and_grad(_EDGE + (1 - 2 * _EDGE) * sig, *args, config, emission)
        val = float(val)
        hist.append(-val)
        if val < best_val:
            best, best_val = theta, val
        g = jnp.nan_to_num(gx * (1 - 2 * _EDGE) * sig * (1 - sig))
        upd, state = opt.update(g, state, theta)
        theta = optax.apply_updates(theta, upd)
    return best, np.asarray(hist[:-1] if steps else hist)


def _hessian(x, args, config, emission, h: float = 1e-2):
    """(4, 4) Hessian of the negative log-likelihood by central differences of the exact gradient.

    Steps are kept inside [0, 1] (one-sided at the cube's faces). Symmetrised.
    """
    x = np.asarray(x, np.float64)
    H = np.zeros((x.size, x.size))
    for j in range(x.size):
        lo, hi = x.copy(), x.copy()
        lo[j], hi[j] = max(x[j] - h, 0.0), min(x[j] + h, 1.0)
        g_hi = np.asarray(_nll_and_grad(jnp.asarray(hi, jnp.float32), *args, config, emission)[1], np.float64)
        g_lo = np.asarray(_nll_and_grad(jnp.asarray(lo, jnp.float32), *args, config, emission)[1], np.float64)
        H[:, j] = (g_hi - g_lo) / (hi[j] - lo[j])
    return 0.5 * (H + H.T)


def fit_type(codes, mask=None, robot_actions=None, *, k_t=None, n_r=None, config: HumanConfig = HumanConfig(),
             emission: EmissionConfig = EmissionConfig(), grid_points: int = 4, steps: int = 60,
             learning_rate: float = 0.1, source: str = "type data") -> TypeFit:
    """The trait vector of one human from its logged sequences.

    codes: (N, L) int 9-bit observation codes; mask: (N, L) bool (False = padding);
    robot_actions: (N, L) int robot action before each observation (default idle);
    k_t, n_r: (N,) history of the human at each sequence's start (default: a fresh human);
    grid_points: per-trait grid resolution of the start; steps: Adam refinement steps.
    """
    c, m, r = check_type_data(codes, mask, robot_actions, source)
    hk, hr, hidx = _history_index(k_t, n_r, c.shape[0])
    n_seq, n_real = int(c.shape[0]), len(hk)
    # pad to shape buckets so that many humans share a few compiled functions
    N, L, H = _bucket(c.shape[0], 8), -(-c.shape[1] // 16) * 16, _bucket(len(hk), 1)
    c, m, r = (np.pad(x, ((0, N - x.shape[0]), (0, L - x.shape[1]))) for x in (c, m, r))
    hidx = np.pad(hidx, (0, N - len(hidx)))
    hk, hr = np.pad(hk, (0, H - len(hk)), mode="edge"), np.pad(hr, (0, H - len(hr)), mode="edge")
    basis = trait_basis()
    grid = trait_grid(grid_points)
    C, Mk, Ra = jnp.asarray(c), jnp.asarray(m), jnp.asarray(r)
    gll = np.zeros(len(grid))
    for h in range(n_real):  # one batched solve of the grid per distinct history
        hist = HumanState(s=jnp.int32(0), k_t=jnp.int32(hk[h]), n_r=jnp.int32(hr[h]), interfered=jnp.bool_(False),
                          n_fail=jnp.int32(0), t=jnp.int32(0))
        gp = make_params_batch(grid, history=hist, config=config)
        Mh = Mk & jnp.asarray(hidx == h)[:, None]
        gll += np.asarray(sequence_loglik(gp, C, Mh, Ra, emission), np.float64).sum(0)
    gll = np.where(np.isfinite(gll), gll, -np.inf)
    w = np.exp(gll - gll.max())
    w /= w.sum()
    g_mean = (w[:, None] * grid).sum(0)
    g_std = np.sqrt(np.maximum((w[:, None] * (grid - g_mean) ** 2).sum(0), 0.0))
    x0 = np.clip(grid[int(np.argmax(gll))], 0.05, 0.95)
    theta0 = jnp.asarray(np.log(x0 / (1 - x0)), jnp.float32)
    args = (C, Mk, Ra, jnp.asarray(hk), jnp.asarray(hr), jnp.asarray(hidx), basis)
    theta, hist = _refine(theta0, args, config, emission, int(steps), float(learning_rate))
    x = _EDGE + (1 - 2 * _EDGE) * jax.nn.sigmoid(theta)
    ll = -float(_nll_and_grad(x, *args, config, emission)[0])
    if not ll >= gll.max():  # the refinement must never end below its start
        x, ll = jnp.asarray(grid[int(np.argmax(gll))]), float(gll.max())
    H = _hessian(x, args, config, emission)
    return TypeFit(traits=np.asarray(x, np.float64), std=_laplace_std(H), grid_traits=g_mean, grid_std=g_std,
                   loglik=ll, grid=grid, grid_loglik=gll, history=np.asarray(hist, np.float64), hessian=H,
                   n_sequences=n_seq, n_steps=int(m.sum()))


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
