"""``fabric-solve`` on the generated scalable families (Tag, RockSample(n, k), random sparse), one process each.

    python benchmarks/bench_solve_scale.py [--models tag rs44 rs57 rs78 rand2000] [--time-limit 100]
                                           [--belief-points 256] [--max-belief-points N] [--memory-limit 2GB]
                                           [--out result.json]

Each model is generated (``fabric_jax.models.generators``): Tag written as a Cassandra ``.pomdp`` file into a
temporary directory, RockSample and the random models passed as ``generator:NAME:k=v,...`` (built as
``SparsePOMDP`` lists, never dense); each solved by ``python -m fabric_jax.solvers.cli`` in a fresh process
under ``--time-limit`` (the anytime solve: no stall stop, the belief set grows when full).
Reported per model: lower / upper bound at b0, gap, iterations, compile seconds (the first
compile; timed apart, not counted in the limit), wall seconds of the whole process, and the
child process' peak RSS (``ru_maxrss`` of the children: everything the solver process held,
Python and XLA included), with the solver's own estimate printed on stderr.
``--cold`` empties the persistent compilation cache first (``FABRIC_JAX_CACHE`` pointed at a
fresh directory), so "compile s" is the cold compile; the default reuses ~/.cache/fabric_jax/jax.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

MODELS = {
    "tag": ("tag", {}),
    "rs22": ("rock_sample", dict(n=2, k=2)),
    "rs44": ("rock_sample", dict(n=4, k=4)),
    "rs57": ("rock_sample", dict(n=5, k=7)),
    "rs78": ("rock_sample", dict(n=7, k=8)),
    "rand500": ("random_sparse", dict(n_states=500, n_actions=4, n_obs=8, nnz_t=4, nnz_o=2)),
    "rand2000": ("random_sparse", dict(n_states=2000, n_actions=4, n_obs=8, nnz_t=4, nnz_o=2)),
}


def run_one(name, args, workdir, env):
    from fabric_jax.models import generators
    from fabric_jax.models.cassandra import write_pomdp

    fn, kw = MODELS[name]
    if fn == "tag":
        model = generators.tag()
        path = Path(workdir) / f"{name}.pomdp"
        write_pomdp(model, path)
    else:  # solved from its sparse lists: RockSample(7,8)'s dense T and R would take 34 GB
        model = getattr(generators, fn)(**kw, sparse=True)
        path = f"generator:{fn}:" + ",".join(f"{k}={v}" for k, v in kw.items())
    cmd = [sys.executable, "-m", "fabric_jax.solvers.cli", str(path), "--time-limit", str(args.time_limit),
           "--belief-points", str(args.belief_points), "--out", str(Path(workdir) / f"{name}.policy")]
    if args.memory_limit:
        cmd += ["--memory-limit", args.memory_limit]
    if args.max_belief_points:
        cmd += ["--max-belief-points", str(args.max_belief_points)]
    before = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env)
    wall = time.perf_counter() - t0
    peak = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    row = {"model": name, "states": model.n_states, "actions": model.n_actions, "observations": model.n_obs,
           "rc": proc.returncode, "wall_s": wall, "stderr": proc.stderr.strip()[-2000:],
           # ru_maxrss of children is the max over all children so far: exact for the first, a bound after
           "peak_rss_mib": peak / 1024 if peak > before else None}
    if proc.returncode == 0:
        row.update(json.loads(proc.stdout.strip().splitlines()[-1]))
    return row


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--models", nargs="+", default=["tag", "rs44"], choices=sorted(MODELS))
    p.add_argument("--time-limit", type=float, default=100.0)
    p.add_argument("--belief-points", type=int, default=256)
    p.add_argument("--memory-limit", default="2GB")
    p.add_argument("--max-belief-points", type=int, default=None, help="cap on the belief set's growth")
    p.add_argument("--cold", action="store_true", help="fresh compilation cache")
    p.add_argument("--out", default=None)
    args = p.parse_args(argv)
    env = dict(os.environ)
    rows = []
    with tempfile.TemporaryDirectory() as td:
        if args.cold:
            env["FABRIC_JAX_CACHE"] = str(Path(td) / "cache")
        print(f"| model | S / A / Z | lower | upper | gap (relative) | iterations | compile s | wall s | peak RSS |",
              flush=True)
        print("| --- | --- | --- | --- | --- | --- | --- | --- | --- |", flush=True)
        for name in args.models:
            r = run_one(name, args, td, env)
            rows.append(r)
            if r["rc"] != 0:
                print(f"| {name} | {r['states']} / {r['actions']} / {r['observations']} | failed rc={r['rc']}: "
                      f"{r['stderr'][-300:]} |", flush=True)
                continue
            rss = f"{r['peak_rss_mib']:.0f} MiB" if r["peak_rss_mib"] else "n/a"
            print(f"| {name} | {r['states']} / {r['actions']} / {r['observations']} | {r['lower']:.3f} | "
                  f"{r['upper']:.3f} | {r['gap']:.3f} ({r['gap'] / max(abs(r['upper']), 1e-12):.1%}) | {r['iterations']} | {r['compile_seconds']:.1f} | "
                  f"{r['wall_s']:.1f} | {rss} |", flush=True)
            est = [ln for ln in r["stderr"].splitlines() if "estimated peak" in ln]
            if est:
                print(f"  {est[0]}", flush=True)
    result = {"benchmark": "bench_solve_scale", "date": datetime.datetime.now().isoformat(timespec="seconds"),
              "command": " ".join([Path(sys.executable).name, *sys.argv]), "host": platform.processor()
              or platform.machine(), "cpu_count": os.cpu_count(), "rows": rows}
    if args.out:
        Path(args.out).write_text(json.dumps(result, indent=2))
        print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
