"""Figures of a run, one function per figure: DataFrames in, a matplotlib ``Figure`` out.

Every number drawn comes from the run's tables (``fabric_jax.analysis.rundir``). Figures
are built with the object-oriented API (``matplotlib.figure.Figure`` on an Agg canvas), so
nothing here touches pyplot's global state; notebooks display them with ``display(fig)``.
matplotlib and scipy are imported inside the functions (``import fabric_jax`` stays light).

- ``regret_curves(evaluation)``: moving-average regret and utility over tasks per method,
  ±1 s.d. bands over seeds, type switches as vertical lines, policy-change rates as points;
  one column per scenario.
- ``long_term(evaluation)``: success rate, human contribution, efficiency, warnings over tasks.
- ``library_heatmap(tasks)``: mean utility per (policy, type) of the ABPS training grid.
- ``library_pruning(report)``: mean utility per candidate, pruned / merged / kept / medoid, clusters.
- ``likelihood_matrix(likelihood)``: mean log-likelihood of each true type's sequences per model type.
- ``behaviour(behaviour)``: per-type statistics of the humans working alone.
- ``short_term(short_term)``: proactive vs reactive vs alone box plots with a one-way ANOVA
  per metric; returns ``(Figure, anova DataFrame)``.
- ``regret_summary(evaluation)``, ``anova_table(short_term)``: the tables behind them.
- ``fidelity(targets, per_type, short_term)``: ours vs the original (issue 14's targets; the fidelity stage).
- ``all_figures(run)``: every figure of a ``RunTables``, by name.
"""

from __future__ import annotations

import warnings
from typing import Sequence

import numpy as np
import pandas as pd

__all__ = ["regret_curves", "long_term", "library_heatmap", "library_pruning", "likelihood_matrix",
           "behaviour", "short_term", "regret_summary", "anova_table", "all_figures", "moving_average",
           "default_window", "SHORT_TERM_METRICS", "LONG_TERM_METRICS", "CONTROLLERS", "fidelity"]

SCENARIO_ORDER = ("known", "unknown", "drift")
CONTROLLERS = ("proactive", "reactive", "alone")
LONG_TERM_METRICS = (("success_rate", "success rate"), ("human_contribution", "human contribution"),
                     ("efficiency", "task efficiency"), ("warnings", "warnings per task"))
SHORT_TERM_METRICS = (("task_success", "task success"), ("human_success_rate", "human success rate"),
                      ("human_contribution", "human contribution"), ("efficiency", "task efficiency"),
                      ("warnings", "warnings per task"), ("utility", "reward (discounted utility)"))


# --------------------------------------------------------------------------- helpers

