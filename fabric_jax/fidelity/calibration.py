"""Calibration as a fit: the environment parameters that make a simulated study match the original's models.

Generic over any parameter pytree built from frozen dataclasses (``EnvParams`` with its nested ``EventParams``):

- ``ParamSpace``: the free parameters, each a *path* into the pytree with box bounds ``(lo, hi)``.
  A path is a field (``"gamma"``), a nested field (``"event.wait_time"``), one element of a vector
  field (``"p_miss[2]"``), or a whole vector set to one value (``"p_false[*]"``). A point of the
  space is a vector ``u`` in the unit cube [0, 1]^d; ``space.apply(base, u)`` writes
  ``lo + u (hi - lo)`` into a copy of ``base``; ``space.batch(base, U)`` does it for (n, d) points at
  once, giving a batched pytree (leading axis n on every leaf) for one vmapped rollout.
- ``sobol_points``: space-filling points of the cube (scipy's scrambled Sobol sequence).
- ``study_fit``: the fit loss of every setting of a batch from per-(setting, pair) code counts and task
  utilities: mean TV distance of the code histograms to the reference on the fit cells, plus the rank
  disagreement (1 - Spearman) / 2 of the performance means and a scale term
  mean |mu - mu_ref| / sd(mu_ref), both on the fit cells; the same metrics on the held-out cells.
- ``Surrogate`` / ``fit_surrogate`` / ``minimise_surrogate``: a smooth (quadratic, ridge) model of the loss over
  the cube, minimised with optax Adam through a sigmoid reparametrisation (stays inside the box).
- ``calibrate(evaluate, space, base, key, ...)``: rounds of batched search (Sobol points in a box that
  shrinks around the best point so far), optionally one surrogate proposal per round; ``evaluate(batch)``
  is the caller's jitted, vmapped simulator returning per-setting losses (``study_fit`` rows).
"""

from __future__ import annotations

import dataclasses
import re
from typing import Any, Callable, NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pandas as pd
import scipy.stats

__all__ = ["ParamSpace", "ParamSpaceError", "sobol_points", "cell_arrays", "summary_cells", "study_fit",
           "FIT_COLUMNS",
           "Surrogate", "fit_surrogate", "minimise_surrogate", "calibrate", "CalibrationResult", "study_evaluator",
           "reference_cells"]

_PATH = re.compile(r"^([A-Za-z_][A-Za-z_0-9]*(?:\.[A-Za-z_][A-Za-z_0-9]*)*)(?:\[(\d+|\*)\])?$")


class ParamSpaceError(ValueError):
    """A parameter space or one of its paths is invalid; the message names the path."""


def _get(tree, fields):
    for f in fields:
        if not dataclasses.is_dataclass(tree) or not hasattr(tree, f):
            raise ParamSpaceError(f"no field {f!r} in {type(tree).__name__}")
        tree = getattr(tree, f)
    return tree


def _set(tree, fields, value):
    if not fields:
        return value
    head, rest = fields[0], fields[1:]
    return dataclasses.replace(tree, **{head: _set(getattr(tree, head), rest, value)})


