"""The paper's training grid with the MJX backend: wall time and where the physics steps go.

    python benchmarks/bench_mjx_grid.py [--policies 20] [--types 16] [--tasks 90] [--max-steps 64]
        [--mode parallel|sequential|both] [--unroll 1] [--substeps N --timestep DT] [--solver CG] [--alphas 200]
        [--contact mujoco|matched] [--compare-scene [--reference-tasks ref.npz]] [--no-warm] [--out results.json]

Policies and types as ``bench_physics.py --grid``: 18 A-POMDP entries (alpha sets of --alphas
vectors, no solve) + reactive + no robot (a smaller --policies keeps reactive and no robot
beside the first A-POMDP entries), the 16 corner types
(the first --types), task rules cycled over the 29 user-study tasks, the default scene and the
user study's default world (``as_env_params``), ``log_steps=False``.

Modes: ``sequential`` = ``rollout_pairs`` (a scan over the tasks of each pair, the human's history
carried); ``parallel`` = ``mjx_backend.rollout_pairs_parallel`` (every task side by side, rounds to
the fixed point of the histories: the same logs). ``both`` runs both and checks that they agree
(task outcomes, utilities and 6-bit code histograms equal).

Prints, per mode, the headline ``MJX paper grid (<card>): <s> s, <tasks/s> tasks/s, <date>`` (the
warm run: every program compiled by the first run; the parallel mode skips it when the first run
took more than --warm-if-under s and reports the first run less its ahead-of-time compiles;
``--no-warm``: the first run, marked so) and the counts: decisions per task, control ticks per decision (needed by
each pair's step vs executed by the batch's while-loop), physics substeps per tick, sequential
depth (dependent physics steps per task), the ratio of useful to executed physics steps, and the
parallel mode's rounds (tasks run and settled per round, and the device time per dependent physics
step of each round: its wall time over its sequential depth, the latency floor a round pays). JSON to --out.

``--compare-scene`` (parallel mode): the same grid, keys and rounds also in the paper physics (10 x 0.01 s, the
same solver, MuJoCo's contact) and the ABPS models of both compared: per (policy, type) cell the paired
difference of the task utilities (task k of a pair has the same key in both) in units of its standard error,
pooled over every task, and task success and decisions per task likewise (``paired_agreement``). The per-task
outcomes of both scenes go to ``<out>_tasks.npz``; ``--reference-tasks`` reads the reference's from such a file (the
same grid, keys and rounds) instead of running it again.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import json
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))


def _card(dev) -> str:
    kind = dev.device_kind
    for name in ("H100", "H200", "A100"):
        if name in kind:
            return name
    return "CPU" if dev.platform == "cpu" else kind


def _counts(info, tasks, steps, n_substeps, n_tasks):
    valid = np.asarray(steps.valid)
    n_dec = int(valid.sum())
    n_items = int(np.prod(valid.shape[:2]))
    ex_rounds = info["executed_ticks_per_round"]
    max_steps = valid.shape[-1]
    return dict(
        decisions_per_task=n_dec / n_items,
        ticks_per_decision_needed=info["useful_ticks"] / max(n_dec, 1),
        # the while-loop's trip count per decision step of the sequential chain (the tasks of a pair
        # one after another: n_tasks x max_steps decision steps; side by side: rounds x max_steps)
        ticks_per_decision_executed=info["dependent_ticks"] / (
            (n_tasks if len(ex_rounds) == 1 and info.get("tasks_run") is None else len(ex_rounds)) * max_steps),
        substeps_per_tick=n_substeps,
        dependent_physics_steps_per_task=info["dependent_ticks"] * n_substeps / n_tasks,
        dependent_ticks=info["dependent_ticks"],
        useful_physics_steps=info["useful_physics_steps"],
        executed_physics_steps=info["executed_physics_steps"],
        useful_over_executed=info["useful_physics_steps"] / max(info["executed_physics_steps"], 1),
        rounds=info["rounds"], tasks_run_per_round=info.get("tasks_run", [n_items]),
        settled_after_round=info.get("settled"),
        max_task_ticks_per_round=info.get("max_task_ticks"),
        # device time per dependent physics step of each round (its wall time over its depth)
        ms_per_dependent_substep=[1e3 * s / max(e * n_substeps, 1) for s, e in zip(info["round_s"], ex_rounds)]
        if info.get("round_s") else None,
        widths=info.get("widths", [valid.shape[0]]),
        task_success=float(np.asarray(tasks.task_success).mean()),
        mean_utility=float(np.asarray(tasks.utility).mean()),
        truncated=float(np.asarray(tasks.truncated).mean()))


def models_agreement(s0, t0, s1, t1, n_pol, n_typ, n_tasks) -> dict:
    """How ABPS models fitted from two runs of the grid differ: per (policy, type) cell the utility means'
    difference in units of its standard error (the exact run's spread over the cell's tasks), the code-6
    histograms' total-variation distance, and the fraction of tasks whose logs differ."""
    u0 = np.asarray(t0.utility, np.float64).reshape(n_pol, n_typ, n_tasks)
    u1 = np.asarray(t1.utility, np.float64).reshape(n_pol, n_typ, n_tasks)
    se = np.maximum(u0.std(-1, ddof=1), 1e-9) / np.sqrt(n_tasks)
    z = (u1.mean(-1) - u0.mean(-1)) / se

    def hist(s):
        c = np.where(np.asarray(s.valid), np.asarray(s.code6), -1).reshape(n_pol, n_typ, -1)
        h = np.stack([(c == k).sum(-1) for k in range(64)], -1).astype(np.float64)
        return h / np.maximum(h.sum(-1, keepdims=True), 1)

    tv = 0.5 * np.abs(hist(s0) - hist(s1)).sum(-1)
    differ = ~np.isclose(np.asarray(t0.utility), np.asarray(t1.utility))
    best0, best1 = u0.mean(-1).argmax(0), u1.mean(-1).argmax(0)
    return dict(tasks_differing=float(differ.mean()), mean_abs_z=float(np.abs(z).mean()), max_abs_z=float(np.abs(z).max()),
                mean_z=float(z.mean()), code6_tv_mean=float(tv.mean()), code6_tv_max=float(tv.max()),
                best_policy_same=float((best0 == best1).mean()))


