"""Which human action model explains the original simulation study's logged human actions (issue 14)?

The original's simulated humans planned online (DESPOT over their POMDPX type); ours act on action values of the
same tables: ``humans.model.HumanConfig`` with ``horizon`` 0 (the solved Q) or an H-step lookahead from a leaf
value (``leaf``), a softmax at ``temperature`` and ``epsilon`` uniform noise. This scores each candidate by the
mean log-likelihood per action of the 27,592 actions the original logged (``fidelity.human_actions``), fitted on
the fit half of the (policy, type) cells (``fidelity.metrics.cell_split``) and reported on the held-out half.
Also: a temperature per type on the best structure (10 more parameters), the per-(type, state) empirical
frequencies (the ceiling of any state-based model) and uniform choice; and humans acting on a belief
(``HumanConfig.belief_weight``: 1 - w on the known state, w on their own model's prediction, as the original's
DESPOT humans' particle filter kept 0.4 off it), scored on the logged sequences (``fidelity.human_actions.
sequence_loglik``; their action depends on their history, which the per-state counts cannot score).

    python benchmarks/bench_human_likelihood.py [--out benchmarks/results/human_likelihood_cpu_<date>.json]
    python benchmarks/bench_human_likelihood.py --raw-dir DIR --write   # rebuild the shipped counts and sequences

``--raw-dir``: a folder of the original's ``raw_data.csv`` files (one per ``exp4_parts/<part>/``, named e.g.
``<part>.csv`` or ``<part>/raw_data.csv``), e.g. extracted from github:cangorur/human_robot_collaboration
(code/results/exp4_training/exp4_parts). CPU, a few seconds per horizon.
"""

from __future__ import annotations

import argparse
import csv
import datetime
import json
import os
import platform
import time
from pathlib import Path

import numpy as np

TEMPERATURES = (0.5, 1.0, 1.5, 2.0, 2.5, 3.0, 4.0)
EPSILONS = (0.0, 0.01, 0.02, 0.05, 0.1)
HORIZONS = (0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 12, 15, 20, 30)
LEAVES = ("random", "zero")
BELIEF_WEIGHTS = (0.2, 0.25, 0.3, 0.35, 0.4, 0.6)
BELIEF_HORIZONS = (5, 6, 7, 8, 10)
BELIEF_TEMPERATURES = (0.9, 1.0, 1.1, 1.25, 1.5, 2.0)


def parse_raw_sequences(raw_dir: Path):
    """The human actions in the original's per-step logs, in order: a list of (policy, type, [(s, a), ...]) per task.

    A HUMAN row gives the action (``taken_action``, an index in the type's action list) and the state it was
    taken in (``belief_state``; the human knows its state: it equals ``real_state`` in 99.3 % of the rows); the
    row logged again after a task's end with the same ``action_taken_time`` is the same action and is counted
    once. The cell is the task's MANAGER row's ``robot_model`` and the row's ``human_model``.
    """
    from fabric_jax.humans.spec import HUMAN_STATES
    from fabric_jax.sim.study import SIM_POLICIES, SIM_TYPES

    files = sorted(list(raw_dir.glob("*.csv")) + list(raw_dir.glob("*/raw_data.csv")))
    if not files:
        raise FileNotFoundError(f"{raw_dir}: no *.csv or */raw_data.csv")
    tasks = []
    strip = lambda x: x.strip("\"'")  # noqa: E731
    for f in files:
        with open(f, newline="") as fh:
            rows = list(csv.reader(fh))
        if not rows:
            continue
        col = {name: i for i, name in reversed(list(enumerate(rows[0])))}  # first of repeated names
        need = ("task_id", "who_reports", "human_model", "taken_action", "belief_state", "robot_model")
        missing = [k for k in need if k not in col]
        if missing:
            raise ValueError(f"{f}: columns {missing} missing")
        t_secs = rows[0].index("action_taken_time") + 1  # its secs, nsecs follow
        policy, last, cur = None, None, None
        for n, r in enumerate(rows[1:], 2):
            who = strip(r[col["who_reports"]])
            if who == "MANAGER":
                policy, last = strip(r[col["robot_model"]]).replace(".pomdpx", ""), None
            if who != "HUMAN":
                continue
            key = (r[col["task_id"]], r[t_secs], r[t_secs + 1])
            if key == last:
                continue
            last = key
            typ = strip(r[col["human_model"]]).replace(".POMDPx", "")
            state = strip(r[col["belief_state"]])
            try:
                i, j, s = SIM_POLICIES.index(policy), SIM_TYPES.index(typ), HUMAN_STATES.index(state)
                a = int(strip(r[col["taken_action"]]))
            except ValueError as e:
                raise ValueError(f"{f}:{n}: policy {policy!r} type {typ!r} state {state!r}: {e}") from None
            if cur is None or cur[0] != (f, r[col["task_id"]]):
                cur = ((f, r[col["task_id"]]), i, j, [])
                tasks.append(cur)
            cur[3].append((s, a))
    return [(i, j, sa) for _, i, j, sa in tasks]