@dataclasses.dataclass(frozen=True)
class ParamSpace:
    """Free parameters: ``names`` (paths) with bounds ``lo``, ``hi`` (tuples of floats, lo < hi)."""

    names: tuple[str, ...]
    lo: tuple[float, ...]
    hi: tuple[float, ...]

    @classmethod
    def from_bounds(cls, bounds: dict) -> "ParamSpace":
        """From ``{path: (lo, hi)}`` (e.g. a Hydra config section)."""
        if not bounds:
            raise ParamSpaceError("ParamSpace: no parameters given")
        names, lo, hi = [], [], []
        for k, v in bounds.items():
            try:
                a, b = (float(x) for x in v)
            except (TypeError, ValueError):
                raise ParamSpaceError(f"ParamSpace: {k!r}: bounds must be [lo, hi], got {v!r}") from None
            names.append(str(k))
            lo.append(a)
            hi.append(b)
        return cls(tuple(names), tuple(lo), tuple(hi))

    def __post_init__(self):
        if not (len(self.names) == len(self.lo) == len(self.hi)) or not self.names:
            raise ParamSpaceError(f"ParamSpace: {len(self.names)} names, {len(self.lo)} lo, {len(self.hi)} hi")
        for n, a, b in zip(self.names, self.lo, self.hi):
            if not _PATH.match(n):
                raise ParamSpaceError(f"ParamSpace: path {n!r} is not field[.field][[i]|[*]]")
            if not (np.isfinite(a) and np.isfinite(b) and a < b):
                raise ParamSpaceError(f"ParamSpace: {n!r}: bounds ({a}, {b}) must be finite with lo < hi")
        if len(set(self.names)) != len(self.names):
            raise ParamSpaceError(f"ParamSpace: a path is repeated in {self.names}")

    @property
    def dim(self) -> int:
        return len(self.names)

    def check(self, base) -> None:
        """Refuse paths that do not address a float leaf of ``base`` (naming the path)."""
        for n in self.names:
            fields, idx = _parse(n)
            try:
                leaf = np.asarray(_get(base, fields))
            except ParamSpaceError as e:
                raise ParamSpaceError(f"ParamSpace: path {n!r}: {e}") from None
            if idx is None and leaf.ndim != 0:
                raise ParamSpaceError(f"ParamSpace: path {n!r} is a vector of shape {leaf.shape}: "
                                      f"use {n}[i] or {n}[*]")
            if idx is not None and idx != "*" and (leaf.ndim != 1 or not 0 <= idx < leaf.shape[0]):
                raise ParamSpaceError(f"ParamSpace: path {n!r}: index outside shape {leaf.shape}")

    def values(self, u) -> np.ndarray:
        """Unit-cube points (..., d) -> parameter values (..., d)."""
        u = np.asarray(u, np.float64)
        if u.shape[-1] != self.dim:
            raise ParamSpaceError(f"ParamSpace: points have {u.shape[-1]} coordinates, the space has {self.dim}")
        lo, hi = np.asarray(self.lo), np.asarray(self.hi)
        return lo + np.clip(u, 0.0, 1.0) * (hi - lo)

    def apply(self, base, u):
        """One point u (d,) -> a copy of ``base`` with the free parameters set (works under jit for jnp u)."""
        lo, hi = jnp.asarray(self.lo, jnp.float32), jnp.asarray(self.hi, jnp.float32)
        v = lo + jnp.clip(jnp.asarray(u, jnp.float32), 0.0, 1.0) * (hi - lo)
        out = base
        for j, n in enumerate(self.names):
            fields, idx = _parse(n)
            leaf = jnp.asarray(_get(out, fields), jnp.float32)
            if idx is None:
                new = v[j].reshape(leaf.shape)
            elif idx == "*":
                new = jnp.full(leaf.shape, v[j], jnp.float32)
            else:
                new = leaf.at[idx].set(v[j])
            out = _set(out, fields, new)
        return out

    def batch(self, base, U):
        """Points U (n, d) -> a batched pytree (leading axis n on every leaf)."""
        U = jnp.asarray(U, jnp.float32)
        if U.ndim != 2 or U.shape[1] != self.dim:
            raise ParamSpaceError(f"ParamSpace.batch: points of shape {U.shape}, expected (n, {self.dim})")
        self.check(base)
        return jax.vmap(lambda u: self.apply(base, u))(U)

    def to_unit(self, base) -> np.ndarray:
        """The point of the cube where ``base`` lies (clipped into the box)."""
        out = []
        for n, a, b in zip(self.names, self.lo, self.hi):
            fields, idx = _parse(n)
            leaf = np.asarray(_get(base, fields), np.float64)
            x = float(leaf) if idx is None else float(leaf.mean() if idx == "*" else leaf[idx])
            out.append((np.clip(x, a, b) - a) / (b - a))
        return np.asarray(out)


def _parse(path):
    m = _PATH.match(path)
    fields = m.group(1).split(".")
    idx = m.group(2)
    return fields, (None if idx is None else ("*" if idx == "*" else int(idx)))