def _figure(nrows: int, ncols: int, width: float, height: float, **kw):
    """A Figure on an Agg canvas and its (nrows, ncols) axes array."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width, height), layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(nrows, ncols, squeeze=False, **kw)
    return fig, axes


def _need(df: pd.DataFrame, cols: Sequence[str], what: str) -> None:
    if df is None:
        raise ValueError(f"{what}: no table given")
    lacking = [c for c in cols if c not in df.columns]
    if lacking:
        raise ValueError(f"{what}: table lacks columns {lacking} (has {list(df.columns)})")
    if df.empty:
        raise ValueError(f"{what}: table has no rows")


def _ordered(values, preferred=()) -> list:
    """Unique values: those in ``preferred`` first (in that order), then the rest by first appearance."""
    seen = list(dict.fromkeys(values))
    return [v for v in preferred if v in seen] + [v for v in seen if v not in preferred]


def _colours(names) -> dict:
    import matplotlib

    cmap = matplotlib.colormaps["tab10" if len(names) <= 10 else "tab20"]
    return {n: cmap(i % cmap.N) for i, n in enumerate(names)}


def short_type_name(name: str) -> str:
    """``"expert/stamina-high/attentive/collaborative"`` -> ``"e/sh/a/c"`` (initials per trait)."""
    if "/" not in name:
        return name
    return "/".join("".join(w[0] for w in part.split("-") if w) for part in name.split("/"))


def default_window(n_tasks: int) -> int:
    """Moving-average window for a sequence of ``n_tasks`` tasks: about a fifth of it, 2 to 10."""
    return int(min(10, max(2, n_tasks // 5)))


def moving_average(df: pd.DataFrame, value: str, window: int, by=("scenario", "method", "seed")) -> pd.Series:
    """Trailing moving average of ``value`` over ``task`` within each group (first tasks: what exists)."""
    d = df.sort_values(list(by) + ["task"])
    ma = d.groupby(list(by), sort=False)[value].transform(lambda s: s.astype(float).rolling(window, min_periods=1).mean())
    return ma.reindex(df.index)


def _band(df: pd.DataFrame, value: str, by=("task",)) -> pd.DataFrame:
    """Mean and s.d. over seeds of per-seed values, per task."""
    g = df.groupby(list(by))[value]
    out = pd.DataFrame({"mean": g.mean(), "sd": g.std(ddof=0), "n": g.size()})
    return out.reset_index()


def _mark_switches(ax, ev: pd.DataFrame, label: bool) -> None:
    """Vertical lines at the tasks where the human changed (in any seed; opacity = fraction of seeds)."""
    if "switch" not in ev.columns:
        return
    frac = ev.groupby("task")["switch"].mean()
    frac = frac[frac.index > frac.index.min()]  # the first human's arrival is not a switch
    first = True
    for task, f in frac[frac > 0].items():
        ax.axvline(task - 0.5, color="0.3", ls="--", lw=0.9, alpha=float(0.3 + 0.7 * f),
                   label="type switch" if (label and first) else None)
        first = False


# --------------------------------------------------------------------------- long-term (ABPS)

def _curves(evaluation: pd.DataFrame, metrics, window: int | None, title: str, change_points: bool):
    _need(evaluation, ["scenario", "method", "seed", "task"] + [m for m, _ in metrics], title)
    ev = evaluation.copy()
    scenarios = _ordered(ev.scenario, SCENARIO_ORDER)
    methods = _ordered(ev.method)
    col = _colours(methods)
    mk = dict(zip(methods, "osD^vP*Xh<>p"))
    mk = {m: mk.get(m, "o") for m in methods}
    n_tasks = int(ev.task.max()) + 1
    w = default_window(n_tasks) if window is None else int(window)
    if w < 1:
        raise ValueError(f"{title}: window must be >= 1, got {w}")
    n_seeds = int(ev.groupby(["scenario", "method"]).seed.nunique().max())
    fig, axes = _figure(len(metrics), len(scenarios), 4.2 * len(scenarios) + 1.5, 2.6 * len(metrics) + 0.8,
                        sharex=True)
    for j, sc in enumerate(scenarios):
        es = ev[ev.scenario == sc]
        for i, (m, label) in enumerate(metrics):
            ax = axes[i, j]
            es_m = es.assign(_ma=moving_average(es, m, w))
            for meth in methods:
                d = es_m[es_m.method == meth]
                if d.empty:
                    continue
                b = _band(d, "_ma")
                ax.plot(b.task, b["mean"], color=col[meth], lw=1.5, label=meth, marker=mk[meth], ms=4,
                        markevery=max(1, n_tasks // 12))
                ax.fill_between(b.task, b["mean"] - b.sd, b["mean"] + b.sd, color=col[meth], alpha=0.12, lw=0)
            _mark_switches(ax, es, label=(i == 0 and j == 0))
            if i == 0:
                ax.set_title(f"scenario: {sc}")
            ax.set_ylabel(f"{label}\n(moving avg., w={w})")
            if i == len(metrics) - 1:
                ax.set_xlabel("task")
            ax.grid(alpha=0.3)
            if change_points and i == 0 and "policy_changed" in es.columns:
                ax2 = ax.twinx()
                rate = es.groupby(["method", "task"])["policy_changed"].mean().reset_index()
                offs = np.linspace(-0.25, 0.25, len(methods)) if len(methods) > 1 else [0.0]
                for off, meth in zip(offs, methods):  # offset per method so coinciding rates stay visible
                    r = rate[rate.method == meth]
                    ax2.scatter(r.task + off, r.policy_changed, color=col[meth], s=12, marker="o", alpha=0.85,
                                edgecolors="none")
                ax2.set_ylim(-0.05, 1.05)
                ax2.set_ylabel("policy-change rate (points)")
    handles, labels = axes[0, 0].get_legend_handles_labels()
    if change_points:
        from matplotlib.lines import Line2D

        handles.append(Line2D([], [], ls="", marker="o", color="0.4", ms=4))
        labels.append("policy-change rate (right axis)")
    fig.legend(handles, labels, loc="outside right upper", title=f"method (band: ±1 s.d., {n_seeds} seeds)",
               fontsize="small")
    fig.suptitle(title)
    return fig


def regret_curves(evaluation: pd.DataFrame, window: int | None = None):
    """Moving-average regret and utility over tasks per selection method, one column per scenario.

    evaluation: ``evaluate/evaluation.parquet``; window: moving-average length in tasks
    (default ``default_window(n_tasks)``). Regret = oracle utility − utility (direct rollouts).
    """
    _need(evaluation, ["regret", "utility", "policy_changed", "switch"], "regret_curves")
    return _curves(evaluation, (("regret", "regret"), ("utility", "utility")), window,
                   "ABPS: regret and utility over tasks", change_points=True)


def long_term(evaluation: pd.DataFrame, window: int | None = None):
    """Success rate, human contribution, task efficiency and warnings over tasks per method."""
    return _curves(evaluation, LONG_TERM_METRICS, window, "Long-term adaptation: team performance over tasks",
                   change_points=False)


def regret_summary(evaluation: pd.DataFrame) -> pd.DataFrame:
    """Per (scenario, method): mean regret and utility (mean over seeds of per-seed means, and their
    s.d.), cumulative regret per seed, policy-change rate, mean success rate."""
    _need(evaluation, ["scenario", "method", "seed", "task", "regret", "utility", "policy_changed",
                       "success_rate"], "regret_summary")
    per_seed = evaluation.groupby(["scenario", "method", "seed"], sort=False).agg(
        regret=("regret", "mean"), cum_regret=("regret", "sum"), utility=("utility", "mean"),
        change_rate=("policy_changed", "mean"), success_rate=("success_rate", "mean"))
    g = per_seed.groupby(level=["scenario", "method"], sort=False)
    out = pd.DataFrame({
        "mean_regret": g.regret.mean(), "sd_regret": g.regret.std(ddof=0),
        "cumulative_regret": g.cum_regret.mean(), "mean_utility": g.utility.mean(),
        "policy_change_rate": g.change_rate.mean(), "success_rate": g.success_rate.mean(),
        "n_seeds": g.size()}).reset_index()
    order = {s: i for i, s in enumerate(_ordered(out.scenario, SCENARIO_ORDER))}
    return out.sort_values(["scenario", "mean_regret"], key=lambda c: c.map(order) if c.name == "scenario" else c,
                           kind="stable").reset_index(drop=True)


# --------------------------------------------------------------------------- library

def library_heatmap(tasks: pd.DataFrame, value: str = "utility"):
    """Mean ``value`` per (policy, type) of the ABPS training grid (``abps_models/tasks.parquet``)."""
    _need(tasks, ["policy_id", "type_id", "policy", "type", value], "library_heatmap")
    g = tasks.groupby(["policy_id", "type_id"])[value].mean().unstack("type_id").sort_index().sort_index(axis=1)
    pol = tasks.drop_duplicates("policy_id").set_index("policy_id").policy.reindex(g.index)
    typ = tasks.drop_duplicates("type_id").set_index("type_id")["type"].reindex(g.columns)
    M = g.to_numpy(float)
    n_p, n_t = M.shape
    fig, axes = _figure(1, 1, max(5.0, 0.45 * n_t + 3.0), max(3.0, 0.35 * n_p + 2.2))
    ax = axes[0, 0]
    im = ax.imshow(M, aspect="auto", cmap="viridis")
    ax.set_xticks(range(n_t), [short_type_name(str(t)) for t in typ], rotation=90, fontsize="small")
    ax.set_yticks(range(n_p), [str(p) for p in pol], fontsize="small")
    best = np.nanargmax(np.where(np.isnan(M), -np.inf, M), axis=0)
    ax.scatter(np.arange(n_t), best, marker="*", s=60, color="white", edgecolors="black", lw=0.5,
               label="best policy for the type")
    ax.set_xlabel("human type (initials: expertise/stamina/attention/collaborativeness)")
    ax.set_ylabel("library policy")
    fig.colorbar(im, ax=ax, label=f"mean {value} per task")
    fig.legend(loc="outside lower left", fontsize="small", frameon=False)
    n_tasks = int(tasks.groupby(["policy_id", "type_id"]).size().max())
    ax.set_title(f"Library: mean {value} per (policy, type), {n_tasks} tasks per pair")
    return fig


def _status(report: pd.DataFrame) -> pd.Series:
    st = np.where(report.source.isin(["base", "reactive"]), "named (always kept)",
                  np.where(report.medoid, "kept (cluster medoid)",
                           np.where(report.pruned, "pruned (low utility)",
                                    np.where(report.cluster >= 0, "merged (near-duplicate)", "invalid"))))
    return pd.Series(st, index=report.index)


def library_pruning(report: pd.DataFrame):
    """Pruning and clustering of the candidates (``library/report.parquet``).

    Left: mean utility per candidate (sorted), coloured by outcome, cluster number on the bar.
    Right: mean utility against the solver's value bounds at b0, coloured by cluster, medoids starred.
    """
    _need(report, ["candidate", "name", "source", "mean_utility", "lower", "upper", "pruned", "cluster",
                   "medoid", "kept"], "library_pruning")
    r = report.assign(status=_status(report)).sort_values("mean_utility", ascending=False, kind="stable")
    statuses = ["named (always kept)", "kept (cluster medoid)", "merged (near-duplicate)", "pruned (low utility)",
                "invalid"]
    scol = dict(zip(statuses, ["tab:blue", "tab:green", "tab:olive", "tab:red", "0.6"]))
    n = len(r)
    fig, axes = _figure(1, 2, max(9.0, 0.22 * n + 6.0), 4.2, width_ratios=[max(1.0, n / 12), 1.0])
    ax = axes[0, 0]
    x = np.arange(n)
    for s in statuses:
        sel = (r.status == s).to_numpy()
        if sel.any():
            ax.bar(x[sel], r.mean_utility.to_numpy()[sel], color=scol[s], label=f"{s} ({int(sel.sum())})")
    if n <= 60:
        for xi, (c, u) in enumerate(zip(r.cluster, r.mean_utility)):
            if c >= 0:
                ax.annotate(str(int(c)), (xi, u), ha="center", va="bottom" if u >= 0 else "top", fontsize=6)
        ax.set_xticks(x, r.name, rotation=90, fontsize=6)
    else:
        ax.set_xticks([])
    ax.axhline(0, color="0.2", lw=0.6)
    ax.set_xlabel("candidate (sorted by mean utility; number = cluster)")
    ax.set_ylabel("mean utility vs. random humans")
    ax.legend(fontsize="small", title="outcome")
    ax.set_title(f"Library generation: {n} candidates, {int(r.kept.sum())} kept")
    ax = axes[0, 1]
    r = r[r.source != "reactive"]  # the reactive baseline has no solver bound of its own
    clusters = sorted(c for c in r.cluster.unique() if c >= 0)
    ccol = _colours(clusters)
    for c in clusters:
        d = r[r.cluster == c]
        ax.scatter(d.mean_utility, d.upper, color=ccol[c], s=22, label=f"cluster {int(c)}")
        m = d[d.medoid]
        ax.scatter(m.mean_utility, m.upper, color=ccol[c], s=160, marker="*", edgecolors="black", lw=0.6)
    other = r[r.cluster < 0]
    if len(other):
        ax.scatter(other.mean_utility, other.upper, color="0.6", s=18, marker="x", label="not clustered")
    if len(r[r.medoid]):
        ax.scatter([], [], color="white", s=160, marker="*", edgecolors="black", label="medoid (kept)")
    ax.set_xlabel("mean utility vs. random humans")
    ax.set_ylabel("solver upper bound at b0")
    ax.legend(fontsize="small")
    ax.grid(alpha=0.3)
    ax.set_title("Clusters of the survivors (A-POMDP entries)")
    return fig


# --------------------------------------------------------------------------- human models

def likelihood_matrix(likelihood: pd.DataFrame):
    """Mean log-likelihood per sequence of each true type's sequences under each model type."""
    _need(likelihood, ["true_type", "model_type", "loglik", "rank"], "likelihood_matrix")
    names = _ordered(likelihood.true_type)
    models = _ordered(likelihood.model_type, names)
    M = likelihood.pivot_table(index="true_type", columns="model_type", values="loglik", aggfunc="mean")
    M = M.reindex(index=names, columns=models)
    A = M.to_numpy(float)
    n_t, n_m = A.shape
    fig, axes = _figure(1, 1, max(5.0, 0.38 * n_m + 3.0), max(4.0, 0.32 * n_t + 2.5))
    ax = axes[0, 0]
    im = ax.imshow(A, aspect="auto", cmap="magma")
    ax.set_xticks(range(n_m), [short_type_name(str(t)) for t in models], rotation=90, fontsize="small")
    ax.set_yticks(range(n_t), [short_type_name(str(t)) for t in names], fontsize="small")
    best = np.nanargmax(np.where(np.isnan(A), -np.inf, A), axis=1)
    ax.scatter(best, np.arange(n_t), marker="o", s=28, facecolors="none", edgecolors="cyan", lw=1.2,
               label="most likely model type")
    ax.set_xlabel("model type")
    ax.set_ylabel("true type (sequences simulated from)")
    fig.colorbar(im, ax=ax, label="mean log-likelihood per sequence")
    own = likelihood[likelihood.true_type == likelihood.model_type]
    first = float((own["rank"] == 1).mean()) if len(own) else float("nan")
    ax.set_title(f"Human models: likelihood matrix (own type ranked first for {first:.0%} of types)")
    fig.legend(loc="outside lower left", fontsize="small", frameon=False)
    return fig


