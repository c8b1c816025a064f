"""The short-term comparison of the user study with paired tests: proactive A-POMDP vs reactive vs the human alone.

``short_term_rollouts(key, proactive, reactive, types, scenario, n_seeds)`` runs every (type, seed) under the
three controllers with common random numbers: the pair (type, seed) gets the same simulation key under each
controller, so the controllers differ only by their actions. One row per (controller, type, seed, task) with
the task metrics and the robot's take-overs (placements by the robot and how many landed in the right tray).

``paired_tests(table, a, b)`` compares two controllers on the units (type, seed) (each unit's mean over its
tasks): the means, their ratio, a Wilcoxon signed-rank test and a paired t-test (two-sided p), and effect sizes
(Cohen's d_z = mean difference / sd of the differences; the matched-pairs rank-biserial correlation).

``user_study_targets(table)`` marks issue 14's user-study targets met or not, each with its value.
"""

from __future__ import annotations

import dataclasses
import math

import jax.numpy as jnp
import numpy as np
import pandas as pd
import scipy.stats

from fabric_jax.models.pomdp import stack
from fabric_jax.sim import controllers as ctl
from fabric_jax.sim.rollout import Scenario, n_humans, rollout_pairs

__all__ = ["CONTROLLERS", "METRICS", "short_term_rollouts", "stack_controllers", "unit_means", "paired_tests",
           "user_study_targets", "TARGETS_USER_STUDY"]

CONTROLLERS = ("proactive", "reactive", "alone")
METRICS = ("task_success", "success_rate", "human_success_rate", "human_contribution", "efficiency", "warnings",
           "utility", "duration", "robot_placements", "robot_placements_ok")

# (name, description) of issue 14's user-study targets, evaluated by ``user_study_targets``
TARGETS_USER_STUDY = (
    ("task_success_proactive_ge_reactive", "proactive task success >= reactive"),
    ("contribution_proactive_gt_reactive", "human contribution proactive > reactive (paired p < 0.05)"),
    ("efficiency_proactive_gt_reactive", "efficiency proactive > reactive (paired p < 0.05)"),
    ("warnings_reactive_ge_2.5x_proactive", "warnings reactive >= 2.5 x proactive"),
    ("reward_proactive_ge_2x_reactive", "reward proactive >= 2 x reactive (and > 0); value: proactive - 2 x reactive"),
    ("task_success_robots_ge_1.3x_alone", "both robots' task success >= 1.3 x the human alone's"),
    ("takeovers_ge_95pct_ok", "robot take-overs >= 95 % successful (both robots)"),
)


def stack_controllers(proactive: ctl.RobotPolicy, reactive: ctl.RobotPolicy | None = None) -> ctl.RobotPolicy:
    """The three controllers (proactive, reactive, alone) stacked on a leading axis of 3.

    proactive: one A-POMDP ``RobotPolicy``; reactive: the reactive baseline (default: the reactive controller
    with the proactive entry's model and time limit); "alone" is the no-robot controller.
    """
    if int(np.asarray(proactive.kind)) != ctl.APOMDP:
        raise ValueError(f"stack_controllers: the proactive controller must be an A-POMDP (kind {ctl.APOMDP}), "
                         f"got kind {int(np.asarray(proactive.kind))}")
    mk = lambda kind: dataclasses.replace(proactive, kind=jnp.int32(kind))  # noqa: E731
    react = mk(ctl.REACTIVE) if reactive is None else reactive
    if int(np.asarray(react.kind)) != ctl.REACTIVE:
        raise ValueError(f"stack_controllers: the reactive controller has kind {int(np.asarray(react.kind))}, "
                         f"expected {ctl.REACTIVE}")
    return stack([proactive, react, mk(ctl.NONE)], host=True)


