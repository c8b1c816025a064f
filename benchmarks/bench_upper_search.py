"""The best-first tree search's upper bound at b0 of a shipped A-POMDP against its node budget
(``fabric_jax.solvers.tree_upper``; issue 17), and the certified gap with a policy's lower bound.

    python benchmarks/bench_upper_search.py [--model user_study] [--delay 4] [--nodes 300000] [--seconds S]
        [--policy FILE.policy] [--tables-cache T.npz] [--out r.json]

The tables are ``pbvi.prepare``'s at ``upper_delay`` = ``--delay`` (the solver's own: FIB, the two-, three- and
four-step delayed-state vectors; k = 4 on the user study: about 300 CPU s and 5 GB to build, ``--tables-cache``
keeps them for the next run). ``--policy``: a ``.policy`` file of the model (e.g. ``fabric-solve``'s): its vectors
are the search's lower bound L (the leaves' weighted excess P gamma^d (U - L) orders the search) and its value at
b0 is the certified lower bound of the gap (upper - lower) / |lower|; without it the blind lower bound. Printed:
one JSON row per doubling of the node count (nodes, CPU seconds of the search, upper at b0, gap), then the totals
(CPU seconds of the process: all threads; ``/proc/loadavg`` before and after).

2026-12-20, 2-core VM at load 3-7, ``--delay 4 --nodes 400000 --policy us4b.policy`` (the policy of ``fabric-solve
user_study.pomdp --upper-delay 4 --upper-lookahead 2 --expansion trials --belief-points 256 --memory-limit 8GB
--time-limit 2400 --clock cpu``: lower 139.168): tables 329 CPU s (140.696 at b0), upper 140.565 at 1.4e5 nodes
(566 CPU s, gap 1.003 %), 140.549 at 2.9e5 (1,110 s, 0.992 %), **140.542 at 4e5 (1,454 s, gap 0.987 %)**; 1,785
CPU s and 46 min wall in all, peak RSS 3.3 GB.
"""

from __future__ import annotations

import argparse
import json
import os
import time

import jax
import numpy as np

from fabric_jax.models import library
from fabric_jax.solvers.pbvi import PBVIConfig, SOLVER_MATMUL_PRECISION, prepare, solver_inputs
from fabric_jax.solvers.tree_upper import search_upper


def _load():
    with open("/proc/loadavg") as f:
        return f.read().split()[:3]


def _tables(model, delay: int, cache: str | None):
    """(T, O, r, gamma, b0, Qf, [k-step vectors ...]) from ``prepare`` (or the cache written by an earlier run)."""
    keys = ("T", "O", "r", "gamma", "b0", "Qf")
    if cache and os.path.exists(cache):
        d = np.load(cache)
        ks = sorted({int(n[1]) for n in d.files if n.startswith("W") and "_" in n})
        return tuple(d[k] for k in keys), [tuple(d[f"W{k}_{j}"] for j in range(1, k + 1)) for k in ks]
    cfg = PBVIConfig(upper="fib", grid=0, upper_delay=delay)
    with jax.default_matmul_precision(SOLVER_MATMUL_PRECISION):
        tb = jax.jit(prepare, static_argnums=1)(solver_inputs(model, cfg), cfg)
    base = (np.asarray(tb.inp.T), np.asarray(tb.inp.O), np.asarray(tb.r), np.asarray(tb.inp.gamma),
            np.asarray(tb.inp.b0), np.asarray(tb.Qf))
    tabs = [tuple(np.asarray(w) for w in W) for W in (tb.W, tb.W3, tb.W4) if W is not None]
    if cache:
        np.savez(cache, **dict(zip(keys, base)), **{f"W{len(ws)}_{j}": w for ws in tabs for j, w in enumerate(ws, 1)})
    return base, tabs


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--model", default="user_study", help="a library.base_apomdp name (user_study, simulation)")
    p.add_argument("--delay", type=int, choices=(1, 2, 3, 4), default=4, help="upper_delay of the tables read")
    p.add_argument("--nodes", type=int, default=300_000, help="the search's node budget")
    p.add_argument("--seconds", type=float, default=None, help="the search's CPU-second cap (default: none)")
    p.add_argument("--policy", default=None, help="a .policy file of the model: the lower bound (L and the gap)")
    p.add_argument("--tables-cache", default=None, help="an .npz of the tables: read if it exists, else written")
    p.add_argument("--out", default=None)
    args = p.parse_args(argv)
    if args.nodes < 1 or (args.seconds is not None and not args.seconds > 0):
        p.error(f"--nodes {args.nodes} (expected >= 1), --seconds {args.seconds} (expected > 0)")
    model = library.base_apomdp(args.model)
    load0, c0, t0 = _load(), time.process_time(), time.perf_counter()
    (T, O, r, g, b0, Qf), tabs = _tables(model, args.delay, args.tables_cache)
    tables_cpu = time.process_time() - c0
    alphas, lower, src = None, None, "blind"
    if args.policy:
        from fabric_jax.solvers.policy_io import read_policy

        pol = read_policy(args.policy, model=model)
        alphas = np.asarray(pol.alphas)[np.asarray(pol.valid)]
        lower, src = float(np.max(alphas.astype(np.float64) @ np.asarray(b0, np.float64))), args.policy
    print(json.dumps({"tables_cpu_s": round(tables_cpu, 1), "tables": [len(w) for w in tabs], "lower": lower,
                      "lower_from": src, "n_alpha": None if alphas is None else int(len(alphas))}), flush=True)
    rows = []
    res = search_upper(T, O, r, float(g), b0, Qf, tabs, alphas, max_nodes=args.nodes, time_limit=args.seconds,
                       clock=time.process_time)
    for n, s, u in res.trace:
        row = {"nodes": int(n), "cpu_s": round(s, 1), "upper": u}
        if lower is not None:
            row["gap"] = (u - lower) / abs(lower)
        rows.append(row)
        print(json.dumps(row), flush=True)
    best_lower = max(lower, res.lower) if lower is not None else res.lower
    out = {"benchmark": "bench_upper_search", "model": args.model, "delay": args.delay, "nodes_budget": args.nodes,
           "start": res.start, "upper": res.upper, "lower": lower, "tree_lower": res.lower,
           "gap": (res.upper - best_lower) / abs(best_lower), "nodes": res.nodes, "expansions": res.expansions,
           "refined": res.refined, "max_depth": res.max_depth, "search_cpu_s": round(res.seconds, 1),
           "tables_cpu_s": round(tables_cpu, 1), "process_cpu_s": round(time.process_time() - c0, 1),
           "wall_s": round(time.perf_counter() - t0, 1), "load_before": load0, "load_after": _load(),
           "frontier": [{"depth": d, "leaves": n, "weighted_gap": w, "weight": m} for d, n, w, m in res.frontier],
           "trace": rows}
    print(json.dumps({k: v for k, v in out.items() if k not in ("trace", "frontier")}), flush=True)
    for f in out["frontier"]:
        print(json.dumps(f), flush=True)
    if args.out:
        with open(args.out, "w") as f:
            json.dump(out, f, indent=2)


if __name__ == "__main__":
    main()
