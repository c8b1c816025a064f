"""The library stage's candidate evaluation at paper size (issue 19): depth, rounds and seconds per method.

experiment=paper's library stage rolls every entry (1,024 candidates + base + reactive) out against 64 random
humans for 2 tasks: 131k tasks. This script builds those entries as ``generate_library`` does (same keys:
perturb, one batched PBVI solve, the reactive entry) and evaluates them with each ``--methods``:

- ``seq``: ``rollout``, the pairs' tasks one after another (before issue 19's change; the stage's
  ``library.evaluation=sim``);
- ``sbs``: ``rollout_pairs_parallel``, the tasks side by side (``library.side_by_side=true``);
- ``event_mjx``: the MJX calibration rollout of base + reactive against the same humans, then every entry on
  the calibrated event backend (experiment=paper's ``library.evaluation=event_mjx``).

Counts (exact on any device; with ``--backend event`` the ticks are the event durations over the control
tick, the proxy BENCHMARKS.md uses for the MJX grid): rounds, dependent ticks (the sum over rounds of the
batch's longest decision step: what a vmapped while-loop runs one after another), dependent and executed
physics steps (x substeps), useful/executed. ``sbs`` also reports the same logs' sequential depth.
Seconds: compile and run apart where measurable (``--backend mjx`` on a GPU is the figure that counts).

  python benchmarks/bench_mjx_library.py --backend event --n-beliefs 16 --n-alphas 32 --max-iter 10   # CPU counts
  python benchmarks/bench_mjx_library.py --backend mjx --methods event_mjx,sbs --out lib.json           # GPU
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--candidates", type=int, default=1024)
    ap.add_argument("--humans", type=int, default=64)
    ap.add_argument("--tasks", type=int, default=2)
    ap.add_argument("--max-steps", type=int, default=64)
    ap.add_argument("--backend", choices=("event", "mjx"), default="mjx")
    ap.add_argument("--methods", default="seq,sbs,event_mjx")
    ap.add_argument("--n-beliefs", type=int, default=128)
    ap.add_argument("--n-alphas", type=int, default=256)
    ap.add_argument("--max-iter", type=int, default=200)
    ap.add_argument("--upper", default="sawtooth")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--calibration-exact", action="store_true",
                    help="event_mjx: the calibration's MJX tasks one after another (default: side by side in one "
                         "round, experiment=paper's library.calibration_one_round)")
    ap.add_argument("--out", default=None)
    a = ap.parse_args(argv)

    from fabric_jax.abps.library import evaluate_entries, mjx_calibrated_world, obs_model_of
    from fabric_jax.humans.model import sample_types
    from fabric_jax.models.library import user_study_apomdp
    from fabric_jax.models.perturb import perturb_batch
    from fabric_jax.sim import controllers as ctl
    from fabric_jax.sim.rollout import Scenario
    from fabric_jax.solvers.pbvi import PBVIConfig, solve_pomdp_batch

    methods = [m for m in a.methods.split(",") if m]
    bad = set(methods) - {"seq", "sbs", "event_mjx", "event"}
    if bad:
        ap.error(f"--methods: unknown {sorted(bad)} (expected seq, sbs, event_mjx, event)")
    out = dict(device=str(jax.devices()[0].device_kind), backend=a.backend, candidates=a.candidates,
               humans=a.humans, tasks=a.tasks, max_steps=a.max_steps, methods={})

    # the entries, as generate_library builds them (its key splits)
    base = jax.tree_util.tree_map(jnp.asarray, user_study_apomdp())
    k_pert, k_solve, k_hum, k_roll, _ = jax.random.split(jax.random.PRNGKey(a.seed), 5)
    t0 = time.perf_counter()
    cands = perturb_batch(k_pert, base, a.candidates, 50.0)
    allm = jax.tree_util.tree_map(lambda b, c: jnp.concatenate([b[None], c]), base, cands)
    pols = solve_pomdp_batch(allm, PBVIConfig(n_beliefs=a.n_beliefs, n_alphas=a.n_alphas, max_iter=a.max_iter,
                                              upper=a.upper), k_solve)
    jax.block_until_ready(pols.alphas)
    out["solve_s"] = time.perf_counter() - t0
    n_all = a.candidates + 1
    idx = np.r_[np.arange(n_all), 0]
    take = lambda tree: jax.tree_util.tree_map(lambda x: jnp.asarray(x)[idx], tree)  # noqa: E731
    kinds = np.full(n_all + 1, ctl.APOMDP, np.int32)
    kinds[-1] = ctl.REACTIVE
    rps = jax.vmap(ctl.make_robot_policy, in_axes=(0, 0, 0, None))(jnp.asarray(kinds), take(allm), take(pols),
                                                                   jnp.float32(8.0))
    humans = sample_types(k_hum, a.humans).traits
    sc = Scenario(n_tasks=a.tasks, max_steps=a.max_steps, backend=a.backend, obs_model=obs_model_of(user_study_apomdp()),
                  log_steps=False, log_poses=False)
    nsub = sc.scene.n_substeps
    print(f"entries {len(kinds)} x humans {a.humans} x tasks {a.tasks} = {len(kinds) * a.humans * a.tasks} tasks; "
          f"solve {out['solve_s']:.1f} s", flush=True)

    utils = {}
    for m in methods:
        rec: dict = {}
        t0 = time.perf_counter()
        if m == "event_mjx":
            named = jax.tree_util.tree_map(lambda x: x[np.array([0, len(kinds) - 1])], rps)
            csc = dataclasses.replace(sc, backend="mjx")
            tc = time.perf_counter()
            world, cal = mjx_calibrated_world(jax.random.fold_in(k_roll, 1), named, humans, csc,
                                              one_round=not a.calibration_exact)
            rec["calibration_s"] = time.perf_counter() - tc  # compile included
            # the MJX calibration run's depth: its tasks one after another, the pairs' longest step per decision
            rec["calibration_mjx"] = dict(cal, dependent_physics_steps=cal["dependent_ticks"] * nsub)
            te = time.perf_counter()
            u, info = evaluate_entries(k_roll, rps, humans, dataclasses.replace(sc, backend="event"), world)
            rec["event_eval_s"] = time.perf_counter() - te
        elif m == "event":  # the event backend in the setting's world, uncalibrated (the comparison's control)
            u, info = evaluate_entries(k_roll, rps, humans, dataclasses.replace(sc, backend="event"))
        else:
            u, info = evaluate_entries(k_roll, rps, humans, sc, side_by_side=(m == "sbs"))
        rec["seconds"] = time.perf_counter() - t0
        rec.update(info)
        utils[m] = u
        prof = u.mean(-1)
        rec["mean_utility"] = float(prof.mean())
        rec["entry_mean_utility"] = [round(float(x), 4) for x in prof.mean(1)]
        if "dependent_ticks" in rec:
            rec["dependent_physics_steps"] = rec["dependent_ticks"] * nsub
            rec["useful_over_executed"] = rec["useful_physics_steps"] / max(rec["executed_physics_steps"], 1)
            rec["sequential"]["dependent_physics_steps"] = rec["sequential"]["dependent_ticks"] * nsub
        out["methods"][m] = rec
        print(f"{m}: {rec['seconds']:.1f} s " + json.dumps({k: v for k, v in rec.items() if k not in (
            "round_s", "tasks_run", "entry_mean_utility")}), flush=True)
        if a.out:  # after every method: a run stopped by its time limit keeps what finished
            with open(a.out, "w") as f:
                json.dump(out, f, indent=1, default=float)
    if "seq" in utils and "sbs" in utils:
        out["seq_equals_sbs"] = bool(np.array_equal(utils["seq"], utils["sbs"]))
        print(f"seq == sbs utilities: {out['seq_equals_sbs']}", flush=True)
    ref = utils.get("seq", utils.get("sbs"))
    for m in ("event_mjx", "event"):
        if ref is None or m not in utils:
            continue
        from scipy.stats import spearmanr

        a_, b_ = ref.mean((1, 2)), utils[m].mean((1, 2))
        # the candidates the stage would prune (worst quarter by mean utility; rows 1..n are the candidates)
        n_prune = int(np.floor(0.25 * a.candidates))
        worst = lambda v: set(np.argsort(v[1:a.candidates + 1], kind="stable")[:n_prune].tolist())  # noqa: E731
        wa, wb = worst(a_), worst(b_)
        out[f"{m}_vs_{a.backend}"] = dict(
            spearman_mean_utility=float(spearmanr(a_, b_).statistic), mean_diff=float((b_ - a_).mean()),
            mean_abs_diff=float(np.abs(a_ - b_).mean()),
            profile_spearman=float(spearmanr(ref.mean(-1).ravel(), utils[m].mean(-1).ravel()).statistic),
            pruned_jaccard=len(wa & wb) / max(len(wa | wb), 1))
        print(f"{m} vs {a.backend} per-entry mean utility: {json.dumps(out[f'{m}_vs_{a.backend}'])}", flush=True)
    if a.out:
        with open(a.out, "w") as f:
            json.dump(out, f, indent=1, default=float)
    return out


if __name__ == "__main__":
    sys.exit(0 if main() else 1)
