"""What a reader of a run's report should see first: headline numbers, sanity checks, one sentence per figure.

- ``headline_table(evaluation, short_term)``: per scenario the proposed method's (EI) and each
  baseline's mean regret and utility with 95% intervals over seeds; the short-term controllers' means.
- ``sanity_checks(evaluation, export_excluded=None, fidelity=None)``: a list of ``Check``
  (name, ok, detail): negative mean regret, the oracle beaten, identical methods, a baseline beating
  the proposed method, policies the evaluation picked that the export drops, fidelity targets missed.
- ``interpretations(figures, tables, run)``: {figure name: one sentence} read from the tables.
"""

from __future__ import annotations

import dataclasses
from typing import Sequence

import numpy as np
import pandas as pd

from fabric_jax.analysis import figures as F

__all__ = ["Check", "headline_table", "sanity_checks", "interpretations"]


@dataclasses.dataclass(frozen=True)
class Check:
    """One sanity check: ``ok`` False = something a reader should look at (``detail`` says what)."""

    name: str
    ok: bool
    detail: str


def _fmt_ci(m, lo, hi) -> str:
    if not np.isfinite(m):
        return "n/a"
    return f"{m:.3g} [{lo:.3g}, {hi:.3g}]"


def headline_table(evaluation: pd.DataFrame, methods: Sequence[str] = F.MAIN_METHODS) -> pd.DataFrame:
    """One row per (scenario, method) of ``methods``: mean regret and mean utility per task with their
    95% t-intervals over seeds (strings "m [lo, hi]"), the model regret and the number of seeds."""
    s = F.regret_summary(evaluation)
    s = s[s.method.isin(methods)].copy()
    order = {m: i for i, m in enumerate(methods)}
    s["_o"] = s.method.map(order)
    s = s.sort_values(["scenario", "_o"], key=lambda c: c.map({k: i for i, k in enumerate(
        F.ordered(s.scenario, F.SCENARIO_ORDER))}) if c.name == "scenario" else c, kind="stable")
    out = pd.DataFrame({
        "scenario": s.scenario, "method": s.method.map(lambda m: F.METHOD_LABELS.get(m, m)),
        "regret (95% CI)": [_fmt_ci(*r) for r in zip(s.mean_regret, s.regret_ci_low, s.regret_ci_high)],
        "utility (95% CI)": [_fmt_ci(*r) for r in zip(s.mean_utility, s.utility_ci_low, s.utility_ci_high)],
    })
    if "mean_regret_model" in s.columns:
        out["model regret"] = s.mean_regret_model.map(lambda v: f"{v:.3g}")
    out["seeds"] = s.n_seeds.to_numpy()
    return out.reset_index(drop=True)