def sobol_points(n: int, d: int, seed: int = 0, center=None, width: float = 1.0) -> np.ndarray:
    """(n, d) scrambled Sobol points in [0, 1]^d; with ``center`` (d,), in the box center +- width/2 (clipped)."""
    if n < 1 or d < 1:
        raise ValueError(f"sobol_points: need n >= 1 and d >= 1, got {n}, {d}")
    q = scipy.stats.qmc.Sobol(d, scramble=True, seed=seed)
    m = int(np.ceil(np.log2(max(n, 2))))
    u = q.random_base2(m)[:n]
    if center is None:
        return u
    c = np.asarray(center, np.float64)
    lo = np.clip(c - width / 2, 0.0, 1.0 - width) if width < 1 else np.zeros(d)
    return np.clip(lo + u * min(width, 1.0), 0.0, 1.0)


# --------------------------------------------------------------------------- the fit loss

FIT_COLUMNS = ("loss", "tv_fit", "tv_heldout", "tv_heldout_clean", "spearman_fit", "spearman_heldout",
               "spearman_all", "mu_err_fit", "reactive_best_types", "base_minus_random", "type_separation")


def cell_arrays(code6_counts, utility, policy_id, type_id, n_policies: int, n_types: int, task_hist=None,
                n_hist_tasks=None):
    """Per-setting cell statistics from per-pair ones.

    code6_counts: (n_settings, n_pairs, 64); utility: (n_settings, n_pairs, n_tasks); policy_id / type_id:
    (n_pairs,). Returns (hist (n_settings, P, T, 64), mu (n_settings, T, P)). By default a cell's histogram
    weighs every step alike (its summed counts, normalised); with ``task_hist`` (n_settings, n_pairs, 64: sums
    of per-task normalised histograms) and ``n_hist_tasks`` (n_settings, n_pairs) it is the mean over the
    cell's tasks of each task's histogram, as the original's observation model was built
    (``StudySummary.code6_task_hist`` / ``n_recorded_tasks``; see ``fabric_jax.fidelity.metrics``). A cell
    with no valid step (or no recorded task) gets a uniform histogram.
    """
    c = np.asarray(code6_counts, np.float64)
    u = np.asarray(utility, np.float64)
    pid, tid = np.asarray(policy_id), np.asarray(type_id)
    n = c.shape[0]
    cell = pid * n_types + tid
    npair = np.bincount(cell, minlength=n_policies * n_types)
    if np.any(npair == 0):
        i = int(np.argmin(npair))
        raise ValueError(f"cell_arrays: no pair for (policy={i // n_types}, type={i % n_types})")
    if (task_hist is None) != (n_hist_tasks is None):
        raise ValueError("cell_arrays: task_hist and n_hist_tasks go together")
    counts = np.zeros((n, n_policies * n_types, c.shape[-1]))
    if task_hist is None:
        np.add.at(counts, (slice(None), cell), c)
        tot = counts.sum(-1, keepdims=True)
    else:
        th, nt = np.asarray(task_hist, np.float64), np.asarray(n_hist_tasks, np.float64)
        if th.shape != c.shape or nt.shape != c.shape[:2]:
            raise ValueError(f"cell_arrays: task_hist {th.shape} / n_hist_tasks {nt.shape} do not match "
                             f"code6_counts {c.shape}")
        np.add.at(counts, (slice(None), cell), th)
        tot = np.zeros((n, n_policies * n_types, 1))
        np.add.at(tot, (slice(None), cell), nt[..., None])
    usum = np.zeros((n, n_policies * n_types))
    np.add.at(usum, (slice(None), cell), u.mean(-1))
    hist = np.where(tot > 0, counts / np.where(tot > 0, tot, 1.0), 1.0 / c.shape[-1])
    mu = (usum / npair).reshape(n, n_policies, n_types).transpose(0, 2, 1)
    return hist.reshape(n, n_policies, n_types, -1), mu


