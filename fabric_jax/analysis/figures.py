"""Figures of a run, one function per figure: DataFrames in, a matplotlib ``Figure`` out.

Every number drawn comes from the run's tables (``fabric_jax.analysis.rundir``). Figures
are built with the object-oriented API (``matplotlib.figure.Figure`` on an Agg canvas), so
nothing here touches pyplot's global state; notebooks display them with ``display(fig)``.
matplotlib and scipy are imported inside the functions (``import fabric_jax`` stays light).
Fonts are set per figure (``FONT``: 11 pt base) so a figure scaled into the HTML stays readable.

- ``regret_curves(evaluation)``: moving-average regret (against the realised best library policy
  per human, common random numbers) and utility over tasks for the proposed method (EI) and the
  baselines, 95% confidence intervals over seeds, type switches as vertical lines; one column per
  scenario. ``regret_heuristics(evaluation)``: the same for the other selection heuristics.
- ``long_term(evaluation)``: success rate, human contribution, efficiency, warnings over tasks
  (intervals clipped to each metric's range).
- ``type_belief(evaluation, type_names)``: the belief over the model's types across tasks vs the true type.
- ``state_belief(steps)``: the robot's belief over the A-POMDP states within one task, the true state marked.
- ``why_policy(evaluation, policy_names)``: each library policy's selection score per task, the pick, the oracle's pick.
- ``library_heatmap(tasks)``: mean utility per (policy, type) of the ABPS training grid.
- ``library_pruning(report)``: mean utility per candidate, pruned / merged / kept / medoid, clusters.
- ``likelihood_matrix(likelihood)``: mean log-likelihood of each true type's sequences per model type.
- ``behaviour(behaviour)``: per-type statistics of the humans working alone.
- ``short_term(short_term)``: proactive vs reactive vs alone box plots with a Friedman test across the
  three controllers and Wilcoxon signed-rank pairs on the same (type, seed) units, with effect sizes;
  returns ``(Figure, tests DataFrame)``.
- ``regret_summary(evaluation)``, ``repeated_measures_table(short_term)``, ``anova_table``: the tables behind them.
- ``fidelity(targets, per_type, short_term)``: ours vs the original (issue 14's targets; the fidelity stage).
- ``identical_methods(evaluation)``: groups of methods whose picks and outcomes are identical per scenario.
- ``all_figures(run)``: every figure of a ``RunTables``, by name.
"""

from __future__ import annotations

import contextlib
import warnings
from typing import Sequence

import numpy as np
import pandas as pd

__all__ = ["regret_curves", "regret_heuristics", "long_term", "type_belief", "state_belief", "why_policy",
           "library_heatmap", "library_pruning", "likelihood_matrix", "behaviour", "short_term", "regret_summary",
           "anova_table", "repeated_measures_table", "identical_methods", "mean_ci", "all_figures",
           "moving_average", "default_window", "ordered", "SCENARIO_ORDER", "SHORT_TERM_METRICS",
           "LONG_TERM_METRICS", "CONTROLLERS", "MAIN_METHODS", "PROPOSED", "BASELINES", "fidelity", "FONT"]

SCENARIO_ORDER = ("known", "unknown", "drift")
CONTROLLERS = ("proactive", "reactive", "alone")
PROPOSED = "ei"
BASELINES = ("fixed", "reactive", "random")
MAIN_METHODS = (PROPOSED,) + BASELINES + ("oracle",)
METHOD_LABELS = {"ei": "EI (proposed)", "oracle": "oracle (realised best)", "fixed": "best fixed",
                 "reactive": "reactive", "random": "random", "pi": "PI", "greedy": "greedy", "ucb": "UCB",
                 "thompson": "Thompson"}
LONG_TERM_METRICS = (("success_rate", "success rate"), ("human_contribution", "human contribution"),
                     ("efficiency", "task efficiency"), ("warnings", "warnings per task"))
#: the valid range of each plotted metric (intervals are clipped to it)
BOUNDS = {"success_rate": (0.0, 1.0), "human_contribution": (0.0, 1.0), "efficiency": (0.0, 1.0),
          "warnings": (0.0, np.inf), "task_success": (0.0, 1.0), "human_success_rate": (0.0, 1.0),
          "regret": (-np.inf, np.inf), "utility": (-np.inf, np.inf)}
SHORT_TERM_METRICS = (("task_success", "task success"), ("human_success_rate", "human success rate"),
                      ("human_contribution", "human contribution"), ("efficiency", "task efficiency"),
                      ("warnings", "warnings per task"), ("utility", "reward (discounted utility)"))
FONT = {"font.size": 11, "axes.titlesize": 12, "axes.labelsize": 11, "xtick.labelsize": 10,
        "ytick.labelsize": 10, "legend.fontsize": 10, "figure.titlesize": 13}
_STYLES = ("-", "--", "-.", ":", (0, (5, 1)), (0, (3, 1, 1, 1, 1, 1)))


# --------------------------------------------------------------------------- helpers

@contextlib.contextmanager
def _fonts():
    import matplotlib

    with matplotlib.rc_context(FONT):
        yield


def _with_fonts(fn):
    """Run a figure function under ``FONT`` (rcParams are read when artists are made; restored after)."""
    import functools

    @functools.wraps(fn)
    def wrapped(*a, **kw):
        with _fonts():
            return fn(*a, **kw)

    return wrapped


def _figure(nrows: int, ncols: int, width: float, height: float, **kw):
    """A Figure on an Agg canvas and its (nrows, ncols) axes array (fonts: ``FONT``)."""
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


def ordered(values, preferred=()) -> list:
    """Unique values: those in ``preferred`` first (in that order), then the rest by first appearance."""
    seen = list(dict.fromkeys(values))
    return [v for v in preferred if v in seen] + [v for v in seen if v not in preferred]


def _colours(names) -> dict:
    import matplotlib

    cmap = matplotlib.colormaps["tab10" if len(names) <= 10 else "tab20"]
    return {n: cmap(i % cmap.N) for i, n in enumerate(names)}


_METHOD_COLOURS = dict(zip(("ei", "fixed", "reactive", "random", "oracle", "pi", "greedy", "ucb", "thompson"),
                           ("tab:blue", "tab:orange", "tab:green", "tab:gray", "black", "tab:purple", "tab:brown",
                            "tab:pink", "tab:olive")))


def _method_colours(methods) -> dict:
    extra = _colours([m for m in methods if m not in _METHOD_COLOURS])
    return {m: _METHOD_COLOURS.get(m, extra.get(m)) for m in methods}


