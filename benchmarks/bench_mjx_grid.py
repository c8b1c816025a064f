"""The paper's training grid with the MJX backend: wall time and where the physics steps go.

    python benchmarks/bench_mjx_grid.py [--policies 20] [--types 16] [--tasks 90] [--max-steps 64]
        [--mode parallel|sequential|both] [--unroll 1] [--substeps N --timestep DT] [--solver CG] [--alphas 200]
        [--no-warm] [--out results.json]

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
                               ("solver", args.solver)) if v is not None}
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
            s, t, info = rollout_pairs_parallel(key, lib, types, pid, tid, sc, small_fraction=args.small_fraction,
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
    if args.out:
        os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
        with open(args.out, "w") as f:
            json.dump(res, f, indent=2, default=float)
    return res


if __name__ == "__main__":
    main()