def recorded_task_hists(summary, first_rate=None):
    """(task_hist, n_tasks) of a ``StudySummary`` as the original's recorder saw its tasks: each task's first step
    recorded with probability ``first_rate[policy]`` ((P,), ``first_step_rates``), the expectation over that coin
    (the summary's histograms without and with the first step, weighed); None: never (``code6_task_hist``)."""
    th, nt = np.asarray(summary.code6_task_hist, np.float64), np.asarray(summary.n_recorded_tasks, np.float64)
    if first_rate is None:
        return th, nt
    q = np.asarray(first_rate, np.float64)[np.asarray(summary.policy_id)]  # (n_pairs,)
    if np.any(~np.isfinite(q)) or np.any((q < 0) | (q > 1)):
        raise ValueError(f"recorded_task_hists: first_rate must be in [0, 1], got {np.asarray(first_rate)}")
    th0, nt0 = np.asarray(summary.code6_task_hist0, np.float64), np.asarray(summary.n_recorded_tasks0, np.float64)
    return (1 - q)[:, None] * th + q[:, None] * th0, (1 - q) * nt + q * nt0


def first_step_rates(policy_names, kinds) -> np.ndarray:
    """(P,) the share of tasks whose first decision step the original's recorder caught, per policy of the
    simulation study (``reference.reference_recorder``), pooled by controller kind (``kinds``, e.g.
    ``RobotPolicy.kind``) over the fit half of the whole study's cells (``metrics.cell_split`` of
    ``SIM_POLICIES`` x ``SIM_TYPES``) without the reference's defective ones: 0.117 for the A-POMDPs, 0.420 for
    the reactive robot. Held-out cells lend nothing."""
    from fabric_jax.fidelity.metrics import cell_split
    from fabric_jax.fidelity.reference import reference_defects, reference_recorder
    from fabric_jax.sim.study import SIM_POLICIES, SIM_TYPES

    rec = reference_recorder()
    unknown = [p for p in policy_names if p not in SIM_POLICIES]
    if unknown:
        raise ValueError(f"first_step_rates: {unknown} are not policies of the simulation study ({list(SIM_POLICIES)})")
    full = cell_split(len(SIM_POLICIES), len(SIM_TYPES))
    fit = full[np.ix_([SIM_POLICIES.index(p) for p in policy_names], [SIM_TYPES.index(t) for t in rec.type_names])]
    clean = reference_defects().clean_mask(policy_names, rec.type_names)
    return rec.first_step_rates(policy_names, kinds, fit & clean)


def summary_cells(summary, n_policies: int, n_types: int, first_rate=None):
    """(hist, mu) of a ``fabric_jax.sim.study.StudySummary`` in the original's terms: per cell the mean over its
    tasks of each task's histogram of recorded steps (``cell_arrays`` with ``recorded_task_hists``: the first
    step recorded at ``first_rate`` per policy, default never)."""
    th, nt = recorded_task_hists(summary, first_rate)
    return cell_arrays(summary.code6_counts, summary.utility, summary.policy_id, summary.type_id, n_policies,
                       n_types, task_hist=th, n_hist_tasks=nt)


def _spearman_rows(a, b):
    """Spearman per row of a (n, m) against b (m,); constant rows give 0."""
    ra = scipy.stats.rankdata(a, axis=-1)
    rb = scipy.stats.rankdata(b)
    ra = ra - ra.mean(-1, keepdims=True)
    rb = rb - rb.mean()
    den = np.sqrt((ra ** 2).sum(-1) * (rb ** 2).sum())
    return np.where(den > 0, (ra * rb).sum(-1) / np.where(den > 0, den, 1.0), 0.0)


