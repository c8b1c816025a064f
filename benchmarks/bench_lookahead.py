"""Online lookahead latency on the A-POMDP, on the CPU: p50/p99 per decision at depths 1-3 and under a budget.

    python benchmarks/bench_lookahead.py [--model PATH] [--decisions 1000] [--budget-ms 20] [--out result.json]

The offline policy is a PBVI solve of the user-study A-POMDP. Beliefs are the ones
met along simulated episodes of that policy (exact Bayes updates), so the timing
covers the beliefs the runtime sees. Each decision is one ``Lookahead.decide`` call
(belief check, host->device copy, the jitted search, result back): the runtime's
decision function as it is called. Prints a markdown table.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import sys
import platform
import time
from pathlib import Path

os.environ.setdefault("JAX_PLATFORMS", "cpu")

import jax  # noqa: E402
import numpy as np  # noqa: E402

from fabric_jax.models.io import load_model  # noqa: E402
from fabric_jax.solvers.lookahead import Lookahead  # noqa: E402
from fabric_jax.solvers.pbvi import PBVIConfig, solve_pomdp  # noqa: E402
from fabric_jax.solvers.policy import policy_action  # noqa: E402

DEFAULT_MODEL = Path(__file__).resolve().parents[1].parent / "shared/reference/robot_models/user_study/exp1_proactive.pomdpx"


def episode_beliefs(model, policy, n, seed=0, horizon=60):
    """n beliefs along simulated episodes of ``policy`` (restart every ``horizon`` steps)."""
    rng = np.random.default_rng(seed)
    T, O, b0 = (np.asarray(x, np.float64) for x in (model.T, model.O, model.b0))
    out = []
    while len(out) < n:
        s = rng.choice(len(b0), p=b0)
        b = b0.copy()
        for _ in range(horizon):
            out.append(b.astype(np.float32))
            if len(out) == n:
                break
            a = int(policy_action(policy, b.astype(np.float32)))
            s = rng.choice(len(b0), p=T[a, s])
            z = rng.choice(O.shape[2], p=O[a, s])
            post = (b @ T[a]) * O[a, :, z]
            b = post / post.sum()
    return np.stack(out)


def time_decisions(la, beliefs, budget_s):
    lat, depths = [], []
    for b in beliefs:
        t0 = time.perf_counter()
        d = la.decide(b, budget_s=budget_s)
        lat.append(time.perf_counter() - t0)
        depths.append(d.depth)
    return np.asarray(lat) * 1e3, np.asarray(depths)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--model", default=str(DEFAULT_MODEL))
    p.add_argument("--decisions", type=int, default=1000)
    p.add_argument("--budget-ms", type=float, default=20.0)
    p.add_argument("--max-depth", type=int, default=3)
    p.add_argument("--belief-points", type=int, default=256)
    p.add_argument("--out", default=None, help="write the figures as JSON here")
    args = p.parse_args(argv)

    model = load_model(args.model)
    t0 = time.perf_counter()
    policy = jax.block_until_ready(solve_pomdp(model, PBVIConfig(n_beliefs=args.belief_points)))
    solve_s = time.perf_counter() - t0
    beliefs = episode_beliefs(model, policy, args.decisions)
    A, Z = model.n_actions, model.n_obs
    print(f"model {Path(args.model).name}: S={model.n_states} A={A} Z={Z}; offline PBVI "
          f"({args.belief_points} beliefs) lower {float(policy.lower):.3f} upper {float(policy.upper):.3f}, "
          f"{int(np.asarray(policy.valid).sum())} vectors, {solve_s:.1f} s")
    print(f"device {jax.devices()[0].device_kind} ({platform.processor() or platform.machine()}, "
          f"{os.cpu_count()} cores), jax {jax.__version__}, {args.decisions} decisions per row\n")
    dev = jax.devices()[0]
    result = {"benchmark": "bench_lookahead", "date": datetime.datetime.now().isoformat(timespec="seconds"),
              "command": " ".join([Path(sys.executable).name, *sys.argv]),
              "device": {"platform": dev.platform, "kind": dev.device_kind,
                         "host": platform.processor() or platform.machine(), "cpu_count": os.cpu_count()},
              "jax": jax.__version__, "model": str(args.model), "decisions": args.decisions,
              "offline": {"belief_points": args.belief_points, "lower": float(policy.lower),
                          "upper": float(policy.upper), "solve_s": solve_s}, "rows": []}
    print("| search | leaves | alphas kept | p50 ms | p99 ms | max ms | depth reached |")
    print("| --- | --- | --- | --- | --- | --- | --- |")
    rows = [(f"depth {d} (fixed)", d, d, 1e9) for d in range(1, args.max_depth + 1)]
    rows.append((f"depth <= {args.max_depth}, budget {args.budget_ms:g} ms", 1, args.max_depth, args.budget_ms / 1e3))
    for name, dmin, dmax, budget in rows:
        la = Lookahead(model, policy, max_depth=dmax, min_depth=dmin, budget_s=budget, warmup_runs=5)
        lat, depths = time_decisions(la, beliefs, budget)
        k = int(np.asarray(la.tables.valid).sum())
        hist = ", ".join(f"d{d}: {np.mean(depths == d):.0%}" for d in np.unique(depths))
        print(f"| {name} | {(A * Z) ** dmax:,} | {k} | {np.percentile(lat, 50):.2f} | {np.percentile(lat, 99):.2f} "
              f"| {lat.max():.2f} | {hist} |", flush=True)
        result["rows"].append({"search": name, "max_depth": dmax, "budget_s": budget if budget < 1e8 else None,
                               "alphas": k, "p50_ms": float(np.percentile(lat, 50)),
                               "p99_ms": float(np.percentile(lat, 99)), "max_ms": float(lat.max()),
                               "depths": {int(d): float(np.mean(depths == d)) for d in np.unique(depths)}})
    if args.out:
        Path(args.out).write_text(json.dumps(result, indent=2))
        print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