def _rounded(tree, nd=4):
    if isinstance(tree, dict):
        return {k: _rounded(v, nd) for k, v in tree.items()}
    return round(tree, nd) if isinstance(tree, float) else tree


_TASK_FIELDS = ("utility", "task_success", "n_steps")


def paired_agreement(t0, t1, n_pol, n_typ, n_tasks) -> dict:
    """Task outcomes of two scenes run with the same keys (``t0`` the reference; dicts of ``_TASK_FIELDS`` arrays,
    pairs x tasks): per (policy, type) cell the mean
    of the paired differences over its tasks in units of their standard error (z ~ N(0, 1) where the scenes'
    outcome distributions agree), the same pooled over every task, for the utility, task success and decisions
    per task; and the fraction of tasks whose utility differs at all."""
    out = {}
    for name in _TASK_FIELDS:
        a = np.asarray(t0[name], np.float64).reshape(n_pol, n_typ, n_tasks)
        b = np.asarray(t1[name], np.float64).reshape(n_pol, n_typ, n_tasks)
        d = b - a
        se = d.std(-1, ddof=1) / np.sqrt(n_tasks)
        z = np.where(se > 0, d.mean(-1) / np.maximum(se, 1e-12), 0.0)
        flat = d.reshape(-1)
        se_all = flat.std(ddof=1) / np.sqrt(flat.size)
        out[name] = dict(ref_mean=float(a.mean()), new_mean=float(b.mean()), mean_diff=float(flat.mean()),
                         pooled_z=float(flat.mean() / se_all) if se_all > 0 else 0.0,
                         cell_mean_abs_z=float(np.abs(z).mean()), cell_max_abs_z=float(np.abs(z).max()),
                         cell_mean_z=float(z.mean()))
    out["tasks_differing"] = float((~np.isclose(np.asarray(t0["utility"]), np.asarray(t1["utility"]))).mean())
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--policies", type=int, default=20)
    ap.add_argument("--types", type=int, default=16)
    ap.add_argument("--tasks", type=int, default=90)
    ap.add_argument("--max-steps", type=int, default=64)
    ap.add_argument("--alphas", type=int, default=200)
    ap.add_argument("--unroll", type=int, default=1, help="SceneConfig.substep_unroll")
    ap.add_argument("--substeps", type=int, default=None,
                    help="SceneConfig.n_substeps (with --timestep: the control tick stays 0.1 s; default the scene's)")
    ap.add_argument("--timestep", type=float, default=None, help="SceneConfig.timestep (default the scene's)")
    ap.add_argument("--solver", choices=("Newton", "CG"), default=None,
                    help="SceneConfig.solver, MuJoCo's constraint solver (default the scene's)")
    ap.add_argument("--contact", choices=("mujoco", "matched"), default=None,
                    help="SceneConfig.contact: the cube-table contact's parameters (matched: fitted for 0.02 s steps)")
    ap.add_argument("--compare-scene", action="store_true",
                    help="parallel mode: also run the paper physics (10 x 0.01 s, same solver, MuJoCo's contact) "
                         "with the same keys and rounds and compare the task outcomes (paired_agreement)")
    ap.add_argument("--reference-tasks", default=None,
                    help="with --compare-scene: the reference's per-task outcomes from an earlier run's _tasks.npz")
    ap.add_argument("--mode", default="parallel", choices=("parallel", "sequential", "both"))
    ap.add_argument("--small-fraction", type=float, default=0.125, help="rerun width of the parallel mode")
    ap.add_argument("--no-warm", action="store_true", help="one run only (the parallel mode reports it less its compiles)")
    ap.add_argument("--warm-if-under", type=float, default=60.0,
                    help="parallel mode: run a second (warm) time only if the first took at most this many s "
                         "besides compiling (else the headline is the first run less its compile)")
    ap.add_argument("--max-rounds", type=int, default=None,
                    help="parallel mode: at most this many rounds; tasks unsettled then keep their latest run "
                         "(their history the last round implied: the logs agree with the exact run statistically)")
    ap.add_argument("--compare-exact", action="store_true",
                    help="with --max-rounds: also run to the fixed point and compare the ABPS models fitted from each")
    ap.add_argument("--backend", choices=("mjx", "event"), default="mjx",
                    help="event: the same rounds on the event backend (CPU statistics of the rounds, no physics)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)

    import jax

    from bench_physics import library
    from fabric_jax.humans.model import known_types
    from fabric_jax.sim.mjx_backend import rollout_pairs_parallel, sequential_tick_counts
    from fabric_jax.sim.rollout import Scenario, pair_grid, rollout_pairs
    from fabric_jax.sim.scene import SceneConfig

    if not 1 <= args.policies <= 20 or not 1 <= args.types <= 16:
        ap.error("--policies must be in 1..20 and --types in 1..16")
    dev = jax.devices()[0]
    card = _card(dev)
    extra = {k: v for k, v in (("n_substeps", args.substeps), ("timestep", args.timestep),
                               ("solver", args.solver), ("contact", args.contact)) if v is not None}
    scene = SceneConfig(substep_unroll=args.unroll, **extra)
    sc = Scenario(n_tasks=args.tasks, max_steps=args.max_steps, backend=args.backend, scene=scene, log_steps=False,
                  log_poses=False, task_ids=tuple(range(29)))
    lib = library(18, args.alphas)
    # a smaller grid keeps the reactive and no-robot entries (the last two) beside A-POMDP ones
    keep = np.arange(20) if args.policies == 20 else (
        np.r_[np.arange(args.policies - 2), 18, 19] if args.policies >= 3 else np.arange(args.policies))
    lib = jax.tree_util.tree_map(lambda x: x[keep], lib)
    types = known_types().traits[: args.types]
    pid, tid, _ = pair_grid(args.policies, args.types)
    n_tasks_total = len(pid) * args.tasks
    date = datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")
    res = {"benchmark": "bench_mjx_grid", "date": date, "card": card, "device": str(dev),
           "device_kind": dev.device_kind, "jax": jax.__version__, "load_avg": os.getloadavg(),
           "command": " ".join([os.path.basename(sys.executable)] + sys.argv), "grid": [args.policies, args.types,
                                                                                    args.tasks],
           "max_steps": args.max_steps, "scene": dataclasses.asdict(scene), "modes": {}}
    key = jax.random.key(args.seed)
    outs = {}

    rounds = {} if args.max_rounds is None else dict(max_rounds=args.max_rounds, check_fixed_point=False)

    def run(mode, **kw):
        if mode == "parallel":
            s, t, info = rollout_pairs_parallel(key, lib, types, pid, tid, kw.get("sc", sc),
                                                small_fraction=args.small_fraction,
                                                verbose=True, **(rounds if not kw.get("exact") else {}))
            return s, t, info
        steps, tasks = rollout_pairs(key, lib, types, pid, tid, dataclasses.replace(sc, log_steps=True))
        steps, tasks = jax.block_until_ready((steps, tasks))
        steps = jax.tree_util.tree_map(np.asarray, steps)
        return steps, jax.tree_util.tree_map(np.asarray, tasks), sequential_tick_counts(
            steps, scene.control_dt, scene.n_substeps)

    for mode in (("sequential", "parallel") if args.mode == "both" else (args.mode,)):
        t0 = time.perf_counter()
        steps, tasks, info = run(mode)
        cold = time.perf_counter() - t0
        warm = None
        if not args.no_warm and (mode != "parallel" or cold - info["compile_s"] <= args.warm_if_under):
            t0 = time.perf_counter()
            steps, tasks, info = run(mode)
            warm = time.perf_counter() - t0
        # without a warm run: the parallel mode's first run less its ahead-of-time compiles
        wall = warm if warm is not None else (cold - info["compile_s"] if mode == "parallel" else cold)
        r = dict(mode=mode, cold_s=cold, warm_s=warm, wall_s=wall, tasks=n_tasks_total,
                 compile_s=info.get("compile_s"), round_s=info.get("round_s"),
                 tasks_per_s=n_tasks_total / wall, **_counts(info, tasks, steps, scene.n_substeps, args.tasks))
        res["modes"][mode] = r
        outs[mode] = (steps, tasks)
        tag = ("" if warm is not None else " (first run less its compile)" if mode == "parallel"
               else " (first run, compile included)")
        print(f"MJX paper grid ({card}): {wall:.2f} s, {r['tasks_per_s']:.1f} tasks/s, {date[:10]}"
              f"  [{mode}, {args.policies}x{args.types}x{args.tasks}, unroll {args.unroll}{tag}; first run {cold:.1f} s]")
        print(f"  decisions/task {r['decisions_per_task']:.1f}; ticks/decision needed {r['ticks_per_decision_needed']:.2f}"
              f", executed {r['ticks_per_decision_executed']:.2f}; substeps/tick {r['substeps_per_tick']}; "
              f"dependent physics steps/task {r['dependent_physics_steps_per_task']:.0f}; useful/executed physics "
              f"steps {r['useful_over_executed']:.3f} ({r['useful_physics_steps']:.3g} / {r['executed_physics_steps']:.3g});"
              f" rounds {r['rounds']} (tasks run {r['tasks_run_per_round']}, widths {r['widths']}"
              + (f", s {[round(x, 2) for x in r['round_s']]}, compile {r['compile_s']:.1f} s" if r["round_s"] else "")
              + (f", settled after each round {r['settled_after_round']}" if r.get("settled_after_round") else "")
              + (f", executed ticks per round {info['executed_ticks_per_round']} vs the longest task's "
                 f"{r['max_task_ticks_per_round']}" if r.get("max_task_ticks_per_round") else "")
              + (f", ms per dependent substep {[round(x, 3) for x in r['ms_per_dependent_substep']]}"
                 if r.get("ms_per_dependent_substep") else "")
              + ")", flush=True)
    if args.mode == "both":
        (s0, t0_), (s1, t1) = outs["sequential"], outs["parallel"]
        same = dict(
            task_success=bool(np.array_equal(t0_.task_success, t1.task_success)),
            n_steps=bool(np.array_equal(t0_.n_steps, t1.n_steps)),
            utility_max_abs_diff=float(np.abs(np.asarray(t0_.utility) - np.asarray(t1.utility)).max()),
            code6=bool(np.array_equal(np.where(s0.valid, s0.code6, -1), np.where(s1.valid, s1.code6, -1))))
        res["agree"] = same
        print(f"  sequential vs parallel: {same}")
    if args.compare_exact and args.mode == "parallel" and args.max_rounds is not None:
        s1, t1 = outs["parallel"]
        t0 = time.perf_counter()
        s0, t0_, info0 = run("parallel", exact=True)
        res["exact"] = dict(wall_s=time.perf_counter() - t0 - info0["compile_s"], rounds=info0["rounds"],
                            settled_after_round=info0["settled"])
        res["agreement"] = models_agreement(s0, t0_, s1, t1, args.policies, args.types, args.tasks)
        print(f"  exact run: {info0['rounds']} rounds; at most {args.max_rounds} rounds vs exact: "
              + json.dumps({k: (round(v, 4) if isinstance(v, float) else v) for k, v in res["agreement"].items()}))
    if args.compare_scene and args.mode == "parallel":
        ref_scene = SceneConfig(substep_unroll=1, **({"solver": args.solver} if args.solver else {}))
        ident = np.asarray([args.policies, args.types, args.tasks, args.max_steps, args.seed,
                            -1 if args.max_rounds is None else args.max_rounds])
        if args.reference_tasks:
            with np.load(args.reference_tasks) as z:
                if not np.array_equal(z["grid"], ident):
                    raise SystemExit(f"--reference-tasks {args.reference_tasks}: grid/keys/rounds {z['grid'].tolist()} "
                                     f"!= this run's {ident.tolist()} (policies, types, tasks, max steps, seed, rounds)")
                t_ref = {k: z["ref_" + k] for k in _TASK_FIELDS}
            res["reference_scene"] = dict(scene=dataclasses.asdict(ref_scene), from_file=args.reference_tasks)
        else:
            t0 = time.perf_counter()
            s_ref, t_ref, info_ref = run("parallel", sc=dataclasses.replace(sc, scene=ref_scene))
            res["reference_scene"] = dict(scene=dataclasses.asdict(ref_scene), wall_s=time.perf_counter() - t0,
                                          compile_s=info_ref["compile_s"],
                                          **_counts(info_ref, t_ref, s_ref, ref_scene.n_substeps, args.tasks))
            t_ref = {k: np.asarray(getattr(t_ref, k)) for k in _TASK_FIELDS}
        t_new = {k: np.asarray(getattr(outs["parallel"][1], k)) for k in _TASK_FIELDS}
        res["scene_agreement"] = paired_agreement(t_ref, t_new, args.policies, args.types, args.tasks)
        print(f"  reference scene ({ref_scene.n_substeps} x {ref_scene.timestep} s, {ref_scene.solver}, "
              f"{ref_scene.contact} contact"
              + (f", from {args.reference_tasks}" if args.reference_tasks else
                 f", {res['reference_scene']['rounds']} rounds, settled {res['reference_scene']['settled_after_round']}")
              + "); this scene vs it: " + json.dumps(_rounded(res["scene_agreement"])))
        if args.out:
            np.savez(os.path.splitext(args.out)[0] + "_tasks.npz", grid=ident,
                     **{"ref_" + k: v for k, v in t_ref.items()}, **{"new_" + k: v for k, v in t_new.items()})
    if args.out:
        os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
        with open(args.out, "w") as f:
            json.dump(res, f, indent=2, default=float)
    return res


if __name__ == "__main__":
    main()
