"""Fidelity tables: ours vs the original side by side, every issue-14 target marked met or not.

- ``simulation_study_fidelity(key, study, env_params, n_seeds)``: roll the simulation study out under one setting
  and compare it with the shipped reference (``metrics.simulation_fidelity``);
- ``target_table(sim, user)``: one row per target: setting, metric, ours, original, op, threshold, met, note;
- ``per_type_table(sim)``: per type: TV distance (all and held-out cells), best policy (ours / original),
  mean performance (ours / original).
"""

from __future__ import annotations

import math

import numpy as np
import pandas as pd

from fabric_jax.fidelity.metrics import TARGETS_SIMULATION, sampling_floor, simulation_fidelity
from fabric_jax.fidelity.reference import reference_defects, reference_models
from fabric_jax.fidelity.short_term import TARGETS_USER_STUDY

__all__ = ["simulation_study_fidelity", "target_table", "per_type_table", "TARGET_COLUMNS", "SIM_NOTES"]

TARGET_COLUMNS = ("setting", "target", "metric", "ours", "original", "op", "threshold", "met", "note")

SIM_NOTES = {
    "tv_heldout": "mean TV distance of the per-(policy, type) 6-bit code histograms (task-weighted, as the original "
                  "built them, each task's first step recorded at the original recorder's rate), held-out cells",
    "spearman": "Spearman of the 10 x 14 performance means with mu_model",
    "reactive_best_types": "types for which the reactive model is the best policy",
    "base_minus_random": "base A-POMDP's mean performance minus random selection's (policies paired by common "
                         "random numbers)",
    "type_separation": "mean pairwise TV distance between type histograms (mean over policies)",
}


def simulation_study_fidelity(key, study, env_params, n_seeds: int = 1, run=None, fit_mask=None) -> dict:
    """``metrics.simulation_fidelity`` of a ``fabric_jax.sim.study.Study`` under one ``EnvParams`` setting.

    run: the study runner (default ``fabric_jax.sim.study.run_study``). Adds ``n_steps`` (valid decision steps
    per cell, (P, T) list), ``task_success`` (mean) and, with ``n_seeds`` >= 2, ``tv_floor``: the held-out TV that
    sampling alone puts between one of our cells and a reference of the ``.mat``'s 50 tasks per cell
    (``metrics.sampling_floor`` over the seeds' runs), what a perfect model would score; and the clean-cell figures
    (``tv_heldout_clean``, ...: the cells whose reference holds no defective task, ``reference.reference_defects``).
    """
    from fabric_jax.fidelity.calibration import first_step_rates, recorded_task_hists, summary_cells
    from fabric_jax.sim import study as st

    run = st.run_study if run is None else run
    s = run(key, study.robot_policies, study.humans, study.scenario, env_params, n_seeds=n_seeds)
    P, T = len(study.policy_names), len(study.type_names)
    q = first_step_rates(study.policy_names, np.asarray(study.robot_policies.kind))
    hist, mu = summary_cells(s, P, T, first_rate=q)
    clean = reference_defects().clean_mask(study.policy_names, study.type_names)
    out = simulation_fidelity(hist[0], mu[0], reference_models(), study.policy_names, study.type_names, fit_mask,
                              clean_mask=clean)
    steps = np.zeros(P * T)
    np.add.at(steps, np.asarray(s.policy_id) * T + np.asarray(s.type_id), np.asarray(s.n_steps, float)[0])
    out["n_steps"] = steps.reshape(P, T).tolist()
    out["task_success"] = float(np.asarray(s.task_success, float).mean())
    cell = np.asarray(s.policy_id) * T + np.asarray(s.type_id)
    th, n_rec = recorded_task_hists(s, q)
    th, n_rec = th[0], n_rec[0]
    rec = n_rec > 0
    if np.bincount(cell[rec], minlength=P * T).min() >= 2:  # the floor needs two runs (seeds) of every cell
        held = ~np.asarray(out["fit_mask"], bool)
        out["tv_floor"] = sampling_floor(th[rec], n_rec[rec], cell[rec], mask=held.ravel())["floor"]
    out["first_step_rates"] = q.tolist()
    out["histograms"] = hist[0]
    out["mu"] = mu[0]
    return out


def _num(x):
    if x is None:
        return math.nan
    try:
        return float(x)
    except (TypeError, ValueError):
        return math.nan


def target_table(sim: dict | None = None, user: dict | None = None) -> pd.DataFrame:
    """Rows of every target: ``sim`` from ``simulation_fidelity`` / ``simulation_study_fidelity``, ``user``
    from ``short_term.user_study_targets``. Columns ``TARGET_COLUMNS``."""
    rows = []
    if sim is not None:
        ref = {"tv_heldout": 0.0, "spearman": 1.0, "reactive_best_types": sim.get("ref_reactive_best_types"),
               "base_minus_random": sim.get("ref_base_minus_random"), "type_separation": sim.get("ref_type_separation")}
        for k, op, thr in TARGETS_SIMULATION:
            t = sim["targets"][k]
            note = SIM_NOTES[k]
            if k == "tv_heldout" and sim.get("tv_floor") is not None:
                note += (f"; sampling alone gives {_fmt(sim['tv_floor'])} against a reference of 50 tasks per cell "
                         "(what a perfect model would score)")
            if k == "tv_heldout" and sim.get("defective_cells"):
                bad = [c for c in sim["defective_cells"] if c[2] == "held-out"]
                note += (f"; {_fmt(sim['tv_heldout_clean'])} without the {len(bad)} held-out cell(s) whose reference "
                         "holds defective tasks of the original's run (" + ", ".join(f"{a} x {b}" for a, b, _ in bad)
                         + ")")
            rows.append(dict(setting="simulation_study", target=k, metric=k, ours=_num(t["value"]),
                             original=_num(ref[k]), op=op, threshold=float(thr), met=bool(t["met"]), note=note))
    if user is not None:
        desc = dict(TARGETS_USER_STUDY)
        for k, _ in TARGETS_USER_STUDY:
            if k not in user:
                continue
            t = user[k]
            extra = {kk: v for kk, v in t.items() if kk not in ("value", "met")}
            note = desc[k] + "; " + ", ".join(f"{kk}={_fmt(v)}" for kk, v in extra.items())
            rows.append(dict(setting="user_study", target=k, metric=k, ours=_num(t["value"]), original=math.nan,
                             op="", threshold=math.nan, met=bool(t["met"]), note=note))
    return pd.DataFrame(rows, columns=list(TARGET_COLUMNS))


def _fmt(v) -> str:
    x = _num(v)
    if math.isnan(x):
        return str(v)
    return f"{x:.3g}"


def per_type_table(sim: dict) -> pd.DataFrame:
    """One row per type of a ``simulation_fidelity`` result."""
    rows = [{k: v for k, v in d.items() if k not in ("mu", "ref_mu")} for d in sim["per_type"]]
    return pd.DataFrame(rows)