def short_type_name(name: str) -> str:
    """``"expert/stamina-high/attentive/collaborative"`` -> ``"e/sh/a/c"`` (initials per trait)."""
    if "/" not in name:
        return name
    return "/".join("".join(w[0] for w in part.split("-") if w) for part in name.split("/"))


def readable_type_name(name: str) -> str:
    """``"expert/stamina-high/attentive/collaborative"`` -> ``"expert, stamina-high, attentive, collaborative"``."""
    return ", ".join(str(name).split("/"))


def default_window(n_tasks: int) -> int:
    """Moving-average window for a sequence of ``n_tasks`` tasks: about a fifth of it, 2 to 10."""
    return int(min(10, max(2, n_tasks // 5)))


def moving_average(df: pd.DataFrame, value: str, window: int, by=("scenario", "method", "seed")) -> pd.Series:
    """Trailing moving average of ``value`` over ``task`` within each group (first tasks: what exists).

    The mean of the non-NaN values among the group's last ``window`` tasks (NaN if there are none), as
    ``rolling(window, min_periods=1).mean()`` per group; computed with array shifts, not per group."""
    window = int(window)
    if window < 1:
        raise ValueError(f"moving_average: window must be >= 1, got {window}")
    d = df.sort_values(list(by) + ["task"], kind="stable")
    x = d[value].to_numpy(np.float64)
    n = x.size
    gid = d.groupby(list(by), sort=False).ngroup().to_numpy()  # sorted by the keys: groups are contiguous
    idx = np.arange(n)
    first = np.r_[True, gid[1:] != gid[:-1]] if n else np.zeros(0, bool)
    pos = idx - np.maximum.accumulate(np.where(first, idx, 0))  # position within the group
    ok = ~np.isnan(x)
    xv = np.where(ok, x, 0.0)
    tot, cnt = np.zeros(n), np.zeros(n)
    for k in range(min(window, n)):
        inside = pos >= k
        src = np.where(inside, idx - k, 0)
        tot += np.where(inside, xv[src], 0.0)
        cnt += inside & ok[src]
    with np.errstate(invalid="ignore", divide="ignore"):
        ma = np.where(cnt > 0, tot / np.maximum(cnt, 1), np.nan)
    return pd.Series(ma, index=d.index).reindex(df.index)


def mean_ci(x, level: float = 0.95, bounds=(-np.inf, np.inf)) -> tuple[float, float, float]:
    """Mean of ``x`` and its Student-t confidence interval (``level``), clipped to ``bounds``.

    One value: the interval is the value itself (no spread to estimate). NaNs are dropped."""
    from scipy import stats

    x = np.asarray(x, np.float64)
    x = x[np.isfinite(x)]
    if x.size == 0:
        return np.nan, np.nan, np.nan
    m = float(x.mean())
    if x.size < 2:
        lo = hi = m
    else:
        h = float(stats.t.ppf(0.5 + level / 2, x.size - 1) * x.std(ddof=1) / np.sqrt(x.size))
        lo, hi = m - h, m + h
    return m, float(np.clip(lo, *bounds)), float(np.clip(hi, *bounds))


def _band(df: pd.DataFrame, value: str, by=("task",), bounds=(-np.inf, np.inf), level: float = 0.95) -> pd.DataFrame:
    """Mean over seeds of per-seed values per task, with its 95% t-interval clipped to ``bounds``
    (``mean_ci`` per group, vectorised: one groupby; non-finite values are dropped)."""
    from scipy import stats

    v = df[value].astype(np.float64)
    v = v.where(np.isfinite(v))
    g = v.groupby([df[b] for b in by], sort=True)
    m, sd, k, n = g.mean(), g.std(ddof=1), g.count(), g.size()
    kk = k.to_numpy(np.float64)
    with np.errstate(invalid="ignore", divide="ignore"):
        h = stats.t.ppf(0.5 + level / 2, np.maximum(kk - 1, 1)) * sd.to_numpy(np.float64) / np.sqrt(kk)
    h = np.where(kk >= 2, h, 0.0)
    mean = m.to_numpy(np.float64)
    lo, hi = np.clip(mean - h, *bounds), np.clip(mean + h, *bounds)
    keys = m.index.get_level_values(0) if isinstance(m.index, pd.MultiIndex) else m.index
    return pd.DataFrame({by[0]: np.asarray(keys), "mean": mean, "lo": lo, "hi": hi, "n": n.to_numpy()})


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


def identical_methods(evaluation: pd.DataFrame) -> dict:
    """{scenario: [[method, ...], ...]}: groups of >= 2 methods whose policy and utility on every
    (seed, task) are identical (common random numbers make equal picks give equal outcomes)."""
    _need(evaluation, ["scenario", "method", "seed", "task", "policy_id", "utility"], "identical_methods")
    out = {}
    for sc, es in evaluation.groupby("scenario", sort=False):
        sig = {}
        for m, d in es.sort_values(["seed", "task"]).groupby("method", sort=False):
            key = (tuple(d.policy_id.to_numpy()), tuple(np.round(d.utility.to_numpy(float), 9)))
            sig.setdefault(key, []).append(m)
        groups = [g for g in sig.values() if len(g) > 1]
        if groups:
            out[sc] = groups
    return out


# --------------------------------------------------------------------------- long-term (ABPS)

def _curves(evaluation: pd.DataFrame, metrics, window: int | None, title: str, methods=None, note: str = ""):
    _need(evaluation, ["scenario", "method", "seed", "task"] + [m for m, _ in metrics], title)
    ev = evaluation if methods is None else evaluation[evaluation.method.isin(methods)]
    if ev.empty:
        raise ValueError(f"{title}: no rows for methods {list(methods)} (have {sorted(set(evaluation.method))})")
    scenarios = ordered(ev.scenario, SCENARIO_ORDER)
    meths = ordered(ev.method, MAIN_METHODS if methods is None else methods)
    col = _method_colours(meths)
    mk = dict(zip(meths, "osD^vP*Xh<>p"))
    sty = {m: _STYLES[i % len(_STYLES)] for i, m in enumerate(meths)}
    n_tasks = int(ev.task.max()) + 1
    w = default_window(n_tasks) if window is None else int(window)
    if w < 1:
        raise ValueError(f"{title}: window must be >= 1, got {w}")
    n_seeds = int(ev.groupby(["scenario", "method"]).seed.nunique().max())
    same = identical_methods(ev)
    fig, axes = _figure(len(metrics), len(scenarios), 4.6 * len(scenarios) + 2.6, 2.9 * len(metrics) + 1.0,
                        sharex=True)
    for j, sc in enumerate(scenarios):
        es = ev[ev.scenario == sc]
        twins = {m: g for g in same.get(sc, []) for m in g}
        offs = {m: float(o) for g in same.get(sc, []) for m, o in zip(g, np.linspace(-0.1, 0.1, len(g)))}
        # identical methods also get different dash styles within their group
        ls = dict(sty, **{m: ("-", "--", "-.", ":")[k % 4] for g in same.get(sc, []) for k, m in enumerate(g)})
        for i, (m, label) in enumerate(metrics):
            ax = axes[i, j]
            es_m = es.assign(_ma=moving_average(es, m, w))
            for meth in meths:
                d = es_m[es_m.method == meth]
                if d.empty:
                    continue
                b = _band(d, "_ma", bounds=BOUNDS.get(m, (-np.inf, np.inf)))
                # identical methods: a small x offset and their own dash style keep both lines visible
                x = b.task + (offs[meth] if meth in twins else 0.0)
                ax.plot(x, b["mean"], color=col[meth], lw=1.8, ls=ls[meth], label=meth, marker=mk[meth], ms=4.5,
                        markevery=max(1, n_tasks // 12))
                ax.fill_between(x, b.lo, b.hi, color=col[meth], alpha=0.12, lw=0)
            _mark_switches(ax, es, label=(i == 0 and j == 0))
            if i == 0:
                ax.set_title(f"scenario: {sc}")
                if twins:
                    txt = "; ".join(" = ".join(g) for g in same[sc])
                    ax.text(0.02, 0.97, f"identical: {txt}", transform=ax.transAxes, va="top", fontsize=9,
                            bbox=dict(fc="lightyellow", ec="0.6", alpha=0.9))
            ax.set_ylabel(f"{label}\n(moving avg., w={w})")
            if i == len(metrics) - 1:
                ax.set_xlabel("task")
            ax.grid(alpha=0.3)
            if m == "regret":
                ax.axhline(0, color="0.2", lw=0.7)
    handles, labels = axes[0, 0].get_legend_handles_labels()
    for ax in axes.ravel()[1:]:
        for h, lb in zip(*ax.get_legend_handles_labels()):
            if lb not in labels:
                handles.append(h)
                labels.append(lb)
    labels = [METHOD_LABELS.get(lb, lb) for lb in labels]
    fig.legend(handles, labels, loc="outside right upper",
               title=f"method\n(band: 95% CI over\n{n_seeds} seeds)", fontsize=10)
    fig.suptitle(title + (f"\n{note}" if note else ""))
    return fig


REGRET_NOTE = ("regret = utility of the realised best library policy for the human (same seeds and tasks, common "
               "random numbers) - utility obtained")


@_with_fonts
def regret_curves(evaluation: pd.DataFrame, window: int | None = None, methods=MAIN_METHODS):
    """Moving-average regret and utility over tasks for the proposed method and the baselines, one column
    per scenario, 95% t-intervals over seeds; methods with identical picks are offset and labelled.

    evaluation: ``evaluate/evaluation.parquet``; window: moving-average length in tasks
    (default ``default_window(n_tasks)``). Regret = the oracle's realised utility (the realised best
    library policy per human under common random numbers, ``abps.evaluate``) − utility.
    """
    _need(evaluation, ["regret", "utility", "switch"], "regret_curves")
    present = [m for m in methods if m in set(evaluation.method)]
    return _curves(evaluation, (("regret", "regret"), ("utility", "utility")), window,
                   "ABPS: proposed method vs baselines", methods=present or None, note=REGRET_NOTE)


@_with_fonts
def regret_heuristics(evaluation: pd.DataFrame, window: int | None = None):
    """``regret_curves`` for the other selection heuristics (PI, greedy, UCB, Thompson...), with EI for reference."""
    _need(evaluation, ["regret", "utility", "switch"], "regret_heuristics")
    others = [m for m in ordered(evaluation.method) if m not in MAIN_METHODS]
    if not others:
        raise ValueError("regret_heuristics: the evaluation has no method beyond "
                         f"{list(MAIN_METHODS)} (methods: {sorted(set(evaluation.method))})")
    keep = ([PROPOSED] if PROPOSED in set(evaluation.method) else []) + others
    return _curves(evaluation, (("regret", "regret"), ("utility", "utility")), window,
                   "ABPS: the other selection heuristics (EI for reference)", methods=keep, note=REGRET_NOTE)


@_with_fonts
def long_term(evaluation: pd.DataFrame, window: int | None = None, methods=MAIN_METHODS):
    """Success rate, human contribution, task efficiency and warnings over tasks per method
    (95% intervals over seeds clipped to each metric's range: rates in [0, 1], warnings >= 0)."""
    present = [m for m in methods if m in set(evaluation.method)] if methods is not None else None
    return _curves(evaluation, LONG_TERM_METRICS, window, "Long-term adaptation: team performance over tasks",
                   methods=present or None)


def regret_summary(evaluation: pd.DataFrame) -> pd.DataFrame:
    """Per (scenario, method): mean regret with its 95% t-interval over seeds (of per-seed means),
    model regret (if logged), cumulative regret per seed, mean utility and its interval, policy-change
    rate, mean success rate."""
    _need(evaluation, ["scenario", "method", "seed", "task", "regret", "utility", "policy_changed",
                       "success_rate"], "regret_summary")
    agg = dict(regret=("regret", "mean"), cum_regret=("regret", "sum"), utility=("utility", "mean"),
               change_rate=("policy_changed", "mean"), success_rate=("success_rate", "mean"))
    if "regret_model" in evaluation.columns:
        agg["regret_model"] = ("regret_model", "mean")
    per_seed = evaluation.groupby(["scenario", "method", "seed"], sort=False).agg(**agg)
    rows = []
    for (sc, m), g in per_seed.groupby(level=["scenario", "method"], sort=False):
        r, rlo, rhi = mean_ci(g.regret)
        u, ulo, uhi = mean_ci(g.utility)
        row = dict(scenario=sc, method=m, mean_regret=r, regret_ci_low=rlo, regret_ci_high=rhi,
                   sd_regret=float(g.regret.std(ddof=0)), cumulative_regret=float(g.cum_regret.mean()))
        if "regret_model" in g.columns:
            row["mean_regret_model"] = float(g.regret_model.mean())
        row.update(mean_utility=u, utility_ci_low=ulo, utility_ci_high=uhi,
                   policy_change_rate=float(g.change_rate.mean()), success_rate=float(g.success_rate.mean()),
                   n_seeds=len(g))
        rows.append(row)
    out = pd.DataFrame(rows)
    order = {s: i for i, s in enumerate(ordered(out.scenario, SCENARIO_ORDER))}
    return out.sort_values(["scenario", "mean_regret"], key=lambda c: c.map(order) if c.name == "scenario" else c,
                           kind="stable").reset_index(drop=True)


# --------------------------------------------------------------------------- what ABPS believes and picks

def _pick_session(ev: pd.DataFrame, scenario, method, seed, what: str) -> tuple[pd.DataFrame, str, str, int]:
    scenario = ordered(ev.scenario, SCENARIO_ORDER)[0] if scenario is None else scenario
    d = ev[ev.scenario == scenario]
    if d.empty:
        raise ValueError(f"{what}: no rows for scenario {scenario!r} (have {sorted(set(ev.scenario))})")
    method = (PROPOSED if PROPOSED in set(d.method) else ordered(d.method)[0]) if method is None else method
    d = d[d.method == method]
    if d.empty:
        raise ValueError(f"{what}: no rows for method {method!r} in scenario {scenario!r}")
    seed = int(d.seed.min()) if seed is None else int(seed)
    d = d[d.seed == seed].sort_values("task")
    if d.empty:
        raise ValueError(f"{what}: no rows for seed {seed} (method {method!r}, scenario {scenario!r})")
    return d, scenario, method, seed


@_with_fonts
def type_belief(evaluation: pd.DataFrame, type_names: Sequence[str] | None = None, scenario: str | None = None,
                method: str | None = None, seed: int | None = None):
    """The belief over the model's types after each task (one session: heatmap, the true type ringed,
    switches marked) and the belief on the true type across tasks for every seed (known types).

    evaluation: needs ``type_belief`` (lists, one value per model type) and ``true_type``;
    type_names: the model's types in belief order (default: ids); scenario/method/seed: the session
    shown (default: the first scenario, EI, the smallest seed).
    """
    _need(evaluation, ["scenario", "method", "seed", "task", "true_type", "type_belief", "switch", "belief_true"],
          "type_belief")
    d, scenario, method, seed = _pick_session(evaluation, scenario, method, seed, "type_belief")
    B = np.stack([np.asarray(b, np.float64) for b in d.type_belief]).T  # (n_types, n_tasks)
    n_types, n_tasks = B.shape
    names = [str(i) for i in range(n_types)] if type_names is None else [str(n) for n in type_names]
    if len(names) != n_types:
        raise ValueError(f"type_belief: {len(names)} type names for a belief over {n_types} types")
    fig, axes = _figure(1, 2, 13.0, max(4.5, 0.3 * n_types + 2.5), width_ratios=[1.5, 1.0])
    ax = axes[0, 0]
    im = ax.imshow(B, aspect="auto", cmap="Blues", vmin=0, vmax=1, origin="upper",
                   extent=(-0.5, n_tasks - 0.5, n_types - 0.5, -0.5))
    tt = d.true_type.to_numpy()
    known = tt >= 0
    tasks = d.task.to_numpy()
    ax.scatter(tasks[known], tt[known], s=90, facecolors="none", edgecolors="red", lw=1.6, label="true type")
    ax.scatter(tasks, B.argmax(0), marker="x", s=30, color="orange", label="most likely type")
    for t in tasks[d.switch.to_numpy(bool) & (tasks > tasks.min())]:
        ax.axvline(t - 0.5, color="black", ls="--", lw=1.0)
    ax.plot([], [], color="black", ls="--", lw=1.0, label="type switch")
    ax.set_yticks(range(n_types), [short_type_name(n) for n in names], fontsize=9)
    ax.set_xlabel("task")
    ax.set_ylabel("model type (initials)")
    fig.colorbar(im, ax=ax, label="type belief after the task")
    ax.set_title(f"type belief: {method}, scenario {scenario}, seed {seed}")
    ax.legend(loc="upper left", bbox_to_anchor=(0.0, -0.12), ncol=3, fontsize=9, frameon=False)
    ax = axes[0, 1]
    ds = evaluation[(evaluation.scenario == scenario) & (evaluation.method == method)]
    for s, g in ds.groupby("seed"):
        g = g.sort_values("task")
        ax.plot(g.task, g.belief_true, marker="o", ms=3.5, lw=1.3, label=f"seed {s}", alpha=0.85)
    ax.axhline(1.0 / n_types, color="0.4", ls=":", lw=1.0, label=f"uniform (1/{n_types})")
    _mark_switches(ax, ds, label=True)
    ax.set_ylim(-0.02, 1.02)
    ax.set_xlabel("task")
    ax.set_ylabel("belief on the true type")
    ax.set_title("belief on the true type, every seed")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=9, loc="best")
    return fig


@_with_fonts
def state_belief(steps: pd.DataFrame, state_names: Sequence[str] | None = None, pair: int | None = None,
                 task: int | None = None, action_names: Sequence[str] | None = None):
    """The robot's belief over the A-POMDP states step by step within one task (``abps_models/steps.parquet``:
    columns ``belief_0..``), the true state ringed, the robot's action at each step written above.

    state_names: default ``vocab.APOMDP_STATES`` when it has the belief's length; pair/task: the task shown
    (default: the first pair's first task with at least 4 steps)."""
    from fabric_jax import vocab

    bcols = sorted((c for c in steps.columns if c.startswith("belief_")), key=lambda c: int(c.split("_")[1]))
    _need(steps, ["pair", "task", "step", "true_state", "robot_action"] + bcols[:1], "state_belief")
    if pair is None or task is None:
        n = steps.groupby(["pair", "task"]).size()
        ok = n[n >= 4]
        pair, task = (ok.index[0] if len(ok) else n.index[0])
    d = steps[(steps.pair == pair) & (steps.task == task)].sort_values("step")
    if d.empty:
        raise ValueError(f"state_belief: no steps for pair {pair}, task {task}")
    B = d[bcols].to_numpy(np.float64).T  # (n_states, n_steps)
    n_states, n_steps = B.shape
    if state_names is None:
        state_names = vocab.APOMDP_STATES if len(vocab.APOMDP_STATES) == n_states else \
            [f"state {i}" for i in range(n_states)]
    if len(state_names) != n_states:
        raise ValueError(f"state_belief: {len(state_names)} state names for a belief over {n_states} states")
    acts = vocab.ROBOT_ACTIONS if action_names is None else action_names
    fig, axes = _figure(1, 1, max(8.0, 0.45 * n_steps + 5.0), max(4.5, 0.35 * n_states + 2.2))
    ax = axes[0, 0]
    im = ax.imshow(B, aspect="auto", cmap="Greens", vmin=0, vmax=1,
                   extent=(-0.5, n_steps - 0.5, n_states - 0.5, -0.5))
    x = np.arange(n_steps)
    ts = d.true_state.to_numpy()
    ax.scatter(x, ts, s=110, facecolors="none", edgecolors="red", lw=1.6, label="true state")
    ax.scatter(x, B.argmax(0), marker="x", s=35, color="black", label="most likely state")
    for xi, a in zip(x, d.robot_action.to_numpy()):
        a = int(a)
        ax.text(xi, -0.6, acts[a] if 0 <= a < len(acts) else str(a), rotation=60, ha="left", va="bottom",
                fontsize=8)
    ax.set_ylim(n_states - 0.5, -0.5)
    ax.set_yticks(range(n_states), list(state_names), fontsize=9)
    ax.set_xticks(x, [str(int(s)) for s in d.step], fontsize=9)
    ax.set_xlabel("decision step (robot action written above)")
    ax.set_ylabel("A-POMDP state")
    fig.colorbar(im, ax=ax, label="robot's state belief")
    ax.legend(loc="upper left", bbox_to_anchor=(1.15, 1.0), fontsize=9)
    extra = ""
    if {"policy_id", "type_id"} <= set(d.columns):
        extra = f" (policy {int(d.policy_id.iloc[0])}, type {int(d.type_id.iloc[0])})"
    fig.suptitle(f"State belief within a task: pair {pair}, task {task}{extra}")
    return fig


@_with_fonts
def why_policy(evaluation: pd.DataFrame, policy_names: Sequence[str] | None = None, scenario: str | None = None,
               method: str | None = None, seed: int | None = None):
    """Why this policy: each library policy's score under the selection heuristic at every task of one
    session (each task's scores scaled to [0, 1]: 1 = the best), the pick (circle) and the oracle's pick (cross).

    evaluation: needs ``scores`` (lists, one per library policy), ``policy_id``, ``oracle_policy_id``;
    policy_names: the library in policy-id order (default: ids)."""
    _need(evaluation, ["scenario", "method", "seed", "task", "scores", "policy_id", "oracle_policy_id", "switch"],
          "why_policy")
    d, scenario, method, seed = _pick_session(evaluation, scenario, method, seed, "why_policy")
    S = np.stack([np.asarray(v, np.float64) for v in d.scores]).T  # (K, n_tasks)
    K, n_tasks = S.shape
    names = [str(i) for i in range(K)] if policy_names is None else [str(n) for n in policy_names]
    if len(names) != K:
        raise ValueError(f"why_policy: {len(names)} policy names for {K} scores per task")
    lo, hi = np.nanmin(S, 0), np.nanmax(S, 0)
    Z = np.where(hi > lo, (S - lo) / np.where(hi > lo, hi - lo, 1.0), 1.0)
    fig, axes = _figure(1, 1, max(8.0, 0.5 * n_tasks + 5.0), max(3.8, 0.42 * K + 2.4))
    ax = axes[0, 0]
    im = ax.imshow(Z, aspect="auto", cmap="viridis", vmin=0, vmax=1,
                   extent=(-0.5, n_tasks - 0.5, K - 0.5, -0.5))
    t = d.task.to_numpy()
    ax.scatter(t, d.policy_id, s=150, facecolors="none", edgecolors="magenta", lw=2.2, label=f"{method}'s pick")
    ax.scatter(t, d.oracle_policy_id, marker="x", s=60, color="red", lw=2.0, label="oracle's pick (realised best)")
    for x in t[d.switch.to_numpy(bool) & (t > t.min())]:
        ax.axvline(x - 0.5, color="white", ls="--", lw=1.2)
    ax.set_yticks(range(K), names)
    ax.set_xlabel("task (dashed: type switch)")
    ax.set_ylabel("library policy")
    fig.colorbar(im, ax=ax, label="selection score, scaled per task (1 = best)")
    ax.legend(loc="upper left", bbox_to_anchor=(0.0, -0.14), ncol=2, fontsize=9, frameon=False)
    agree = float((d.policy_id.to_numpy() == d.oracle_policy_id.to_numpy()).mean())
    fig.suptitle(f"Why this policy: {method}'s scores, scenario {scenario}, seed {seed}\n"
                 f"(the pick agrees with the oracle on {agree:.0%} of tasks)")
    return fig


# --------------------------------------------------------------------------- library

@_with_fonts
def library_heatmap(tasks: pd.DataFrame, value: str = "utility"):
    """Mean ``value`` per (policy, type) of the ABPS training grid (``abps_models/tasks.parquet``)."""
    _need(tasks, ["policy_id", "type_id", "policy", "type", value], "library_heatmap")
    g = tasks.groupby(["policy_id", "type_id"])[value].mean().unstack("type_id").sort_index().sort_index(axis=1)
    pol = tasks.drop_duplicates("policy_id").set_index("policy_id").policy.reindex(g.index)
    typ = tasks.drop_duplicates("type_id").set_index("type_id")["type"].reindex(g.columns)
    M = g.to_numpy(float)
    n_p, n_t = M.shape
    fig, axes = _figure(1, 1, max(6.0, 0.5 * n_t + 3.5), max(3.5, 0.4 * n_p + 2.8))
    ax = axes[0, 0]
    im = ax.imshow(M, aspect="auto", cmap="viridis")
    ax.set_xticks(range(n_t), [short_type_name(str(t)) for t in typ], rotation=90)
    ax.set_yticks(range(n_p), [str(p) for p in pol])
    best = np.nanargmax(np.where(np.isnan(M), -np.inf, M), axis=0)
    ax.scatter(np.arange(n_t), best, marker="*", s=90, color="white", edgecolors="black", lw=0.6,
               label="best policy for the type")
    ax.set_xlabel("human type (initials: expertise/stamina/attention/collaborativeness)")
    ax.set_ylabel("library policy")
    fig.colorbar(im, ax=ax, label=f"mean {value} per task")
    fig.legend(loc="outside lower left", frameon=False)
    n_tasks = int(tasks.groupby(["policy_id", "type_id"]).size().max())
    ax.set_title(f"Library: mean {value} per (policy, type), {n_tasks} tasks per pair")
    return fig


_STATUSES = ("named (always kept)", "kept (cluster medoid)", "merged (near-duplicate)", "pruned (low utility)",
             "invalid")
_STATUS_COLOURS = dict(zip(_STATUSES, ["tab:blue", "tab:green", "tab:olive", "tab:red", "0.6"]))


def _status(report: pd.DataFrame) -> pd.Series:
    st = np.where(report.source.isin(["base", "reactive"]), _STATUSES[0],
                  np.where(report.medoid, _STATUSES[1],
                           np.where(report.pruned, _STATUSES[3],
                                    np.where(report.cluster >= 0, _STATUSES[2], _STATUSES[4]))))
    return pd.Series(st, index=report.index)


@_with_fonts
def library_pruning(report: pd.DataFrame):
    """Pruning and clustering of the candidates (``library/report.parquet``).

    Left: mean utility per candidate (sorted), coloured by outcome, the cluster number ("c3") written
    on each clustered bar. Right: mean utility against the solver's upper bound at b0, in the same
    outcome colours, each point labelled with its cluster number, medoids starred.
    """
    _need(report, ["candidate", "name", "source", "mean_utility", "lower", "upper", "pruned", "cluster",
                   "medoid", "kept"], "library_pruning")
    r = report.assign(status=_status(report)).sort_values("mean_utility", ascending=False, kind="stable")
    n = len(r)
    fig, axes = _figure(1, 2, min(22.0, max(11.0, 0.3 * n + 7.0)), 5.8, width_ratios=[max(1.2, n / 14), 1.0])
    ax = axes[0, 0]
    x = np.arange(n)
    u = r.mean_utility.to_numpy(float)
    for s in _STATUSES:
        sel = (r.status == s).to_numpy()
        if sel.any():
            ax.bar(x[sel], u[sel], color=_STATUS_COLOURS[s], label=f"{s} ({int(sel.sum())})")
    span = float(np.nanmax(np.abs(u))) if n else 1.0
    for xi, (c, ui) in enumerate(zip(r.cluster, u)):
        if c >= 0 and n <= 80:
            ax.text(xi, ui + (0.02 * span if ui >= 0 else -0.02 * span), f"c{int(c)}", ha="center",
                    va="bottom" if ui >= 0 else "top", fontsize=8 if n > 30 else 9, rotation=90 if n > 30 else 0)
    if n <= 60:
        ax.set_xticks(x, r.name, rotation=90, fontsize=8 if n > 30 else 9)
    else:
        ax.set_xticks([])
    ax.axhline(0, color="0.2", lw=0.6)
    ax.set_xlabel("candidate (sorted by mean utility; cN = cluster N)")
    ax.set_ylabel("mean utility vs. random humans")
    ax.legend(title="outcome", loc="upper right")
    ax.set_title(f"{n} candidates, {int(r.kept.sum())} kept")
    ax = axes[0, 1]
    rr = r[r.source != "reactive"]  # the reactive baseline has no solver bound of its own
    for s in _STATUSES:
        d = rr[rr.status == s]
        if len(d):
            ax.scatter(d.mean_utility, d.upper, color=_STATUS_COLOURS[s], s=30, label=s,
                       marker="x" if s == "invalid" else "o")
    m = rr[rr.medoid]
    if len(m):
        ax.scatter(m.mean_utility, m.upper, color=_STATUS_COLOURS[_STATUSES[1]], s=220, marker="*",
                   edgecolors="black", lw=0.7, label="medoid (kept)")
    for _, row in rr[rr.cluster >= 0].iterrows():
        ax.annotate(f"c{int(row.cluster)}", (row.mean_utility, row.upper), textcoords="offset points",
                    xytext=(4, 3), fontsize=9)
    ax.set_xlabel("mean utility vs. random humans")
    ax.set_ylabel("solver upper bound at b0")
    ax.legend(loc="best")
    ax.grid(alpha=0.3)
    ax.set_title("survivors: utility vs. solver bound")
    fig.suptitle("Library generation: pruning (low utility) and clustering (near-duplicates)")
    return fig


# --------------------------------------------------------------------------- human models

@_with_fonts
def likelihood_matrix(likelihood: pd.DataFrame):
    """Mean log-likelihood per sequence of each true type's sequences under each model type."""
    _need(likelihood, ["true_type", "model_type", "loglik", "rank"], "likelihood_matrix")
    names = ordered(likelihood.true_type)
    models = ordered(likelihood.model_type, names)
    M = likelihood.pivot_table(index="true_type", columns="model_type", values="loglik", aggfunc="mean")
    M = M.reindex(index=names, columns=models)
    A = M.to_numpy(float)
    n_t, n_m = A.shape
    fig, axes = _figure(1, 1, max(6.0, 0.42 * n_m + 3.5), max(4.5, 0.36 * n_t + 2.8))
    ax = axes[0, 0]
    im = ax.imshow(A, aspect="auto", cmap="magma")
    ax.set_xticks(range(n_m), [short_type_name(str(t)) for t in models], rotation=90)
    ax.set_yticks(range(n_t), [short_type_name(str(t)) for t in names])
    best = np.nanargmax(np.where(np.isnan(A), -np.inf, A), axis=1)
    ax.scatter(best, np.arange(n_t), marker="o", s=40, facecolors="none", edgecolors="cyan", lw=1.4,
               label="most likely model type")
    ax.set_xlabel("model type (initials: expertise/stamina/attention/collaborativeness)")
    ax.set_ylabel("true type (sequences simulated from)")
    fig.colorbar(im, ax=ax, label="mean log-likelihood per sequence")
    own = likelihood[likelihood.true_type == likelihood.model_type]
    first = float((own["rank"] == 1).mean()) if len(own) else float("nan")
    ax.set_title(f"Human models: own type ranked first for {first:.0%} of types")
    fig.legend(loc="outside lower left", frameon=False)
    return fig


@_with_fonts
def behaviour(behaviour: pd.DataFrame):
    """Per-type statistics of the humans working alone, one row per type (full type names): success
    rates, warnings per task, task duration (each on its own axis) and the mix of human actions."""
    _need(behaviour, ["type_id", "name", "kind", "success_rate", "human_success_rate", "warnings", "duration",
                      "n_steps"], "behaviour")
    b = behaviour.sort_values("type_id")
    labels = [readable_type_name(n) + ("  [unknown]" if k == "unknown" else "") for n, k in zip(b.name, b.kind)]
    y = np.arange(len(b))
    fracs = [c for c in b.columns if c.startswith("frac_")]
    ncol = 4 if fracs else 3
    fig, axes = _figure(1, ncol, 17.0 if fracs else 14.0, max(4.5, 0.36 * len(b) + 2.2), sharey=True,
                        width_ratios=[1.3, 1, 1, 1.4][:ncol])
    ax = axes[0, 0]
    h = 0.4
    ax.barh(y - h / 2, b.success_rate, h, label="subtask success rate", color="tab:green")
    ax.barh(y + h / 2, b.human_success_rate, h, label="human success rate\n(cube in the right tray)",
            color="tab:blue")
    ax.set_xlim(0, 1.05)
    ax.set_xlabel("rate")
    ax.set_yticks(y, labels)
    ax.invert_yaxis()
    ax.legend(loc="lower right", fontsize=9)
    ax.set_ylabel("human type")
    ax = axes[0, 1]
    ax.barh(y, b.warnings, 0.6, color="tab:red", label="warnings per task")
    ax.set_xlabel("warnings per task")
    ax.legend(loc="lower right", fontsize=9)
    ax = axes[0, 2]
    ax.barh(y, b.duration, 0.6, color="tab:gray", label="task duration")
    ax.set_xlabel("task duration (s)")
    ax.legend(loc="lower right", fontsize=9)
    if fracs:
        ax = axes[0, 3]
        left = np.zeros(len(b))
        col = _colours(fracs)
        for c in fracs:
            v = b[c].to_numpy(float)
            ax.barh(y, v, 0.6, left=left, color=col[c], label=c[len("frac_"):])
            left += v
        ax.set_xlabel("fraction of steps")
        ax.legend(title="human action", loc="upper left", bbox_to_anchor=(1.0, 1.0), fontsize=9)
    for a in axes[0]:
        a.grid(alpha=0.3, axis="x")
    fig.suptitle("Human types working alone (no robot)")
    return fig


# --------------------------------------------------------------------------- short-term

def _units(short_term: pd.DataFrame, metrics, unit: str) -> pd.DataFrame:
    if unit == "task":
        return short_term
    if unit == "episode":
        return short_term.groupby(["controller", "type_id", "seed"], sort=False)[list(metrics)].mean().reset_index()
    raise ValueError(f"short_term: unit must be 'episode' or 'task', got {unit!r}")


def anova_table(short_term: pd.DataFrame, metrics=None, unit: str = "episode") -> pd.DataFrame:
    """One-way ANOVA (``scipy.stats.f_oneway``) across controllers, one row per metric (kept for
    comparison with older reports: the controllers share (type, seed) units, so the report uses
    ``repeated_measures_table``).

    unit: "episode" (one sample per (controller, type, seed): the mean over its tasks) or
    "task" (one sample per task row). Columns: metric, F, p_value, df_between, df_within,
    n_<controller>, mean_<controller>, note (why F is undefined, if it is).
    """
    from scipy import stats

    metrics = [m for m, _ in SHORT_TERM_METRICS] if metrics is None else list(metrics)
    _need(short_term, ["controller", "type_id", "seed"] + metrics, "anova_table")
    d = _units(short_term.assign(**{m: short_term[m].astype(float) for m in metrics}), metrics, unit)
    ctrls = ordered(d.controller, CONTROLLERS)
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


def repeated_measures_table(short_term: pd.DataFrame, metrics=None) -> pd.DataFrame:
    """Repeated-measures tests across the controllers on the same (type, seed) units (mean over tasks).

    One row per metric: ``friedman_chi2``, ``friedman_p`` (``scipy.stats.friedmanchisquare`` across the
    controllers), ``kendall_w`` (its effect size, chi2 / (n (k - 1)), in [0, 1]), ``n_units``, the
    median and mean per controller, and per pair of controllers a-b the Wilcoxon signed-rank p-value
    (``p_a_vs_b``) and the matched-pairs rank-biserial correlation (``rb_a_vs_b``, positive = a larger)
    from ``fabric_jax.fidelity.short_term.paired_tests``; ``note`` says why a statistic is undefined.
    """
    from scipy import stats

    from fabric_jax.fidelity.short_term import paired_tests

    metrics = [m for m, _ in SHORT_TERM_METRICS] if metrics is None else list(metrics)
    _need(short_term, ["controller", "type_id", "seed"] + metrics, "repeated_measures_table")
    d = _units(short_term.assign(**{m: short_term[m].astype(float) for m in metrics}), metrics, "episode")
    ctrls = ordered(d.controller, CONTROLLERS)
    wide = {m: d.pivot_table(index=["type_id", "seed"], columns="controller", values=m).reindex(columns=ctrls)
            .dropna() for m in metrics}
    pairs = [(a, b) for i, a in enumerate(ctrls) for b in ctrls[i + 1:]]
    pt = {(a, b): paired_tests(d, a, b, metrics=metrics).set_index("metric") for a, b in pairs}
    rows = []
    for m in metrics:
        W = wide[m].to_numpy(float)
        n, k = W.shape
        row = {"metric": m, "n_units": n}
        for c, v in zip(ctrls, W.T):
            row[f"median_{c}"] = float(np.median(v)) if n else np.nan
            row[f"mean_{c}"] = float(np.mean(v)) if n else np.nan
        note = ""
        if k < 3 or n < 2:
            row.update(friedman_chi2=np.nan, friedman_p=np.nan, kendall_w=np.nan)
            note = "Friedman needs >= 3 controllers and >= 2 units"
        elif np.all(np.ptp(W, axis=1) == 0):
            row.update(friedman_chi2=0.0, friedman_p=1.0, kendall_w=0.0)
            note = "the controllers tie on every unit"
        else:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                res = stats.friedmanchisquare(*W.T)
            chi2 = float(res.statistic)
            row.update(friedman_chi2=chi2, friedman_p=float(res.pvalue),
                       kendall_w=float(np.clip(chi2 / (n * (k - 1)), 0.0, 1.0)))
        for a, b in pairs:
            r = pt[(a, b)].loc[m]
            row[f"p_{a}_vs_{b}"] = float(r.wilcoxon_p)
            row[f"rb_{a}_vs_{b}"] = float(r.rank_biserial)
        row["note"] = note
        rows.append(row)
    out = pd.DataFrame(rows)
    first = ["metric", "friedman_chi2", "friedman_p", "kendall_w", "n_units"]
    return out[first + [c for c in out.columns if c not in first and c != "note"] + ["note"]]


def _fmt_p(p: float) -> str:
    if not np.isfinite(p):
        return "n/a"
    return "p < 0.001" if p < 1e-3 else f"p = {p:.3f}"


@_with_fonts
def short_term(short_term: pd.DataFrame, metrics=None):
    """Box plots of proactive vs reactive vs alone per metric on the (type, seed) units, medians drawn
    as thick black lines and means as diamonds, each unit's three values joined by a faint line; the
    title gives the Friedman test with Kendall's W and the Wilcoxon signed-rank p (rank-biserial r) of
    proactive vs reactive.

    short_term: ``evaluate/short_term.parquet``; metrics: (column, label) pairs (default
    ``SHORT_TERM_METRICS``). Returns ``(Figure, repeated_measures_table DataFrame)``.
    """
    from matplotlib.collections import LineCollection

    metrics = SHORT_TERM_METRICS if metrics is None else tuple(metrics)
    names = [m for m, _ in metrics]
    table = repeated_measures_table(short_term, names)
    d = _units(short_term.assign(**{m: short_term[m].astype(float) for m in names}), names, "episode")
    ctrls = ordered(d.controller, CONTROLLERS)
    col = _colours(ctrls)
    ncols = 3
    nrows = int(np.ceil(len(metrics) / ncols))
    fig, axes = _figure(nrows, ncols, 4.8 * ncols, 3.9 * nrows + 0.8)
    for i, (m, label) in enumerate(metrics):
        ax = axes[i // ncols, i % ncols]
        wide = d.pivot_table(index=["type_id", "seed"], columns="controller", values=m).reindex(columns=ctrls)
        data = [wide[c].dropna().to_numpy(float) for c in ctrls]
        # each unit's values joined by a faint line: one collection, not one Line2D per unit
        xs = np.arange(1, len(ctrls) + 1, dtype=float)
        rows = wide.to_numpy(float)
        ax.add_collection(LineCollection([np.column_stack([xs, r]) for r in rows], colors="0.6", linewidths=0.5,
                                         alpha=0.35, zorder=1))
        bp = ax.boxplot(data, patch_artist=True, widths=0.6,
                        medianprops=dict(color="black", lw=2.4, zorder=4), zorder=2)
        ax.set_xticks(range(1, len(ctrls) + 1), ctrls)
        for patch, c in zip(bp["boxes"], ctrls):
            patch.set_facecolor(col[c])
            patch.set_alpha(0.45)
        means = [np.mean(v) if len(v) else np.nan for v in data]
        ax.scatter(range(1, len(ctrls) + 1), means, marker="D", color="white", edgecolors="black", s=30, zorder=5,
                   label="mean")
        if i == 0:
            ax.plot([], [], color="black", lw=2.4, label="median")
        r = table[table.metric == m].iloc[0]
        fr = (f"Friedman {_fmt_p(r.friedman_p)}, W = {r.kendall_w:.2f}" if np.isfinite(r.friedman_p)
              else "Friedman n/a")
        pr = ""
        if "p_proactive_vs_reactive" in r.index:
            pr = f"\npro. vs rea.: Wilcoxon {_fmt_p(r.p_proactive_vs_reactive)}, r = {r.rb_proactive_vs_reactive:+.2f}"
        ax.set_title(f"{label}\n{fr}{pr}", fontsize=10)
        ax.set_ylabel(label)
        ax.set_xlabel("controller")
        ax.grid(alpha=0.3, axis="y")
    # one key for every panel, below them (a per-panel "best" placement covered the data and cost a search)
    fig.legend(*axes[0, 0].get_legend_handles_labels(), loc="outside lower center", ncol=2, fontsize=9,
               frameon=False)
    for j in range(len(metrics), nrows * ncols):
        axes[j // ncols, j % ncols].set_visible(False)
    n_units = int(table.n_units.max()) if len(table) else 0
    fig.suptitle("Short-term adaptation: proactive A-POMDP vs reactive vs human alone\n"
                 f"(one point per (type, seed) unit, mean over its tasks; {n_units} units, the same under "
                 "every controller)")
    return fig, table


# --------------------------------------------------------------------------- everything

FIGURES = ("regret_curves", "regret_heuristics", "long_term", "type_belief", "why_policy", "state_belief",
           "library_heatmap", "library_pruning", "likelihood_matrix", "behaviour", "short_term")


def _names_by_id(df: pd.DataFrame, id_col: str, name_col: str) -> list:
    s = df.drop_duplicates(id_col).set_index(id_col)[name_col].sort_index()
    return [str(s.get(i, i)) for i in range(int(s.index.max()) + 1)]


def all_figures(run, window: int | None = None) -> tuple[dict, dict]:
    """Every figure of a ``RunTables`` (all tables loaded; ``steps`` optional: the state-belief figure).

    Returns ({name: Figure}, {name: DataFrame}) with the tables "regret_by_method" and
    "short_term_tests". Figures whose inputs the run lacks (an older evaluation without per-task
    scores, a single heuristic) are left out.
    """
    run.require("evaluation", "tasks", "library_report", "likelihood", "behaviour", "short_term")
    ev = run.evaluation
    with _fonts():
        figs = {"regret_curves": regret_curves(ev, window)}
        if set(ev.method) - set(MAIN_METHODS):
            figs["regret_heuristics"] = regret_heuristics(ev, window)
        figs["long_term"] = long_term(ev, window)
        if {"type_belief", "scores", "oracle_policy_id"} <= set(ev.columns):
            types = _names_by_id(run.performance, "type_id", "type") if run.performance is not None else None
            pols = _names_by_id(run.performance, "policy_id", "policy") if run.performance is not None else None
            figs["type_belief"] = type_belief(ev, types)
            figs["why_policy"] = why_policy(ev, pols)
        if getattr(run, "steps", None) is not None:
            figs["state_belief"] = state_belief(run.steps)
        figs.update({
            "library_heatmap": library_heatmap(run.tasks),
            "library_pruning": library_pruning(run.library_report),
            "likelihood_matrix": likelihood_matrix(run.likelihood),
            "behaviour": behaviour(run.behaviour),
        })
        figs["short_term"], tests = short_term(run.short_term)
    return figs, {"regret_by_method": regret_summary(ev), "short_term_tests": tests}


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
        ctrls = ordered(short_term.controller, CONTROLLERS)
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