def sanity_checks(evaluation: pd.DataFrame, export_excluded: Sequence[str] | None = None,
                  fidelity: pd.DataFrame | None = None, tol: float = 1e-6) -> list[Check]:
    """Flags for what looks wrong in a run (see the module docstring); each check says what it found."""
    out = []
    per = evaluation.groupby(["scenario", "method"]).agg(regret=("regret", "mean"), utility=("utility", "mean"))
    neg = per[per.regret < -tol]
    out.append(Check("mean regret >= 0", neg.empty,
                     "every (scenario, method) has a mean regret >= 0" if neg.empty else
                     "negative mean regret: " + ", ".join(f"{sc}/{m} {r:.3g}" for (sc, m), r in neg.regret.items())
                     + " (the oracle is the best single library policy per human in hindsight; a method that "
                       "switches policies within a human's tasks can beat it, more easily with few seeds)"))
    beaten = []
    for sc, g in per.groupby(level="scenario"):
        g = g.droplevel("scenario")
        if "oracle" in g.index:
            beaten += [f"{sc}/{m} {u:.3g} > {g.utility['oracle']:.3g}" for m, u in g.utility.items()
                       if m != "oracle" and u > g.utility["oracle"] + tol]
    out.append(Check("the oracle is not beaten", not beaten,
                     "no method's mean utility exceeds the oracle's" if not beaten else "beaten: " + "; ".join(beaten)))
    same = F.identical_methods(evaluation)
    out.append(Check("methods differ", not same,
                     "every method made its own choices" if not same else
                     "identical picks and outcomes (one line hides the other; drawn offset): "
                     + "; ".join(f"{sc}: " + ", ".join(" = ".join(g) for g in gs) for sc, gs in same.items())))
    worse = []
    for sc, g in per.groupby(level="scenario"):
        g = g.droplevel("scenario")
        if F.PROPOSED not in g.index:
            continue
        worse += [f"{sc}: {b} {g.utility[b]:.3g} > {F.PROPOSED} {g.utility[F.PROPOSED]:.3g}" for b in F.BASELINES
                  if b in g.index and g.utility[b] > g.utility[F.PROPOSED] + tol]
    out.append(Check(f"the proposed method ({F.PROPOSED}) beats the baselines", not worse,
                     f"{F.PROPOSED}'s mean utility >= every baseline's in every scenario" if not worse else
                     "a baseline has a higher mean utility: " + "; ".join(worse)))
    if export_excluded is not None:
        picked = set(evaluation.loc[evaluation.method != "oracle", "policy"])
        dropped = sorted(set(export_excluded) & picked)
        dropped_methods = sorted(set(export_excluded) & set(evaluation.method))
        bad = dropped or dropped_methods
        out.append(Check("what was evaluated is exported", not bad,
                         "every policy the evaluation picked is in the export" if not bad else
                         f"the export drops {sorted(set(dropped) | set(dropped_methods))}, which the evaluation "
                         f"{'selected' if dropped else 'evaluated'} (the runtime cannot run it)"))
    if fidelity is not None and "met" in fidelity.columns and len(fidelity):
        miss = fidelity[~fidelity.met.astype(bool)]
        out.append(Check("fidelity targets met", miss.empty,
                         f"all {len(fidelity)} targets met" if miss.empty else
                         f"{len(miss)} of {len(fidelity)} missed: " + ", ".join(map(str, miss.target))))
    return out


def _row(summary: pd.DataFrame, sc: str, m: str):
    r = summary[(summary.scenario == sc) & (summary.method == m)]
    return None if r.empty else r.iloc[0]


