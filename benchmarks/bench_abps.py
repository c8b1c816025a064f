"""ABPS benchmark: library generation, training time of the ABPS models at a grid scale, and the
closed-loop goal metrics of issue 6.

Measures
- library generation (N candidates perturbed, solved by PBVI in one batch, evaluated, pruned,
  merged to K) wall time;
- training (rollouts of K policies x T types x n tasks + fitting both models): the first call
  (compile + run) and a second call (run only); ``--paper`` times the paper-scale grid
  20 x 16 x 90 (the library's entries tiled to 20; timing does not depend on which policies);
- the closed-loop evaluation (all methods, known types switching every n tasks, unknown
  types, a drifting human): after a switch, the tasks until ABPS-EI's mean utility is within
  10 % of the oracle's; mean regret of each method (direct rollouts and model-based);
- within-task switching against between-task selection on the same (subtask-by-subtask) engine.

Runs unchanged on CPU and GPU. Example (CPU, small):
    python benchmarks/bench_abps.py --candidates 16 --k 7 --train-tasks 24 --seeds 8 --out /tmp/bench_abps.json
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import json
import platform
import sys
import time

import jax
import numpy as np


def _t(f, *a, **kw):
    t = time.perf_counter()
    out = f(*a, **kw)
    jax.block_until_ready(jax.tree_util.tree_leaves(out[:2]) if isinstance(out, tuple) else out)
    return out, time.perf_counter() - t


def _tile_library(lib, n):
    """The library's entries repeated to n (for timing the paper-scale grid)."""
    from fabric_jax.abps.library import Library

    idx = np.arange(n) % lib.n_policies
    take = lambda tree: jax.tree_util.tree_map(lambda x: np.asarray(x)[idx], tree)  # noqa: E731
    names = tuple(f"{lib.names[i]}#{j}" for j, i in enumerate(idx))
    return Library(names=names, robot_policies=take(lib.robot_policies), models=take(lib.models),
                   policies=take(lib.policies), kinds=np.asarray(lib.kinds)[idx], obs_model=lib.obs_model,
                   report=lib.report)