def study_fit(hist, mu, ref_hist, ref_mu, fit_mask, w_rank: float = 0.5, w_mu: float = 0.1,
              reactive: int | None = None, base: int = 0, clean_mask=None, w_order: float = 0.0) -> pd.DataFrame:
    """The fit loss and held-out metrics of every setting.

    hist: (n, P, T, 64); mu: (n, T, P); ref_hist (P, T, 64), ref_mu (T, P): the reference cells in the same
    order; fit_mask: (P, T) bool (True = fit cell); clean_mask: (P, T) bool (True = the reference cell holds no
    defective task; default all): the loss reads only fit cells that are clean, ``tv_heldout`` every held-out
    cell and ``tv_heldout_clean`` the clean ones. loss = tv_fit + w_rank (1 - spearman_fit) / 2 + w_mu mu_err_fit
    + w_order (max(0, random - base) / sd(mu_ref) + max(0, reactive-best types - 1) / T): ``w_order`` > 0 steers
    the search to settings keeping the simulation study's orderings (base >= random, reactive best for <= 1 type).
    Returns one row per setting with ``FIT_COLUMNS``.
    """
    h = np.asarray(hist, np.float64)
    m = np.asarray(mu, np.float64)
    rh, rm = np.asarray(ref_hist, np.float64), np.asarray(ref_mu, np.float64)
    held = ~np.asarray(fit_mask, bool)
    clean = np.ones(held.shape, bool) if clean_mask is None else np.asarray(clean_mask, bool)
    if h.shape[1:] != rh.shape or m.shape[1:] != rm.shape or held.shape != rh.shape[:2] or clean.shape != held.shape:
        raise ValueError(f"study_fit: shapes hist {h.shape}, mu {m.shape}, ref {rh.shape} / {rm.shape}, "
                         f"fit_mask {held.shape}, clean_mask {clean.shape} do not agree")
    if w_order < 0:
        raise ValueError(f"study_fit: w_order {w_order} < 0")
    fit = ~held & clean
    if not fit.any():
        raise ValueError("study_fit: no clean fit cell")
    tv = 0.5 * np.abs(h - rh[None]).sum(-1)  # (n, P, T)
    fit_tp = fit.T  # (T, P) layout of mu
    sp_fit = _spearman_rows(m[:, fit_tp], rm[fit_tp])
    sp_ho = _spearman_rows(m[:, held.T], rm[held.T]) if held.any() else np.full(len(m), np.nan)
    sp_all = _spearman_rows(m.reshape(len(m), -1), rm.ravel())
    scale = max(float(rm.std()), 1e-6)
    mu_err = np.abs(m[:, fit_tp] - rm[fit_tp]).mean(-1) / scale
    tv_fit = tv[:, fit].mean(-1)
    best = m.argmax(-1)  # (n, T)
    reactive_best = (best == reactive).sum(-1) if reactive is not None else np.zeros(len(m), int)
    base_minus_random = m[:, :, base].mean(-1) - m.mean((-1, -2))
    order = np.maximum(0.0, -base_minus_random) / scale + np.maximum(0, reactive_best - 1) / m.shape[1]
    n_t = h.shape[2]
    if n_t > 1:
        d = 0.5 * np.abs(h[:, :, :, None, :] - h[:, :, None, :, :]).sum(-1)  # (n, P, T, T)
        iu = np.triu_indices(n_t, 1)
        sep = d[:, :, iu[0], iu[1]].mean((-1, -2))
    else:
        sep = np.full(len(m), np.nan)
    return pd.DataFrame(dict(
        loss=tv_fit + w_rank * (1.0 - sp_fit) / 2.0 + w_mu * mu_err + w_order * order,
        tv_fit=tv_fit, tv_heldout=tv[:, held].mean(-1) if held.any() else np.nan,
        tv_heldout_clean=tv[:, held & clean].mean(-1) if (held & clean).any() else np.nan,
        spearman_fit=sp_fit, spearman_heldout=sp_ho, spearman_all=sp_all, mu_err_fit=mu_err,
        reactive_best_types=reactive_best, base_minus_random=base_minus_random, type_separation=sep))


# --------------------------------------------------------------------------- surrogate


class Surrogate(NamedTuple):
    """Quadratic model of the loss over the unit cube: w (n_features,), feature scaling mean/sd."""

    w: Any
    d: int


def _features(u, d):
    u = jnp.asarray(u)
    iu = np.triu_indices(d)
    quad = (u[..., :, None] * u[..., None, :])[..., iu[0], iu[1]]
    return jnp.concatenate([jnp.ones(u.shape[:-1] + (1,)), u, quad], -1)


