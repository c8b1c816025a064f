"""Runtime benchmark: import and start-up time, decision latency p50/p99 (lookup and lookahead).

    python benchmarks/bench_runtime.py [--export DIR] [--seconds 20] [--n-sync 3000] [--out results.json]

Without --export a synthetic export of the user-study sizes is written to a temporary
directory (20 policies of 200 alpha vectors over 12 states, 5 actions, 14 observation
classes, 16 types). Measured on the CPU:

- import: ``import fabric_jax.runtime`` in a fresh interpreter (median of 5);
- startup: fresh interpreter start to the first decision's output, load + verify included
  (median of 5, wall clock around the subprocess, and inside it from the first line);
  the machine's load average is reported: on a shared CPU wall times include waiting, and the
  synchronous pass also reports the decision thread's CPU time;
- latency under a stream: the real-time loop fed 10 observations per second for --seconds,
  the observation changing every time so each one is a decision; reported: the decision's
  compute time (``latency_ms``) and end to end (line submitted -> answer written);
- latency, synchronous: --n-sync decisions back to back through ``Runtime.handle_line``.
Goals: p99 < 5 ms with policy lookup, < 50 ms with lookahead (budget 30 ms).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np


def pct(xs, q):
    return float(np.percentile(np.asarray(xs), q)) if xs else float("nan")


def summary(xs):
    return {"n": len(xs), "p50_ms": round(pct(xs, 50), 4), "p99_ms": round(pct(xs, 99), 4), "max_ms": round(max(xs), 4)}


def obs_stream(rng, n):
    """Observations whose recognised-action bits change every step (each one triggers a decision)."""
    prev = None
    for i in range(n):
        while True:
            v = [bool(x) for x in rng.random(9) < 0.3]
            v[3] = v[5] = v[6] = v[7] = v[8] = False  # no warnings / tray events: ordinary decisions
            if v != prev:
                break
        prev = v
        yield v


def make_export(d: Path) -> Path:
    from fabric_jax.artifacts import export_artifacts
    from fabric_jax.runtime.synthetic import random_abps, random_coding, random_library_entry

    rng = np.random.default_rng(0)
    lib = [random_library_entry(rng, f"pi{i:02d}", n_vectors=200) for i in range(20)]
    return export_artifacts(d / "export", library=lib, abps=random_abps(rng, [n for n, _, _ in lib], 16),
                            coding=random_coding(), config={"benchmark": "runtime"})


def bench_import(n=5):
    code = "import time; t=time.perf_counter(); import fabric_jax.runtime; print(time.perf_counter()-t)"
    xs = [float(subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout) * 1e3
          for _ in range(n)]
    return {"median_ms": round(statistics.median(xs), 2), "all_ms": [round(x, 1) for x in xs]}


def bench_startup(export, n=5):
    code = ("import time; t=time.perf_counter()\n"
            "from fabric_jax.runtime import Runtime\n"
            f"rt = Runtime.open({str(export)!r})\n"
            "out = rt.observe(0.0, [True] + [False] * 8)\n"
            "assert out and 'action' in out[0]\n"
            "print(time.perf_counter()-t)")
    inner, outer = [], []
    for _ in range(n):
        t0 = time.perf_counter()
        r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
        outer.append((time.perf_counter() - t0) * 1e3)
        inner.append(float(r.stdout) * 1e3)
    return {"in_process_median_ms": round(statistics.median(inner), 2),
            "process_wall_median_ms": round(statistics.median(outer), 2)}


def bench_stream(export, seconds, lookahead, rate=10.0):
    from fabric_jax.runtime import RealtimeLoop, Runtime

    rt = Runtime.open(export, lookahead=lookahead)
    sent, got, lock = {}, [], threading.Lock()

    def write(s):
        d = json.loads(s)
        if "action" in d:
            with lock:
                got.append((time.perf_counter(), d))

    loop = RealtimeLoop(rt, write)
    loop.submit(json.dumps({"t": 0.0, "event": "task_start"}))
    rng = np.random.default_rng(1)
    n = int(seconds * rate)
    t0 = time.perf_counter()
    for i, v in enumerate(obs_stream(rng, n)):
        target = t0 + i / rate
        time.sleep(max(0.0, target - time.perf_counter()))
        t = round(i / rate, 3)
        sent[t] = time.perf_counter()
        loop.submit(json.dumps({"t": t, "obs": v}))
    time.sleep(0.2)
    loop.close()
    compute = [d["latency_ms"] for _, d in got]
    e2e = [(tw - sent[d["t"]]) * 1e3 for tw, d in got if d["t"] in sent]
    return {"observations": n, "decisions": len(got), "compute": summary(compute), "end_to_end": summary(e2e)}


def bench_sync(export, n, lookahead):
    from fabric_jax.runtime import Runtime

    rt = Runtime.open(export, lookahead=lookahead)
    rt.task_start(0.0)
    rng = np.random.default_rng(2)
    lat, cpu = [], []
    for i, v in enumerate(obs_stream(rng, n)):
        line = json.dumps({"t": i * 0.1, "obs": v})
        t0, c0 = time.perf_counter(), time.thread_time()
        outs = rt.handle_line(line)
        lat.append((time.perf_counter() - t0) * 1e3)
        cpu.append((time.thread_time() - c0) * 1e3)
        assert outs and "action" in outs[-1], outs
    return {"handle_line_wall": summary(lat), "handle_line_cpu": summary(cpu)}


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--export")
    p.add_argument("--seconds", type=float, default=20.0)
    p.add_argument("--n-sync", type=int, default=3000)
    p.add_argument("--out")
    a = p.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        export = Path(a.export) if a.export else make_export(Path(tmp))
        res = {"python": sys.version.split()[0], "cpus": os.cpu_count(), "load_avg_1min": os.getloadavg()[0],
               "import": bench_import(), "startup": bench_startup(export)}
        for name, la in (("lookup", False), ("lookahead", True)):
            res[name] = {"sync": bench_sync(export, a.n_sync if not la else max(a.n_sync // 5, 100), la),
                         "stream_10hz": bench_stream(export, a.seconds, la)}
    print(json.dumps(res, indent=1))
    if a.out:
        Path(a.out).write_text(json.dumps(res, indent=1) + "\n")


if __name__ == "__main__":
    main()