def short_term_rollouts(key, proactive: ctl.RobotPolicy, reactive: ctl.RobotPolicy | None, types, scenario: Scenario,
                        n_seeds: int = 4, type_names=None, env_params=None) -> pd.DataFrame:
    """Every (controller, type, seed) for ``scenario.n_tasks`` tasks, common random numbers across controllers.

    types: traits (n, 4) or a stacked ``TableType``. Returns one row per (controller, type, seed, task): columns
    controller, type_id, type, seed, task and ``METRICS`` (robot_placements / robot_placements_ok: cubes the
    robot placed in the task / of them in the right tray). env_params: the world (``EnvParams``; default the
    scenario's defaults).
    """
    if not isinstance(n_seeds, (int, np.integer)) or isinstance(n_seeds, bool) or n_seeds < 1:
        raise ValueError(f"short_term_rollouts: n_seeds must be a positive integer, got {n_seeds!r}")
    rps = stack_controllers(proactive, reactive)
    n_t = n_humans(types)
    names = tuple(type_names) if type_names is not None else tuple(str(i) for i in range(n_t))
    if len(names) != n_t:
        raise ValueError(f"short_term_rollouts: {len(names)} type names for {n_t} types")
    t, s = (x.ravel().astype(np.int32) for x in np.meshgrid(np.arange(n_t), np.arange(n_seeds), indexing="ij"))
    sc = dataclasses.replace(scenario, log_steps=True)
    n = sc.n_tasks
    frames = []
    for c, name in enumerate(CONTROLLERS):
        # the same key for every controller: pair i = (type t[i], seed s[i]) sees the same random numbers
        steps, tl = rollout_pairs(key, rps, types, np.full_like(t, c), t, sc, env_params=env_params)
        pb = np.asarray(steps.placed_by)
        ok = np.asarray(steps.placed_ok)
        f = lambda x, dt=np.float64: np.asarray(x).reshape(-1).astype(dt)  # noqa: E731
        frames.append(pd.DataFrame(dict(
            controller=name, type_id=np.repeat(t, n).astype(np.int64), type=np.asarray(names, object)[np.repeat(t, n)],
            seed=np.repeat(s, n).astype(np.int64), task=np.tile(np.arange(n), len(t)),
            task_success=f(tl.task_success), success_rate=f(tl.success_rate),
            human_success_rate=f(tl.human_success_rate), human_contribution=f(tl.human_contribution),
            efficiency=f(tl.efficiency), warnings=f(tl.warnings), utility=f(tl.utility), duration=f(tl.duration),
            robot_placements=f((pb == 2).sum(-1)), robot_placements_ok=f(((pb == 2) & ok).sum(-1)))))
    return pd.concat(frames, ignore_index=True)


def unit_means(table: pd.DataFrame, metrics=METRICS) -> pd.DataFrame:
    """Mean over tasks per (controller, type_id, seed): the units of the paired tests."""
    missing = [c for c in ("controller", "type_id", "seed", *metrics) if c not in table.columns]
    if missing:
        raise ValueError(f"unit_means: the table lacks columns {missing}")
    return table.groupby(["controller", "type_id", "seed"], as_index=False)[list(metrics)].mean()


def _paired(x, y) -> dict:
    d = x - y
    n = int(d.size)
    out = dict(n_pairs=n, mean_diff=float(d.mean()) if n else float("nan"))
    if n < 2 or np.allclose(d, 0.0):
        out.update(wilcoxon_p=1.0, ttest_p=1.0, cohen_dz=0.0, rank_biserial=0.0)
        return out
    sd = float(d.std(ddof=1))
    if sd <= 1e-9 * max(1.0, abs(float(d.mean()))):  # a constant shift: no variance to test against
        out["cohen_dz"] = float(math.copysign(math.inf, d.mean()))
        out["ttest_p"] = 0.0
    else:
        out["cohen_dz"] = float(d.mean() / sd)
        out["ttest_p"] = float(scipy.stats.ttest_rel(x, y).pvalue)
    nz = d[d != 0]
    r = scipy.stats.rankdata(np.abs(nz))
    w_plus, w_minus = float(r[nz > 0].sum()), float(r[nz < 0].sum())
    out["rank_biserial"] = (w_plus - w_minus) / (w_plus + w_minus)
    out["wilcoxon_p"] = float(scipy.stats.wilcoxon(x, y, zero_method="wilcox").pvalue)
    return out