def sequences_object(tasks):
    """``fidelity.human_actions.HumanActionSequences`` of parsed tasks (via its file format)."""
    import tempfile

    from fabric_jax.fidelity.human_actions import load_human_action_sequences

    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / "seq.json"
        write_sequences(tasks, p)
        return load_human_action_sequences(p)


def parse_raw_logs(raw_dir: Path):
    """Counts (14, 10, S, A) of the human actions in the original's per-step logs (``parse_raw_sequences``)."""
    return sequences_object(parse_raw_sequences(raw_dir)).counts()


_SOURCE = ("cangorur/human_robot_collaboration (GPL-3.0), code/results/exp4_training/exp4_parts/*/raw_data.csv: "
           "HUMAN rows, one per action (the repeat after a task's end dropped)")


def write_sequences(tasks, out: Path):
    from fabric_jax.humans.spec import HUMAN_ACTIONS, HUMAN_STATES
    from fabric_jax.sim.study import SIM_POLICIES, SIM_TYPES

    rows = [[int(i), int(j)] + [int(x) for sa in seq for x in sa] for i, j, seq in tasks]
    doc = dict(source=_SOURCE + "; one row per task: [policy, type, state, action, state, action, ...]",
               tasks=rows, policy_names=list(SIM_POLICIES), type_names=list(SIM_TYPES),
               state_names=list(HUMAN_STATES), action_names=list(HUMAN_ACTIONS))
    out.write_text(json.dumps(doc, separators=(",", ":")) + "\n")


def write_counts(counts, out: Path):
    from fabric_jax.humans.spec import HUMAN_ACTIONS, HUMAN_STATES
    from fabric_jax.sim.study import SIM_POLICIES, SIM_TYPES

    doc = dict(source=_SOURCE, counts=counts.tolist(), policy_names=list(SIM_POLICIES), type_names=list(SIM_TYPES),
               state_names=list(HUMAN_STATES), action_names=list(HUMAN_ACTIONS))
    out.write_text(json.dumps(doc, separators=(",", ":")) + "\n")


def planning_q(horizon: int, leaf: str):
    """Q (n_types, A, S) of the simulation types under the study's humans with this horizon and leaf."""
    from fabric_jax.abps.library import types_from_files
    from fabric_jax.humans.model import make_params_batch
    from fabric_jax.sim.study import simulation_files, simulation_human_config

    _, tf = simulation_files()
    humans, _ = types_from_files(tf)
    hc = simulation_human_config(horizon=horizon, leaf=leaf)
    return np.asarray(make_params_batch(humans, config=hc).Q)