def behaviour(behaviour: pd.DataFrame):
    """Per-type statistics of the humans working alone: success, warnings/durations, action mix."""
    _need(behaviour, ["type_id", "name", "kind", "success_rate", "human_success_rate", "warnings", "duration",
                      "n_steps"], "behaviour")
    b = behaviour.sort_values("type_id")
    labels = [short_type_name(str(n)) for n in b.name]
    x = np.arange(len(b))
    fig, axes = _figure(3, 1, max(7.0, 0.4 * len(b) + 3.0), 9.0, sharex=True)
    ax = axes[0, 0]
    wdt = 0.4
    ax.bar(x - wdt / 2, b.success_rate, wdt, label="subtask success rate", color="tab:green")
    ax.bar(x + wdt / 2, b.human_success_rate, wdt, label="human success rate (right tray)", color="tab:blue")
    ax.set_ylabel("rate")
    ax.set_ylim(0, 1.05)
    ax.legend(fontsize="small")
    ax.set_title("Human types working alone")
    ax = axes[1, 0]
    ax.bar(x - wdt / 2, b.warnings, wdt, label="warnings per task", color="tab:red")
    ax.set_ylabel("warnings per task")
    ax2 = ax.twinx()
    ax2.bar(x + wdt / 2, b.duration, wdt, label="task duration", color="tab:gray")
    ax2.set_ylabel("task duration (s)")
    h1, l1 = ax.get_legend_handles_labels()
    h2, l2 = ax2.get_legend_handles_labels()
    ax.legend(h1 + h2, l1 + l2, fontsize="small")
    ax = axes[2, 0]
    fracs = [c for c in b.columns if c.startswith("frac_")]
    bottom = np.zeros(len(b))
    col = _colours(fracs)
    for c in fracs:
        v = b[c].to_numpy(float)
        ax.bar(x, v, bottom=bottom, color=col[c], label=c[len("frac_"):])
        bottom += v
    ax.set_ylabel("fraction of steps")
    if fracs:
        ax.legend(fontsize="small", title="human action", loc="upper left", bbox_to_anchor=(1.0, 1.0))
    ax.set_xticks(x, labels, rotation=90, fontsize="small")
    ax.set_xlabel("human type (initials: expertise/stamina/attention/collaborativeness)")
    kinds = b.kind.to_numpy()
    if (kinds != kinds[0]).any():
        for a in axes[:, 0]:
            for xi in x[kinds == "unknown"]:
                a.axvspan(xi - 0.5, xi + 0.5, color="0.9", zorder=-1)
        axes[0, 0].text(0.99, 1.02, "grey background: unknown types", transform=axes[0, 0].transAxes,
                        ha="right", fontsize="small")
    return fig