def fit_surrogate(U, loss, ridge: float = 1e-6) -> Surrogate:
    """Least squares quadratic fit of loss (n,) over points U (n, d); ``ridge`` (relative to the number of
    points) regularises every coefficient but the intercept, so fewer points than features still fit."""
    U = np.asarray(U, np.float64)
    y = np.asarray(loss, np.float64)
    if U.ndim != 2 or y.shape != (U.shape[0],):
        raise ValueError(f"fit_surrogate: points {U.shape} and losses {y.shape} do not agree")
    ok = np.isfinite(y)
    if ok.sum() < 2:
        raise ValueError("fit_surrogate: fewer than 2 finite losses")
    X = np.asarray(_features(U[ok], U.shape[1]), np.float64)
    reg = np.eye(X.shape[1]) * ridge * len(X)
    reg[0, 0] = 0.0
    A = X.T @ X + reg
    w = np.linalg.solve(A, X.T @ y[ok])
    return Surrogate(w=jnp.asarray(w, jnp.float32), d=int(U.shape[1]))


def minimise_surrogate(s: Surrogate, u0, steps: int = 300, learning_rate: float = 0.05) -> np.ndarray:
    """Minimise the surrogate over the cube with optax Adam on logits (u = sigmoid(z)). Returns u (d,)."""
    z0 = jnp.log(jnp.clip(jnp.asarray(u0, jnp.float32), 1e-3, 1 - 1e-3)) - \
        jnp.log1p(-jnp.clip(jnp.asarray(u0, jnp.float32), 1e-3, 1 - 1e-3))
    opt = optax.adam(learning_rate)

    def f(z):
        return (_features(jax.nn.sigmoid(z), s.d) @ s.w).sum()

    @jax.jit
    def run(z):
        def body(c, _):
            z, st = c
            g = jax.grad(f)(z)
            upd, st = opt.update(g, st)
            return (optax.apply_updates(z, upd), st), None

        (z, _), _ = jax.lax.scan(body, (z, opt.init(z)), None, length=steps)
        return jax.nn.sigmoid(z)

    return np.asarray(run(z0), np.float64)


# --------------------------------------------------------------------------- search


@dataclasses.dataclass(frozen=True)
class CalibrationResult:
    """best_u (d,): the best point; best: its row; history: every evaluated point (columns u_0.., value
    columns of the space's names, round, source ("search" | "surrogate" | "base"), and the fit columns)."""

    best_u: np.ndarray
    best: dict
    history: pd.DataFrame
    space: ParamSpace


def calibrate(evaluate: Callable[[np.ndarray], pd.DataFrame], space: ParamSpace, base, n_samples: int = 256,
              n_rounds: int = 3, shrink: float = 0.5, surrogate: bool = True, seed: int = 0,
              include_base: bool = True, log: Callable[[str], None] | None = None) -> CalibrationResult:
    """Batched search for the point of ``space`` minimising ``evaluate``'s loss.

    evaluate: (n, d) unit points -> DataFrame with ``loss`` (and any metrics) per point, one batched call.
    Round r evaluates ``n_samples`` Sobol points of a box of width shrink**r around the best point so far
    (the whole cube in round 0), plus (``surrogate``) the minimiser of a quadratic surrogate fitted to every
    point evaluated so far, and (round 0, ``include_base``) the base setting itself.
    """
    if n_samples < 1 or n_rounds < 1:
        raise ValueError(f"calibrate: n_samples and n_rounds must be >= 1, got {n_samples}, {n_rounds}")
    if not 0 < shrink <= 1:
        raise ValueError(f"calibrate: shrink must be in (0, 1], got {shrink}")
    space.check(base)
    frames = []
    best_u, best_loss = None, np.inf
    u_base = space.to_unit(base)
    for r in range(n_rounds):
        width = shrink ** r
        U = sobol_points(n_samples, space.dim, seed=seed + r, center=None if r == 0 else best_u, width=width)
        src = ["search"] * len(U)
        if r == 0 and include_base:
            U = np.vstack([u_base[None], U])
            src = ["base"] + src
        if surrogate and frames:
            hist = pd.concat(frames, ignore_index=True)
            Uh = hist[[f"u_{j}" for j in range(space.dim)]].to_numpy()
            if len(Uh) >= 1 + space.dim + space.dim * (space.dim + 1) // 2:  # >= one point per feature
                sur = fit_surrogate(Uh, hist.loss.to_numpy())
                U = np.vstack([U, minimise_surrogate(sur, best_u)[None]])
                src = src + ["surrogate"]
        res = evaluate(U).reset_index(drop=True)
        if len(res) != len(U) or "loss" not in res.columns:
            raise ValueError(f"calibrate: evaluate returned {len(res)} rows (need {len(U)}) with a 'loss' column")
        vals = space.values(U)
        df = pd.DataFrame({f"u_{j}": U[:, j] for j in range(space.dim)})
        for j, n in enumerate(space.names):
            df[n] = vals[:, j]
        df["round"] = r
        df["source"] = src
        df = pd.concat([df, res], axis=1)
        frames.append(df)
        i = int(np.nanargmin(res.loss.to_numpy()))
        if res.loss.iloc[i] < best_loss:
            best_loss, best_u = float(res.loss.iloc[i]), U[i].copy()
        if log is not None:
            log(f"calibrate: round {r + 1}/{n_rounds}: {len(U)} settings, best loss {best_loss:.4f} "
                f"(this round {float(res.loss.min()):.4f}, width {width:.3f})")
    history = pd.concat(frames, ignore_index=True)
    j = int(np.argmin(history.loss.to_numpy()))
    return CalibrationResult(best_u=best_u, best=history.iloc[j].to_dict(), history=history, space=space)


