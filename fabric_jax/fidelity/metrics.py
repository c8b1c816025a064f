"""Fidelity metrics: how far a simulated study is from the original's trained models.

Everything takes the layouts of the original's ``.mat``: histograms ``[n_policies, n_types, 64]``
(6-bit ABPS code, rows sum to 1) and performance means ``mu[n_types, n_policies]``.

- ``code_histograms``: per-(policy, type) histograms from rollout codes (no smoothing), every step alike;
- ``task_code_histograms``: the original's definition of the observation model: per cell the mean over its
  tasks of each task's normalised histogram of its recorded steps (all but the first ``recorded_from``).
  The original's trainer (``BPR_training_set_creation.py`` of cangorur/human_robot_collaboration) adds
  1 / (the task's number of observations) per recorded observation and divides by the 50 tasks of a cell,
  and its recorder saw no observation for a task's first human action (taken in TaskHuman). Rebuilt from
  the published per-step logs of that experiment (``results/exp4_training/exp4_parts/*/raw_data.csv``,
  112 cells with all 50 tasks), the task-weighted histograms reproduce ``observation_model`` to a mean TV
  distance of 0.002, the step-weighted ones only to 0.18; experts' short tasks (1-2 recorded steps) are
  why the original shows "detected + grasped" in about 0.7 of its histogram but in 0.4-0.5 of its steps;
- ``tv_distance``: total-variation distance 0.5 * sum |p - q| over the last axis (in [0, 1]);
- ``cell_split``: the fit / held-out halves of the (policy, type) cells (a checkerboard, so every
  policy and every type has cells in both halves);
- ``type_separation``: mean over policies of the mean pairwise TV distance between types;
- ``best_policies``, ``spearman``, ``base_vs_random``: the ranking targets;
- ``simulation_fidelity``: all of them against a ``Reference``, as one dict;
- ``sampling_floor``: the TV that sampling alone puts between a cell and a reference of 50 tasks per cell
  (split halves of a cell's tasks, scaled as 1/sqrt(n)): about 0.06 for the original's own logs and for ours, the
  distance a perfect model would score against the ``.mat``.

Numpy in, numpy/float out (host-side reporting); the calibration's differentiable loss is in
``fabric_jax.fidelity.calibration``.
"""

from __future__ import annotations

import numpy as np
import scipy.stats

__all__ = ["code_histograms", "task_code_histograms", "tv_distance", "cell_split", "type_separation",
           "best_policies", "spearman", "base_vs_random", "simulation_fidelity", "code_rates", "TARGETS_SIMULATION",
           "sampling_floor", "REFERENCE_TASKS_PER_CELL"]

# issue 14's simulation-study targets: (metric key, comparison, threshold)
TARGETS_SIMULATION = (
    ("tv_heldout", "<=", 0.10),
    ("spearman", ">=", 0.8),
    ("reactive_best_types", "<=", 1),
    ("base_minus_random", ">=", 0.0),
    ("type_separation", ">=", 0.3),
)


def code_histograms(codes, mask=None, n_codes: int = 64) -> np.ndarray:
    """Normalised histograms of integer codes: codes [P, T, N] (mask same shape) -> [P, T, n_codes].

    A cell with no valid step is refused (its histogram would be undefined).
    """
    c = np.asarray(codes)
    if c.ndim != 3:
        raise ValueError(f"code_histograms: codes must be [n_policies, n_types, n_steps], got shape {c.shape}")
    m = np.ones(c.shape, bool) if mask is None else np.asarray(mask, bool)
    if m.shape != c.shape:
        raise ValueError(f"code_histograms: mask shape {m.shape} != codes shape {c.shape}")
    bad = np.argwhere(m & ((c < 0) | (c >= n_codes)))
    if bad.size:
        i = tuple(int(x) for x in bad[0])
        raise ValueError(f"code_histograms: codes{i} = {int(c[i])} outside [0, {n_codes})")
    n_p, n_t, _ = c.shape
    out = np.zeros((n_p, n_t, n_codes))
    pi, ti, _ = np.nonzero(m)
    np.add.at(out, (pi, ti, c[m]), 1.0)
    tot = out.sum(-1, keepdims=True)
    if np.any(tot == 0):
        p, t = (int(x) for x in np.argwhere(tot[..., 0] == 0)[0])
        raise ValueError(f"code_histograms: no valid step for (policy={p}, type={t})")
    return out / tot


