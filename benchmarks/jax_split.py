"""Where a process's JAX time goes: tracing, lowering, compiling / loading from the compile cache (issue 19).

``python benchmarks/jax_split.py OUT.json -m pipelines.train run_name=x`` runs the module (or ``script.py``)
after registering ``jax.monitoring`` listeners; at exit it writes, per event (trace, lower, compile,
cache retrieval) and per function, the count, the wall seconds and the calling thread's CPU seconds, and the
persistent cache's hits / misses; with ``JAX_SPLIT_SITES=1`` also the project line (fabric_jax / pipelines)
that led to each lowering (eager operations included). ``bench_default_run.py --split`` uses it.
"""

from __future__ import annotations

import atexit
import collections
import json
import os
import runpy
import sys
import time
import traceback

EVENTS = {"/jax/core/compile/jaxpr_trace_duration": "trace",
          "/jax/core/compile/jaxpr_to_mlir_module_duration": "lower",
          "/jax/core/compile/backend_compile_duration": "compile"}


def install(out: str) -> None:
    from jax import monitoring

    starts: dict[tuple, list[float]] = collections.defaultdict(list)
    acc = collections.defaultdict(lambda: [0, 0.0, 0.0])  # (event, fun) -> count, wall, cpu
    counts = collections.Counter()

    sites = collections.Counter()
    want_sites = bool(os.environ.get("JAX_SPLIT_SITES"))

    def on_scalar(event, value, **kw):
        if event in EVENTS:
            starts[(event, kw.get("fun_name"))].append(time.thread_time())
            if want_sites and EVENTS[event] == "lower":
                frames = [f for f in traceback.extract_stack()[:-1]
                          if ("/fabric_jax/" in f.filename or "/pipelines/" in f.filename)
                          and "jitcache" not in f.filename]
                site = (f"{frames[-1].filename.split('/')[-2]}/{frames[-1].filename.split('/')[-1]}:"
                        f"{frames[-1].lineno}" if frames else "?")
                sites[(str(kw.get("fun_name")), site)] += 1

    def on_duration(event, dur, **kw):
        if event in EVENTS:
            k = (event, kw.get("fun_name"))
            t0 = starts[k].pop() if starts[k] else None
            a = acc[(EVENTS[event], str(kw.get("fun_name")))]
            a[0] += 1
            a[1] += dur
            a[2] += 0.0 if t0 is None else time.thread_time() - t0
        elif event.startswith("/jax/compilation_cache/"):
            a = acc[(event.rsplit("/", 1)[1], "")]
            a[0] += 1
            a[1] += dur

    def on_event(event, **kw):
        if event.startswith("/jax/compilation_cache/"):
            counts[event.rsplit("/", 1)[1]] += 1

    monitoring.register_scalar_listener(on_scalar)
    monitoring.register_event_duration_secs_listener(on_duration)
    monitoring.register_event_listener(on_event)
    t_start, c_start = time.perf_counter(), time.process_time()

    def dump():
        totals = collections.defaultdict(lambda: [0, 0.0, 0.0])
        for (ev, _), (n, w, c) in acc.items():
            t = totals[ev]
            t[0] += n
            t[1] += w
            t[2] += c
        per_fun = sorted(([ev, fn, n, round(w, 3), round(c, 3)] for (ev, fn), (n, w, c) in acc.items()),
                         key=lambda r: -r[3])
        doc = {"process_wall_s": round(time.perf_counter() - t_start, 2),
               "process_cpu_s": round(time.process_time() - c_start, 2),
               "totals": {ev: {"n": n, "wall_s": round(w, 2), "thread_cpu_s": round(c, 2)}
                          for ev, (n, w, c) in totals.items()},
               "cache_events": dict(counts), "per_function": per_fun,
               "lower_sites": [[f, s, n] for (f, s), n in sites.most_common()]}
        with open(out, "w") as f:
            json.dump(doc, f, indent=1)

    atexit.register(dump)


def main() -> None:
    if len(sys.argv) < 3:
        raise SystemExit(__doc__)
    out, rest = sys.argv[1], sys.argv[2:]
    install(out)
    if rest[0] == "-m":
        sys.argv = [rest[1], *rest[2:]]
        runpy.run_module(rest[1], run_name="__main__", alter_sys=True)
    else:
        sys.argv = rest
        runpy.run_path(rest[0], run_name="__main__")


if __name__ == "__main__":
    main()