def paired_tests(table: pd.DataFrame, a: str = "proactive", b: str = "reactive", metrics=METRICS) -> pd.DataFrame:
    """Paired comparison of controllers ``a`` and ``b`` per metric on the (type, seed) units.

    Returns one row per metric: mean_a, mean_b, ratio (mean_a / mean_b, inf/nan where mean_b is 0), mean_diff,
    n_pairs, wilcoxon_p, ttest_p (two-sided), cohen_dz, rank_biserial (positive = a larger).
    """
    u = unit_means(table, metrics)
    for c in (a, b):
        if c not in set(u.controller):
            raise ValueError(f"paired_tests: no rows for controller {c!r} (have {sorted(set(u.controller))})")
    ua = u[u.controller == a].set_index(["type_id", "seed"]).sort_index()
    ub = u[u.controller == b].set_index(["type_id", "seed"]).sort_index()
    common = ua.index.intersection(ub.index)
    if len(common) == 0:
        raise ValueError(f"paired_tests: controllers {a!r} and {b!r} share no (type, seed) unit")
    rows = []
    for m in metrics:
        x, y = ua.loc[common, m].to_numpy(float), ub.loc[common, m].to_numpy(float)
        ma, mb = float(x.mean()), float(y.mean())
        ratio = ma / mb if mb != 0 else (math.inf if ma > 0 else (-math.inf if ma < 0 else math.nan))
        rows.append(dict(metric=m, a=a, b=b, mean_a=ma, mean_b=mb, ratio=ratio, **_paired(x, y)))
    return pd.DataFrame(rows)


def user_study_targets(table: pd.DataFrame, alpha: float = 0.05) -> dict:
    """Issue 14's user-study targets on a ``short_term_rollouts`` table: {name: {value, met, detail}}."""
    pr = paired_tests(table, "proactive", "reactive")
    pa = paired_tests(table, "proactive", "alone", metrics=("task_success",))
    ra = paired_tests(table, "reactive", "alone", metrics=("task_success",))
    row = pr.set_index("metric")
    out = {}

    def put(name, value, met, **detail):
        out[name] = dict(value=value, met=bool(met), **detail)

    ts = row.loc["task_success"]
    put("task_success_proactive_ge_reactive", ts.mean_a - ts.mean_b, ts.mean_a >= ts.mean_b,
        proactive=ts.mean_a, reactive=ts.mean_b, wilcoxon_p=ts.wilcoxon_p)
    for m, name in (("human_contribution", "contribution_proactive_gt_reactive"),
                    ("efficiency", "efficiency_proactive_gt_reactive")):
        r = row.loc[m]
        put(name, r.mean_a - r.mean_b, (r.mean_a > r.mean_b) and (r.wilcoxon_p < alpha), proactive=r.mean_a,
            reactive=r.mean_b, wilcoxon_p=r.wilcoxon_p, ttest_p=r.ttest_p, cohen_dz=r.cohen_dz,
            rank_biserial=r.rank_biserial)
    w = row.loc["warnings"]
    wr = w.mean_b / w.mean_a if w.mean_a > 0 else (math.inf if w.mean_b > 0 else math.nan)
    put("warnings_reactive_ge_2.5x_proactive", wr, (w.mean_b >= 2.5 * w.mean_a) and w.mean_b > 0,
        proactive=w.mean_a, reactive=w.mean_b, wilcoxon_p=w.wilcoxon_p)
    u = row.loc["utility"]
    # value: the margin proactive - 2 x reactive (a ratio means nothing once the reactive reward is negative)
    put("reward_proactive_ge_2x_reactive", u.mean_a - 2 * u.mean_b, (u.mean_a >= 2 * u.mean_b) and u.mean_a > 0,
        proactive=u.mean_a, reactive=u.mean_b, ratio=u.ratio, wilcoxon_p=u.wilcoxon_p)
    alone = float(pa.mean_b.iloc[0])
    rp, rr = (float(pa.mean_a.iloc[0]) / alone, float(ra.mean_a.iloc[0]) / alone) if alone > 0 else (math.inf,) * 2
    put("task_success_robots_ge_1.3x_alone", min(rp, rr), min(rp, rr) >= 1.3, proactive_ratio=rp, reactive_ratio=rr,
        alone=alone, proactive_p=float(pa.wilcoxon_p.iloc[0]), reactive_p=float(ra.wilcoxon_p.iloc[0]))
    robots = table[table.controller.isin(["proactive", "reactive"])]
    n_take, n_ok = float(robots.robot_placements.sum()), float(robots.robot_placements_ok.sum())
    per = {c: (float(g.robot_placements_ok.sum()) / max(float(g.robot_placements.sum()), 1.0))
           for c, g in robots.groupby("controller")}
    frac = n_ok / n_take if n_take > 0 else math.nan
    put("takeovers_ge_95pct_ok", frac, n_take > 0 and frac >= 0.95, n_takeovers=n_take,
        proactive=per.get("proactive", math.nan), reactive=per.get("reactive", math.nan))
    return out