def executed(Q, temperature, epsilon):
    import jax

    from fabric_jax.humans.model import MC_SAMPLER_RULES, action_probs, executed_action_probs

    pi = jax.vmap(lambda q: action_probs(q, temperature, epsilon))(Q)
    return np.asarray(executed_action_probs(pi, MC_SAMPLER_RULES), np.float64)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--raw-dir", type=Path, default=None)
    ap.add_argument("--write", action="store_true", help="with --raw-dir: overwrite the shipped counts and sequences")
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args()

    from fabric_jax.fidelity.human_actions import (HUMAN_ACTIONS_FILE, HUMAN_SEQUENCES_FILE, action_loglik,
                                                   human_action_counts, human_action_sequences, sequence_loglik)
    from fabric_jax.fidelity.metrics import cell_split

    if args.raw_dir is not None:
        tasks = parse_raw_sequences(args.raw_dir)
        seqs = sequences_object(tasks)
        counts = seqs.counts()
        print(f"parsed {counts.sum()} actions in {len(tasks)} tasks from {args.raw_dir}")
        if args.write:
            data = Path(__file__).resolve().parents[1] / "fabric_jax" / "fidelity" / "data"
            write_counts(counts, data / HUMAN_ACTIONS_FILE)
            write_sequences(tasks, data / HUMAN_SEQUENCES_FILE)
            print(f"wrote {data / HUMAN_ACTIONS_FILE}, {data / HUMAN_SEQUENCES_FILE}")
    else:
        counts = human_action_counts().counts
        seqs = human_action_sequences()
    fit = cell_split(counts.shape[0], counts.shape[1])
    held = ~fit
    t0, c0 = time.time(), time.process_time()
    rows = []
    qs = {}
    for leaf in LEAVES:
        for H in HORIZONS:
            if H == 0 and leaf != LEAVES[0]:
                continue
            Q = qs[(H, leaf)] = planning_q(H, leaf)
            for tau in TEMPERATURES:
                for eps in EPSILONS:
                    pi = executed(Q, tau, eps)
                    rows.append(dict(horizon=H, leaf=leaf if H else "-", temperature=tau, epsilon=eps,
                                     fit=action_loglik(pi, counts, fit), heldout=action_loglik(pi, counts, held),
                                     all=action_loglik(pi, counts)))
    rows.sort(key=lambda r: -r["fit"])
    best = rows[0]
    best_inf = max((r for r in rows if r["horizon"] == 0), key=lambda r: r["fit"])
    base = next(r for r in rows if r["horizon"] == 0 and r["temperature"] == 1.0 and r["epsilon"] == 0.05)
    # a temperature per type on the best structure
    Q = qs[(best["horizon"], best["leaf"] if best["horizon"] else LEAVES[0])]
    per_tau = []
    pi_t = np.zeros(counts.shape[1:], np.float64)
    for j in range(counts.shape[1]):
        one = np.zeros_like(counts)
        one[:, j] = counts[:, j]
        sc = [(action_loglik(executed(Q, t, best["epsilon"]), one, fit), t) for t in TEMPERATURES]
        t = max(sc)[1]
        per_tau.append(t)
        pi_t[j] = executed(Q, t, best["epsilon"])[j]
    per_type = dict(temperatures=per_tau, fit=action_loglik(pi_t, counts, fit),
                    heldout=action_loglik(pi_t, counts, held))
    # humans acting on a belief (HumanConfig.belief_weight; 0.4 is the original's DESPOT filter's constant): their
    # action depends on their history, so they are scored on the whole sequences
    from fabric_jax.abps.library import types_from_files
    from fabric_jax.sim.study import simulation_files

    T_own = np.asarray(types_from_files(simulation_files()[1])[0].T)
    brows = []
    for w in BELIEF_WEIGHTS:
        for H in BELIEF_HORIZONS:
            Q = qs.get((H, LEAVES[0]))
            Q = planning_q(H, LEAVES[0]) if Q is None else Q
            for tau in BELIEF_TEMPERATURES:
                for eps in (0.0, 0.01):
                    brows.append(dict(belief_weight=w, horizon=H, leaf=LEAVES[0], temperature=tau, epsilon=eps,
                                      fit=sequence_loglik(Q, T_own, tau, eps, w, seqs, fit),
                                      heldout=sequence_loglik(Q, T_own, tau, eps, w, seqs, held)))
    brows.sort(key=lambda r: -r["fit"])
    belief = dict(best=brows[0], best_original_weight=next(r for r in brows if r["belief_weight"] == 0.4),
                  best_per_weight={str(w): next(r for r in brows if r["belief_weight"] == w) for w in BELIEF_WEIGHTS},
                  state_only_on_sequences=dict(best, fit_seq=sequence_loglik(
                      qs[(best["horizon"], best["leaf"] if best["horizon"] else LEAVES[0])], T_own, best["temperature"],
                      best["epsilon"], 0.0, seqs, fit)), rows=brows)
    tot = counts.sum(0).astype(np.float64)
    emp = tot / np.maximum(tot.sum(-1, keepdims=True), 1)
    emp = np.where(tot.sum(-1, keepdims=True) > 0, emp, 1.0 / counts.shape[-1])
    doc = dict(date=datetime.date.today().isoformat(), host=platform.node(), cpu_count=os.cpu_count(),
               loadavg=os.getloadavg(), wall_s=time.time() - t0, cpu_s=time.process_time() - c0,
               n_actions=int(counts.sum()), n_fit=int((counts * fit[:, :, None, None]).sum()),
               best=best, best_infinite_horizon=best_inf, shipped_before=base, per_type_temperature=per_type,
               belief=belief,
               empirical_per_type_state=action_loglik(emp, counts),
               uniform=action_loglik(np.full(counts.shape[1:], 1.0 / counts.shape[-1]), counts), top=rows[:20],
               all_rows=rows)
    for k in ("best", "best_infinite_horizon", "shipped_before", "per_type_temperature"):
        print(k, json.dumps(doc[k]))
    for k in ("best", "best_original_weight", "best_per_weight"):
        print("belief", k, json.dumps(belief[k]))
    print("empirical (ceiling)", round(doc["empirical_per_type_state"], 4), "uniform", round(doc["uniform"], 4))
    print("top 8:")
    for r in rows[:8]:
        print(" ", json.dumps(r))
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(doc, indent=1) + "\n")
        print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