# --------------------------------------------------------------------------- the simulation study


def reference_cells(reference, policy_names: Sequence[str], type_names: Sequence[str]):
    """(ref_hist (P, T, 64), ref_mu (T, P)) of ``reference`` in the given policy / type order (by name)."""
    pi = [reference.policy_index(n) for n in policy_names]
    ti = [reference.type_index(n) for n in type_names]
    return reference.histograms[np.ix_(pi, ti)], reference.mu[np.ix_(ti, pi)]


def study_evaluator(key, study, reference, space: ParamSpace, base, fit_mask=None, n_seeds: int = 1,
                    chunk: int = 64, w_rank: float = 0.5, w_mu: float = 0.1, run=None, clean_mask=None,
                    w_order: float = 0.0):
    """``evaluate(U)`` for ``calibrate``: every point of U as a batch of settings of ``base`` through
    ``run_study`` (one jitted vmapped call per chunk, common random numbers), scored by ``study_fit``
    against ``reference`` (cells matched by name; ``clean_mask`` (P, T) in the study's order, e.g.
    ``reference.reference_defects().clean_mask(...)``: the fit skips the reference's defective cells).
    ``study``: a ``fabric_jax.sim.study.Study``; ``run``: the study runner (default
    ``fabric_jax.sim.study.run_study``)."""
    from fabric_jax.fidelity.metrics import cell_split
    from fabric_jax.sim import study as st

    run = st.run_study if run is None else run
    P, T = len(study.policy_names), len(study.type_names)
    rh, rm = reference_cells(reference, study.policy_names, study.type_names)
    fit = cell_split(P, T) if fit_mask is None else np.asarray(fit_mask, bool)
    reactive = list(study.policy_names).index("reactive") if "reactive" in study.policy_names else None
    base_i = list(study.policy_names).index("base") if "base" in study.policy_names else 0
    space.check(base)
    q = first_step_rates(study.policy_names, np.asarray(study.robot_policies.kind))

    def evaluate(U):
        batch = space.batch(base, U)
        s = run(key, study.robot_policies, study.humans, study.scenario, batch, n_seeds=n_seeds, chunk=chunk)
        hist, mu = summary_cells(s, P, T, first_rate=q)
        out = study_fit(hist, mu, rh, rm, fit, w_rank=w_rank, w_mu=w_mu, reactive=reactive, base=base_i,
                        clean_mask=clean_mask, w_order=w_order)
        out["mean_mu"] = mu.mean((-1, -2))
        out["task_success"] = np.asarray(s.task_success, np.float64).mean((-1, -2))
        return out

    return evaluate