def _method_summary(df):
    g = df.groupby("method")
    return {m: {"utility": float(d.utility.mean()), "regret": float(d.regret.mean()),
                "regret_sem": float(d.regret.std(ddof=1) / np.sqrt(len(d))),
                "regret_model": float(d.regret_model.mean()), "success_rate": float(d.success_rate.mean()),
                "policy_changes_per_task": float(d.policy_changed.mean())} for m, d in g}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", default="user_study", choices=("user_study", "simulation"))
    ap.add_argument("--candidates", type=int, default=16)
    ap.add_argument("--k", type=int, default=7)
    ap.add_argument("--eval-humans", type=int, default=16, help="random humans of the library's profile")
    ap.add_argument("--prune", type=float, default=0.25)
    ap.add_argument("--pbvi-beliefs", type=int, default=64)
    ap.add_argument("--pbvi-iter", type=int, default=60)
    ap.add_argument("--train-tasks", type=int, default=24)
    ap.add_argument("--max-steps", type=int, default=64)
    ap.add_argument("--paper", action="store_true", help="also time training at 20 x 16 x 90")
    ap.add_argument("--eval-tasks", type=int, default=30)
    ap.add_argument("--switch-every", type=int, default=10)
    ap.add_argument("--seeds", type=int, default=8)
    ap.add_argument("--hazard", type=float, default=0.1)
    ap.add_argument("--oracle", default="model", choices=("model", "rollouts"))
    ap.add_argument("--oracle-reps", type=int, default=4)
    ap.add_argument("--no-within", action="store_true", help="skip the within-task comparison")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default=None)
    a = ap.parse_args(argv)

    from fabric_jax.abps.evaluate import EVAL_METHODS, EvalScenario, evaluate, recovery_curve, tasks_to_within
    from fabric_jax.abps.library import generate_library
    from fabric_jax.abps.training import train_abps
    from fabric_jax.humans.model import known_types
    from fabric_jax.models.library import base_apomdp
    from fabric_jax.sim.rollout import Scenario
    from fabric_jax.solvers.pbvi import PBVIConfig

    dev = jax.devices()[0]
    res = {"benchmark": "abps", "date": datetime.datetime.now().isoformat(timespec="seconds"),
           "command": " ".join([sys.executable] + sys.argv), "device": dev.device_kind, "platform": dev.platform,
           "n_devices": jax.device_count(), "jax": jax.__version__, "host": platform.node(), "args": vars(a)}
    key = jax.random.key(a.seed)
    k_lib, k_tr, k_ev = jax.random.split(key, 3)
    sc = Scenario(max_steps=a.max_steps)
    kt = known_types()
    types, names = np.asarray(kt.traits), kt.names

    cfg = PBVIConfig(n_beliefs=a.pbvi_beliefs, n_alphas=a.pbvi_beliefs, max_iter=a.pbvi_iter)
    lib, t_lib = _t(generate_library, k_lib, base_apomdp(a.model), n_candidates=a.candidates,
                    n_eval_humans=a.eval_humans, eval_tasks=2, prune_fraction=a.prune, k=a.k, pbvi_config=cfg,
                    scenario=sc)
    res["library"] = {"seconds": t_lib, "names": list(lib.names), "n_candidates": a.candidates, "k": lib.n_policies}
    print(f"library: {lib.n_policies} entries {list(lib.names)} in {t_lib:.1f} s", flush=True)

    (perf, obs, tt), t1 = _t(train_abps, k_tr, lib, types, scenario=sc, n_tasks=a.train_tasks, type_names=names)
    (_, _, _), t2 = _t(train_abps, jax.random.fold_in(k_tr, 1), lib, types, scenario=sc, n_tasks=a.train_tasks,
                       type_names=names)
    grid = lib.n_policies * len(names) * a.train_tasks
    res["training"] = {"grid": [lib.n_policies, len(names), a.train_tasks], "first_s": t1, "second_s": t2,
                       "tasks_per_s": grid / t2}
    print(f"training {lib.n_policies}x{len(names)}x{a.train_tasks}: first {t1:.1f} s, second {t2:.2f} s "
          f"({grid / t2:.0f} tasks/s)", flush=True)
    mu = np.asarray(perf.mu)
    res["performance_model"] = {"mu": mu.round(2).tolist(), "sigma_mean": float(np.asarray(perf.sigma).mean()),
                                "best_policy_per_type": [lib.names[i] for i in mu.argmax(1)],
                                "oracle_gain_over_best_fixed": float(mu.max(1).mean() - mu.mean(0).max())}
    if a.paper:
        big = _tile_library(lib, 20)
        _, tp1 = _t(train_abps, k_tr, big, types, scenario=sc, n_tasks=90)
        _, tp2 = _t(train_abps, jax.random.fold_in(k_tr, 1), big, types, scenario=sc, n_tasks=90)
        res["training_paper"] = {"grid": [20, 16, 90], "first_s": tp1, "second_s": tp2}
        print(f"training 20x16x90: first {tp1:.1f} s, second {tp2:.2f} s", flush=True)

    base_cfg = EvalScenario(kind="known", n_tasks=a.eval_tasks, switch_every=a.switch_every, hazard=a.hazard,
                            oracle=a.oracle, oracle_reps=a.oracle_reps)
    res["evaluation"] = {}
    for kind in ("known", "unknown", "drift"):
        c = base_cfg.replace(kind=kind)
        df, te = _t(evaluate, k_ev, lib, perf, obs, types, names, c, EVAL_METHODS, a.seeds, sc)
        curve = recovery_curve(df, "ei")
        summ = _method_summary(df)
        r = {"seconds": te, "methods": summ, "ei_tasks_to_within_10pct": tasks_to_within(df, "ei", 0.1),
             "ei_recovery_curve": curve[["position", "utility", "oracle_utility", "ratio_gap"]].round(3).to_dict("list")}
        if kind == "known":
            d = df[df.method == "ei"].copy()
            d["segment"] = d.groupby("seed").switch.cumsum()
            d["position"] = d.groupby(["seed", "segment"]).cumcount()
            r["ei_belief_true_by_position"] = d.groupby("position").belief_true.mean().round(3).tolist()
            r["ei_policy_is_oracle_by_position"] = (
                d.merge(df[df.method == "oracle"][["seed", "task", "policy_id"]], on=["seed", "task"],
                        suffixes=("", "_oracle")).assign(hit=lambda x: x.policy_id == x.policy_id_oracle)
                .groupby("position").hit.mean().round(3).tolist())
        res["evaluation"][kind] = r
        print(f"[{kind}] {te:.1f} s; EI within 10% of oracle after {r['ei_tasks_to_within_10pct']} task(s)", flush=True)
        for m in EVAL_METHODS:
            s = summ[m]
            print(f"   {m:9s} utility {s['utility']:7.2f}  regret {s['regret']:7.2f} +- {s['regret_sem']:.2f}  "
                  f"regret_model {s['regret_model']:6.2f}  changes/task {s['policy_changes_per_task']:.2f}")
        print("   EI curve: " + " ".join(f"{u:.1f}/{o:.1f}" for u, o in zip(curve.utility, curve.oracle_utility)))

    if not a.no_within:
        out = {}
        for label, kw in (("between_segmented", dict(segmented=True)), ("within", dict(within_task=True))):
            c = base_cfg.replace(**kw)
            df, te = _t(evaluate, k_ev, lib, perf, obs, types, names, c, ("ei", "greedy", "fixed", "oracle"),
                        a.seeds, sc)
            out[label] = {"seconds": te, "methods": _method_summary(df),
                          "ei_tasks_to_within_10pct": tasks_to_within(df, "ei", 0.1)}
            print(f"[{label}] {te:.1f} s: " + ", ".join(
                f"{m} regret {v['regret']:.2f}" for m, v in out[label]["methods"].items()), flush=True)
        res["within_task"] = out

    if a.out:
        with open(a.out, "w") as f:
            json.dump(res, f, indent=1, default=float)
        print("wrote", a.out)
    return res


if __name__ == "__main__":
    main()