def task_code_histograms(codes, mask=None, recorded_from: int = 1, n_codes: int = 64) -> np.ndarray:
    """The original's observation model from rollout codes: codes [P, T, K, N] (K tasks of N steps; mask the
    valid steps) -> [P, T, n_codes], per cell the mean over its tasks of each task's normalised histogram of
    its steps from index ``recorded_from`` on (tasks with no such step are left out).

    A cell without a recorded step is refused.
    """
    c = np.asarray(codes)
    if c.ndim != 4:
        raise ValueError(f"task_code_histograms: codes must be [n_policies, n_types, n_tasks, n_steps], "
                         f"got shape {c.shape}")
    m = np.ones(c.shape, bool) if mask is None else np.asarray(mask, bool)
    if m.shape != c.shape:
        raise ValueError(f"task_code_histograms: mask shape {m.shape} != codes shape {c.shape}")
    if recorded_from < 0:
        raise ValueError(f"task_code_histograms: recorded_from must be >= 0, got {recorded_from}")
    m = m & (np.arange(c.shape[-1]) >= recorded_from)
    bad = np.argwhere(m & ((c < 0) | (c >= n_codes)))
    if bad.size:
        i = tuple(int(x) for x in bad[0])
        raise ValueError(f"task_code_histograms: codes{i} = {int(c[i])} outside [0, {n_codes})")
    n_p, n_t, n_k, _ = c.shape
    per = np.zeros((n_p, n_t, n_k, n_codes))
    pi, ti, ki, _ = np.nonzero(m)
    np.add.at(per, (pi, ti, ki, c[m]), 1.0)
    tot = per.sum(-1, keepdims=True)
    per = np.where(tot > 0, per / np.where(tot > 0, tot, 1.0), 0.0)
    n_rec = (tot[..., 0] > 0).sum(-1)
    if np.any(n_rec == 0):
        p, t = (int(x) for x in np.argwhere(n_rec == 0)[0])
        raise ValueError(f"task_code_histograms: no recorded step for (policy={p}, type={t})")
    return per.sum(2) / n_rec[..., None]


def tv_distance(p, q) -> np.ndarray:
    """0.5 * sum_k |p_k - q_k| over the last axis (broadcasting)."""
    p, q = np.asarray(p, np.float64), np.asarray(q, np.float64)
    if p.shape[-1] != q.shape[-1]:
        raise ValueError(f"tv_distance: {p.shape[-1]} vs {q.shape[-1]} codes")
    return 0.5 * np.abs(p - q).sum(-1)


#: Tasks behind each cell of the original's observation model (its trainer divides by the 50 tasks of a cell).
REFERENCE_TASKS_PER_CELL = 50