def interpretations(figures: Sequence[str], tables: dict, run) -> dict:
    """{figure name: one sentence of interpretation} for the figures given, from the run's tables."""
    ev = run.evaluation
    rs = tables.get("regret_by_method")
    rs = F.regret_summary(ev) if rs is None else rs
    out = {}
    sc0 = F.ordered(ev.scenario, F.SCENARIO_ORDER)[0]
    ei = _row(rs, sc0, F.PROPOSED)
    base = rs[(rs.scenario == sc0) & rs.method.isin(F.BASELINES)]
    if ei is not None and len(base):
        best = base.sort_values("mean_regret").iloc[0]
        verdict = "below" if ei.mean_regret < best.mean_regret else "not below"
        out["regret_curves"] = (f"On the {sc0} scenario EI's mean regret per task is {ei.mean_regret:.3g} "
                                f"(95% CI {ei.regret_ci_low:.3g} to {ei.regret_ci_high:.3g}), {verdict} the best "
                                f"baseline ({best.method}: {best.mean_regret:.3g}); overlapping intervals mean the "
                                f"{int(ei.n_seeds)} seeds cannot separate them.")
    others = rs[(rs.scenario == sc0) & ~rs.method.isin(F.MAIN_METHODS)]
    if len(others):
        b = others.sort_values("mean_regret").iloc[0]
        out["regret_heuristics"] = (f"Among the other heuristics on the {sc0} scenario, {b.method} has the lowest "
                                    f"mean regret ({b.mean_regret:.3g}), against EI's "
                                    f"{ei.mean_regret if ei is not None else float('nan'):.3g}.")
    sr = ev[ev.method == F.PROPOSED] if F.PROPOSED in set(ev.method) else ev
    out["long_term"] = (f"EI's mean success rate over all scenarios is {sr.success_rate.mean():.2f} and it draws "
                        f"{sr.warnings.mean():.2f} warnings per task; a falling curve after a type switch is the cost "
                        "of re-identifying the human.")
    if "type_belief" in ev.columns and (ev.true_type >= 0).any():
        k = ev[(ev.method == F.PROPOSED) & (ev.true_type >= 0)] if F.PROPOSED in set(ev.method) else ev[ev.true_type >= 0]
        top = np.mean([int(np.argmax(b)) == int(t) for b, t in zip(k.type_belief, k.true_type)]) if len(k) else np.nan
        out["type_belief"] = (f"After a task EI's most likely type is the true one on {top:.0%} of the known-type "
                              f"tasks; its mean belief on the true type is {k.belief_true.mean():.2f} "
                              f"(uniform: {1 / len(k.type_belief.iloc[0]):.2f}).")
    if "oracle_policy_id" in ev.columns:
        d = ev[ev.method == F.PROPOSED] if F.PROPOSED in set(ev.method) else ev
        agree = float((d.policy_id == d.oracle_policy_id).mean())
        out["why_policy"] = (f"EI picks the oracle's policy on {agree:.0%} of all tasks; where the circle and the "
                             "cross differ, the model scored another policy higher than the one that did best.")
    if getattr(run, "steps", None) is not None:
        st = run.steps
        bcols = [c for c in st.columns if c.startswith("belief_")]
        if bcols:
            hit = float((st[bcols].to_numpy().argmax(1) == st.true_state.to_numpy()).mean())
            out["state_belief"] = (f"Over all {len(st)} logged steps the robot's most likely state is the true "
                                   f"state {hit:.0%} of the time.")
    if run.tasks is not None:
        g = run.tasks.groupby(["policy_id", "type_id"]).utility.mean().unstack()
        n_best = g.idxmax().nunique()
        out["library_heatmap"] = (f"{n_best} of the {g.shape[0]} library policies are the best for at least one "
                                  "type: the more, the more ABPS has to choose from.")
    if run.library_report is not None:
        r = run.library_report
        out["library_pruning"] = (f"Of {len(r)} candidates {int(r.pruned.sum())} were pruned for low utility and "
                                  f"{int(r.kept.sum())} kept; each cluster (cN) keeps its medoid only.")
    if run.likelihood is not None:
        own = run.likelihood[run.likelihood.true_type == run.likelihood.model_type]
        out["likelihood_matrix"] = (f"Each type's own model ranks first for {(own['rank'] == 1).mean():.0%} of the "
                                    "types: the types are told apart by their behaviour.")
    if run.behaviour is not None:
        b = run.behaviour
        hi = b.sort_values("success_rate").iloc[-1]
        out["behaviour"] = (f"Working alone, success ranges from {b.success_rate.min():.2f} to "
                            f"{b.success_rate.max():.2f} (best: {F.readable_type_name(hi['name'])}).")
    t = tables.get("short_term_tests")
    if t is not None and len(t):
        r = t.set_index("metric")
        bits = []
        for m in ("task_success", "efficiency", "warnings"):
            if m in r.index and "p_proactive_vs_reactive" in r.columns:
                x = r.loc[m]
                bits.append(f"{m} {x.mean_proactive:.2f} vs {x.mean_reactive:.2f} (Wilcoxon "
                            f"{F._fmt_p(x.p_proactive_vs_reactive)})")
        out["short_term"] = "Proactive vs reactive, paired on (type, seed): " + "; ".join(bits) + "."
    fid = tables.get("fidelity")
    if fid is not None and len(fid) and "met" in fid.columns:
        out["fidelity"] = f"{int(fid.met.sum())} of {len(fid)} fidelity targets are met (table below)."
    return {k: v for k, v in out.items() if k in set(figures)}