# --------------------------------------------------------------------------- short-term

def _units(short_term: pd.DataFrame, metrics, unit: str) -> pd.DataFrame:
    if unit == "task":
        return short_term
    if unit == "episode":
        return short_term.groupby(["controller", "type_id", "seed"], sort=False)[list(metrics)].mean().reset_index()
    raise ValueError(f"short_term: unit must be 'episode' or 'task', got {unit!r}")


def anova_table(short_term: pd.DataFrame, metrics=None, unit: str = "episode") -> pd.DataFrame:
    """One-way ANOVA (``scipy.stats.f_oneway``) across controllers, one row per metric.

    unit: "episode" (one sample per (controller, type, seed): the mean over its tasks) or
    "task" (one sample per task row). Columns: metric, F, p_value, df_between, df_within,
    n_<controller>, mean_<controller>, note (why F is undefined, if it is).
    """
    from scipy import stats

    metrics = [m for m, _ in SHORT_TERM_METRICS] if metrics is None else list(metrics)
    _need(short_term, ["controller", "type_id", "seed"] + metrics, "anova_table")
    d = _units(short_term.assign(**{m: short_term[m].astype(float) for m in metrics}), metrics, unit)
    ctrls = _ordered(d.controller, CONTROLLERS)
    rows = []
    for m in metrics:
        groups = [d.loc[d.controller == c, m].to_numpy(float) for c in ctrls]
        row = {"metric": m}
        for c, g in zip(ctrls, groups):
            row[f"n_{c}"] = len(g)
            row[f"mean_{c}"] = float(np.mean(g)) if len(g) else np.nan
        k, n = len(groups), sum(len(g) for g in groups)
        row.update(df_between=k - 1, df_within=n - k)
        allv = np.concatenate(groups) if groups else np.array([])
        if k < 2 or any(len(g) < 1 for g in groups) or n - k < 1:
            row.update(F=np.nan, p_value=np.nan, note="too few groups or samples")
        elif np.ptp(allv) == 0:
            row.update(F=np.nan, p_value=np.nan, note="identical values in every group (F undefined)")
        elif all(np.ptp(g) == 0 for g in groups):
            row.update(F=np.inf, p_value=0.0, note="no variance within groups, means differ")
        else:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                res = stats.f_oneway(*groups)
            row.update(F=float(res.statistic), p_value=float(res.pvalue), note="")
        rows.append(row)
    cols = ["metric", "F", "p_value", "df_between", "df_within"]
    out = pd.DataFrame(rows)
    return out[cols + [c for c in out.columns if c not in cols and c != "note"] + ["note"]]


