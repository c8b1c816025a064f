"""Per-call cost of the runtime's online formulas (``fabric_jax.online`` with xp=numpy) at the user-study sizes.

    python benchmarks/bench_online.py [--n 20000] [--out results.json]

A synthetic model and ABPS tables (12 states, 5 actions, 14 observation classes, 200 alpha
vectors, 16 types, 20 policies, 64 codes), through ``fabric_jax.runtime.core``'s wrappers:
belief_update (one decision, random (action, observation), some impossible), policy_lookup,
selection_scores("ei") (one per task), type_belief_update (one per task of 60 steps, hazard 0.05).
Reported: median and p99 microseconds per call on this CPU (single thread), and the load average.
"""

from __future__ import annotations

import argparse
import json
import os
import time

import numpy as np


def _time(fn, n):
    ts = np.empty(n)
    for i in range(n):
        t0 = time.perf_counter()
        fn(i)
        ts[i] = time.perf_counter() - t0
    return {"p50_us": round(float(np.median(ts)) * 1e6, 2), "p99_us": round(float(np.percentile(ts, 99)) * 1e6, 2), "n": n}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=20000)
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    from fabric_jax.runtime import core
    from fabric_jax.runtime.synthetic import random_abps, random_library_entry

    rng = np.random.default_rng(0)
    _, m, p = random_library_entry(rng, "pi", n_vectors=200)
    m.O[1, :, 3] = 0.0  # an observation no state emits under action 1
    abps = random_abps(rng, [f"pi{i}" for i in range(20)])
    acts, obs = rng.integers(0, 5, args.n), rng.integers(0, 14, args.n)
    beliefs = rng.dirichlet(np.ones(12), 256)
    tb = rng.dirichlet(np.ones(16), 256)
    codes = rng.integers(0, 64, (256, 60))
    res = {
        "belief_update": _time(lambda i: core.belief_update(m, beliefs[i % 256], acts[i], obs[i]), args.n),
        "policy_lookup": _time(lambda i: core.policy_lookup(p.alphas, p.actions, p.valid, beliefs[i % 256]), args.n),
        "selection_scores_ei": _time(lambda i: core.selection_scores("ei", tb[i % 256], abps["mu"], abps["sigma"]),
                                     args.n // 10),
        "type_belief_update_60": _time(lambda i: core.type_belief_update(abps["obs_log_probs"], np.log(tb[i % 256]),
                                                                         i % 20, codes[i % 256], 0.05), args.n // 10),
        "loadavg": os.getloadavg(),
    }
    print(json.dumps(res, indent=1))
    if args.out:
        with open(args.out, "w") as f:
            json.dump(res, f, indent=1)


if __name__ == "__main__":
    main()