def sampling_floor(unit_hist, unit_tasks, cell, mask=None, n_ref: int = REFERENCE_TASKS_PER_CELL,
                   repeats: int = 20, seed: int = 0) -> dict:
    """The TV distance sampling alone puts between a cell's histogram and a reference of ``n_ref`` tasks.

    unit_hist: (U, n_codes) per unit (a task, or a pair of n tasks) the *sum* of its tasks' normalised
    histograms; unit_tasks: (U,) tasks per unit (> 0); cell: (U,) int cell id; mask: bool per cell id (True =
    use it; default all). Each cell's units are split at random into two halves (``repeats`` times); the TV
    between the halves' means, with n_a and n_b tasks, is scaled to one sample of ``n_ref`` against its own
    distribution by sqrt(1/n_ref) / sqrt(1/n_a + 1/n_b) (the sampling error of a mean shrinks as 1/sqrt(n)).
    Returns dict(floor: the mean scaled TV over the cells, split_half: the mean unscaled one, tasks_per_cell,
    cells). A perfect model scores about ``floor`` against a reference of ``n_ref`` tasks per cell.
    """
    h = np.asarray(unit_hist, np.float64)
    n = np.asarray(unit_tasks, np.float64)
    c = np.asarray(cell)
    if h.ndim != 2 or n.shape != h.shape[:1] or c.shape != h.shape[:1]:
        raise ValueError(f"sampling_floor: unit_hist {h.shape}, unit_tasks {n.shape}, cell {c.shape} do not agree")
    if np.any(n <= 0) or not np.all(np.isfinite(h)):
        i = int(np.argmax((n <= 0) | ~np.isfinite(h).all(-1)))
        raise ValueError(f"sampling_floor: unit {i} has {n[i]} tasks / a non-finite histogram")
    if n_ref < 1:
        raise ValueError(f"sampling_floor: n_ref {n_ref} (expected >= 1)")
    rng = np.random.default_rng(seed)
    floors, halves, sizes = [], [], []
    for k in np.unique(c):
        if mask is not None and not np.asarray(mask).ravel()[k]:
            continue
        idx = np.flatnonzero(c == k)
        if len(idx) < 2:
            continue
        sizes.append(n[idx].sum())
        for _ in range(repeats):
            perm = rng.permutation(idx)
            a, b = perm[: len(idx) // 2], perm[len(idx) // 2:]
            na, nb = n[a].sum(), n[b].sum()
            d = 0.5 * np.abs(h[a].sum(0) / na - h[b].sum(0) / nb).sum()
            halves.append(d)
            floors.append(d * np.sqrt(1.0 / n_ref) / np.sqrt(1.0 / na + 1.0 / nb))
    if not floors:
        raise ValueError("sampling_floor: no cell with two units or more")
    return dict(floor=float(np.mean(floors)), split_half=float(np.mean(halves)),
                tasks_per_cell=float(np.mean(sizes)), cells=len(sizes), n_ref=int(n_ref))


def cell_split(n_policies: int, n_types: int) -> np.ndarray:
    """Bool [n_policies, n_types]: True = a fit cell, False = held out ((p + t) even fits)."""
    if n_policies < 1 or n_types < 1:
        raise ValueError(f"cell_split: need >= 1 policy and type, got {n_policies} x {n_types}")
    return (np.add.outer(np.arange(n_policies), np.arange(n_types)) % 2) == 0


def type_separation(hist) -> float:
    """Mean over policies of the mean TV distance between the histograms of every pair of types.

    hist: [P, T, n_codes]. 0 = types indistinguishable by their codes; 1 = disjoint supports.
    """
    h = np.asarray(hist, np.float64)
    if h.ndim != 3 or h.shape[1] < 2:
        raise ValueError(f"type_separation: need [n_policies, n_types >= 2, n_codes], got shape {h.shape}")
    d = tv_distance(h[:, :, None, :], h[:, None, :, :])  # [P, T, T]
    iu = np.triu_indices(h.shape[1], 1)
    return float(d[:, iu[0], iu[1]].mean())


def best_policies(mu) -> np.ndarray:
    """argmax over policies of mu [n_types, n_policies] -> (n_types,) int."""
    return np.asarray(mu).argmax(-1)


def spearman(a, b) -> float:
    """Spearman rank correlation of two equally shaped arrays (flattened)."""
    a, b = np.asarray(a, np.float64).ravel(), np.asarray(b, np.float64).ravel()
    if a.shape != b.shape:
        raise ValueError(f"spearman: {a.shape} vs {b.shape}")
    if np.ptp(a) == 0 or np.ptp(b) == 0:
        return 0.0  # constant input: no ranking (scipy would give NaN)
    return float(scipy.stats.spearmanr(a, b).statistic)


def base_vs_random(mu, base: int = 0) -> tuple[float, float]:
    """(mean over types of the base policy's mu, mean of uniformly random selection = mean of mu)."""
    m = np.asarray(mu, np.float64)
    return float(m[:, base].mean()), float(m.mean())


def code_rates(hist, bit: int) -> np.ndarray:
    """Probability that ABPS bit ``bit`` is set, per (policy, type): hist [P, T, 64] -> [P, T]."""
    codes = np.arange(np.shape(hist)[-1])
    return (np.asarray(hist) * ((codes >> bit) & 1)).sum(-1)


def _met(value, op, thr) -> bool:
    return bool(value <= thr) if op == "<=" else bool(value >= thr)


def simulation_fidelity(hist, mu, reference, policy_names=None, type_names=None, fit_mask=None,
                        clean_mask=None) -> dict:
    """Every simulation-study metric of ours (hist [P, T, 64], mu [T, P]) against ``reference``.

    Cells are matched by name when ``policy_names`` / ``type_names`` are given (else by order).
    Returns a dict: scalar metrics (``tv_heldout``, ``tv_fit``, ``tv_all``, ``spearman``,
    ``reactive_best_types`` (ours), ``base_minus_random`` (ours), ``type_separation`` (ours),
    the same for the reference under ``ref_*``), per-type lists (``per_type``) and ``targets``
    ({metric: {value, op, threshold, met}}). With ``clean_mask`` ([P, T] bool, True = the reference cell holds no
    defective task, ``reference.ReferenceDefects.clean_mask``) also ``tv_heldout_clean`` / ``tv_fit_clean`` (the
    same means over those cells only), ``spearman_clean`` and ``defective_cells``; the targets stay on every cell.
    """
    h = np.asarray(hist, np.float64)
    m = np.asarray(mu, np.float64)
    n_p, n_t = h.shape[:2]
    if m.shape != (n_t, n_p):
        raise ValueError(f"simulation_fidelity: mu has shape {m.shape}, histograms give ({n_t}, {n_p})")
    pidx = ([reference.policy_index(n) for n in policy_names] if policy_names is not None
            else list(range(n_p)))
    tidx = ([reference.type_index(n) for n in type_names] if type_names is not None else list(range(n_t)))
    if len(pidx) != n_p or len(tidx) != n_t or n_p > reference.n_policies or n_t > reference.n_types:
        raise ValueError(f"simulation_fidelity: {n_p} policies x {n_t} types do not match the reference "
                         f"({reference.n_policies} x {reference.n_types}); pass the names")
    rh = reference.histograms[np.ix_(pidx, tidx)]
    rmu = reference.mu[np.ix_(tidx, pidx)]
    fit = cell_split(n_p, n_t) if fit_mask is None else np.asarray(fit_mask, bool)
    tv = tv_distance(h, rh)
    pnames = list(policy_names) if policy_names is not None else [reference.policy_names[i] for i in pidx]
    tnames = list(type_names) if type_names is not None else [reference.type_names[i] for i in tidx]
    react = [i for i, n in enumerate(pnames) if n == "reactive"]
    base = pnames.index("base") if "base" in pnames else 0
    best, rbest = best_policies(m), best_policies(rmu)
    b, r = base_vs_random(m, base)
    rb, rr = base_vs_random(rmu, base)
    out = dict(
        tv_heldout=float(tv[~fit].mean()) if (~fit).any() else float("nan"),
        tv_fit=float(tv[fit].mean()), tv_all=float(tv.mean()),
        spearman=spearman(m, rmu),
        reactive_best_types=int(sum(int(x) in react for x in best)),
        ref_reactive_best_types=int(sum(int(x) in react for x in rbest)),
        base_mean=b, random_mean=r, base_minus_random=b - r,
        ref_base_mean=rb, ref_random_mean=rr, ref_base_minus_random=rb - rr,
        type_separation=type_separation(h) if n_t > 1 else float("nan"),
        ref_type_separation=type_separation(rh) if n_t > 1 else float("nan"),
        best_policy_agreement=float(np.mean(best == rbest)),
        per_type=[dict(type=tnames[j], tv_mean=float(tv[:, j].mean()),
                       tv_heldout=float(tv[~fit[:, j], j].mean()) if (~fit[:, j]).any() else float("nan"),
                       best_policy=pnames[int(best[j])], ref_best_policy=pnames[int(rbest[j])],
                       mu=m[j].tolist(), ref_mu=rmu[j].tolist(),
                       mean_mu=float(m[j].mean()), ref_mean_mu=float(rmu[j].mean()))
                  for j in range(n_t)],
        tv_cells=tv.tolist(), fit_mask=fit.tolist(), policy_names=pnames, type_names=tnames,
    )
    if clean_mask is not None:
        ok = np.asarray(clean_mask, bool)
        if ok.shape != fit.shape:
            raise ValueError(f"simulation_fidelity: clean_mask has shape {ok.shape}, expected {fit.shape}")
        out.update(tv_heldout_clean=float(tv[~fit & ok].mean()) if (~fit & ok).any() else float("nan"),
                   tv_fit_clean=float(tv[fit & ok].mean()) if (fit & ok).any() else float("nan"),
                   spearman_clean=spearman(m[ok.T], rmu[ok.T]),
                   defective_cells=[[pnames[i], tnames[j], "fit" if fit[i, j] else "held-out"]
                                    for i, j in np.argwhere(~ok)])
    out["targets"] = {k: dict(value=out[k], op=op, threshold=thr, met=_met(out[k], op, thr))
                      for k, op, thr in TARGETS_SIMULATION}
    return out