def _fmt_p(p: float) -> str:
    if not np.isfinite(p):
        return "n/a"
    return "p < 0.001" if p < 1e-3 else f"p = {p:.3f}"


def short_term(short_term: pd.DataFrame, metrics=None, unit: str = "episode"):
    """Box plots of proactive vs reactive vs alone per metric, with a one-way ANOVA per metric.

    short_term: ``evaluate/short_term.parquet``; metrics: (column, label) pairs (default
    ``SHORT_TERM_METRICS``); unit: see ``anova_table``. Returns ``(Figure, anova DataFrame)``.
    """
    metrics = SHORT_TERM_METRICS if metrics is None else tuple(metrics)
    names = [m for m, _ in metrics]
    table = anova_table(short_term, names, unit)
    d = _units(short_term.assign(**{m: short_term[m].astype(float) for m in names}), names, unit)
    ctrls = _ordered(d.controller, CONTROLLERS)
    col = _colours(ctrls)
    ncols = 3
    nrows = int(np.ceil(len(metrics) / ncols))
    fig, axes = _figure(nrows, ncols, 4.0 * ncols, 3.3 * nrows + 0.6)
    per = {"episode": "per (type, seed), mean over tasks", "task": "per task"}[unit]
    for i, (m, label) in enumerate(metrics):
        ax = axes[i // ncols, i % ncols]
        data = [d.loc[d.controller == c, m].to_numpy(float) for c in ctrls]
        bp = ax.boxplot(data, patch_artist=True, widths=0.6)
        ax.set_xticks(range(1, len(ctrls) + 1), ctrls)
        for patch, c in zip(bp["boxes"], ctrls):
            patch.set_facecolor(col[c])
            patch.set_alpha(0.6)
        means = [np.mean(v) if len(v) else np.nan for v in data]
        ax.scatter(range(1, len(ctrls) + 1), means, marker="D", color="black", s=18, zorder=3, label="mean")
        r = table[table.metric == m].iloc[0]
        F = r.F
        ftxt = "F n/a" if not np.isfinite(F) and np.isnan(F) else (f"F = {F:.2f}" if np.isfinite(F) else "F = inf")
        ax.set_title(f"{label}\nANOVA F({int(r.df_between)}, {int(r.df_within)}): {ftxt}, {_fmt_p(r.p_value)}",
                     fontsize="medium")
        ax.set_ylabel(label)
        ax.set_xlabel("controller")
        ax.grid(alpha=0.3, axis="y")
        if i == 0:
            ax.legend(fontsize="small", loc="best")
    for j in range(len(metrics), nrows * ncols):
        axes[j // ncols, j % ncols].set_visible(False)
    fig.suptitle(f"Short-term adaptation: proactive A-POMDP vs reactive vs human alone ({per})")
    return fig, table


# --------------------------------------------------------------------------- everything

FIGURES = ("regret_curves", "long_term", "library_heatmap", "library_pruning", "likelihood_matrix",
           "behaviour", "short_term")


def all_figures(run, window: int | None = None) -> tuple[dict, dict]:
    """Every figure of a ``RunTables`` (all tables loaded).

    Returns ({name: Figure}, {name: DataFrame}) with the tables "regret_by_method" and "anova".
    """
    run.require("evaluation", "tasks", "library_report", "likelihood", "behaviour", "short_term")
    figs = {
        "regret_curves": regret_curves(run.evaluation, window),
        "long_term": long_term(run.evaluation, window),
        "library_heatmap": library_heatmap(run.tasks),
        "library_pruning": library_pruning(run.library_report),
        "likelihood_matrix": likelihood_matrix(run.likelihood),
        "behaviour": behaviour(run.behaviour),
    }
    figs["short_term"], anova = short_term(run.short_term)
    return figs, {"regret_by_method": regret_summary(run.evaluation), "anova": anova}


def fidelity(targets: pd.DataFrame, per_type: pd.DataFrame | None = None, short_term: pd.DataFrame | None = None):
    """The fidelity stage's figure: per simulated type the code-histogram TV distance to the original (held-out
    cells, target line 0.10) with the best policy ours / original; the user-study controllers' means of task
    success, human contribution and efficiency; every target's met / not met in the title.

    targets: ``fidelity/fidelity.parquet``; per_type: ``fidelity/per_type.parquet`` (None without the
    simulation study); short_term: ``fidelity/short_term.parquet``.
    """
    _need(targets, ("setting", "target", "ours", "met"), "fidelity targets")
    panels = (per_type is not None) + (short_term is not None)
    fig, axes = _figure(1, max(panels, 1), 6.5 * max(panels, 1), 4.2)
    i = 0
    if per_type is not None:
        _need(per_type, ("type", "tv_heldout", "best_policy", "ref_best_policy"), "fidelity per_type")
        ax = axes[0, i]
        i += 1
        y = np.arange(len(per_type))
        ax.barh(y, per_type.tv_heldout.to_numpy(float), color="tab:blue", alpha=0.7)
        ax.axvline(0.10, color="black", ls="--", lw=1, label="target 0.10")
        labels = [f"{short_type_name(t)}  ({b} / {r})" for t, b, r in
                  zip(per_type.type, per_type.best_policy, per_type.ref_best_policy)]
        ax.set_yticks(y, labels, fontsize="small")
        ax.invert_yaxis()
        ax.set_xlabel("TV distance of the 6-bit code histograms (held-out cells)")
        ax.set_title("simulation study per type (best policy ours / original)", fontsize="medium")
        ax.legend(fontsize="small")
        ax.grid(alpha=0.3, axis="x")
    if short_term is not None:
        ms = (("task_success", "task success"), ("human_contribution", "contribution"), ("efficiency", "efficiency"))
        _need(short_term, ("controller",) + tuple(m for m, _ in ms), "fidelity short_term")
        ax = axes[0, i]
        ctrls = _ordered(short_term.controller, CONTROLLERS)
        col = _colours(ctrls)
        means = short_term.groupby("controller")[[m for m, _ in ms]].mean()
        w = 0.8 / len(ctrls)
        for j, c in enumerate(ctrls):
            ax.bar(np.arange(len(ms)) + (j - (len(ctrls) - 1) / 2) * w, means.loc[c].to_numpy(float), w,
                   color=col[c], alpha=0.75, label=c)
        ax.set_xticks(np.arange(len(ms)), [lbl for _, lbl in ms])
        ax.set_ylim(0, 1)
        ax.set_title("user study: means per controller (16 known types)", fontsize="medium")
        ax.legend(fontsize="small")
        ax.grid(alpha=0.3, axis="y")
    met = int(targets.met.sum())
    fig.suptitle(f"Fidelity to the original: {met} of {len(targets)} targets met")
    return fig
