"""Delayed-state upper bounds at b0 of a shipped A-POMDP, k = 1, 2, 3, ... (``fabric_jax.solvers.delayed_bound``).

    python benchmarks/bench_delayed_bound.py [--model user_study] [--k 1 2 3] [--lower 139.115] [--out r.json]

Each k's table is iterated from the (k-1)-step table lifted (k = 1 is FIB), with MacQueen's shifts, to ``--tol``
(relative residual; every iterate is an upper bound, so a looser tol only loosens the bound). Printed per k: table
entries, sweeps, seconds (wall, compile included) and CPU seconds of the process, the bound at b0 and, with
``--lower`` (a lower bound, e.g. fabric-solve's), the gap (upper - lower) / |lower|. Sizes on the user-study
A-POMDP (12 states, 70 action-observation pairs): S 70^k entries, k = 4: 2.9e8 (1.2 GB float32, a sweep 1.7e10
multiply-adds: about 10-20 s a sweep on the loaded 2-core CPU). 2026-12-20, ``--k 1 2 3 4 --tol 1e-5``: 38, 32, 26
sweeps; 147.831, 142.749, 140.696 at b0; 290 CPU s (540 s wall at load 4-5), peak RSS 5.3 GB.
"""

from __future__ import annotations

import argparse
import json
import time

import jax
import jax.numpy as jnp
import numpy as np

from fabric_jax.models import library
from fabric_jax.solvers import delayed_bound as udelay
from fabric_jax.solvers.pbvi import SOLVER_MATMUL_PRECISION, fib_bound


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--model", default="user_study", help="a library.base_apomdp name (user_study, simulation)")
    p.add_argument("--k", type=int, nargs="+", default=[1, 2, 3])
    p.add_argument("--tol", type=float, default=1e-6)
    p.add_argument("--max-sweeps", type=int, default=5000)
    p.add_argument("--lower", type=float, default=None, help="a lower bound at b0, for the gap")
    p.add_argument("--out", default=None)
    args = p.parse_args(argv)
    with jax.default_matmul_precision(SOLVER_MATMUL_PRECISION):  # the solver's precision (no TF32 on a GPU)
        _run(args)


def _run(args):
    m = library.base_apomdp(args.model).as_numpy()
    T, O, R = (jnp.asarray(np.asarray(x), jnp.float32) for x in (m.T, m.O, m.R))
    g = float(m.gamma)
    r = jnp.sum(T * R, axis=-1)
    b0 = jnp.asarray(np.asarray(m.b0), jnp.float32)[None]
    Qf = fib_bound(T, O, r, g)[0]
    rows, prev = [], None
    for k in range(1, max(args.k) + 1):
        t0, c0 = time.perf_counter(), time.process_time()
        if k == 1:
            up, sweeps = float(jnp.max(b0 @ Qf.T)), None
        else:
            V, it, _ = jax.jit(lambda p_: udelay.delayed_table(T, O, r, g, Qf, args.max_sweeps, args.tol, k=k,
                                                                prev=p_))(prev)
            up = float(udelay.delayed_value(udelay.delayed_vectors(T, O, r, g, V), g, b0)[0])
            prev, sweeps = V, int(it)
        row = {"k": k, "entries": int(m.T.shape[1] * (m.T.shape[0] * m.O.shape[-1]) ** k), "sweeps": sweeps,
               "seconds": round(time.perf_counter() - t0, 2), "cpu_s": round(time.process_time() - c0, 2),
               "upper_b0": up}
        if args.lower is not None:
            row["gap"] = (up - args.lower) / abs(args.lower)
        if k in args.k:
            rows.append(row)
            print(json.dumps(row), flush=True)
    if args.out:
        with open(args.out, "w") as f:
            json.dump({"benchmark": "bench_delayed_bound", "model": args.model, "tol": args.tol, "rows": rows}, f,
                      indent=2)


if __name__ == "__main__":
    main()
