"""Where an MJX rollout's device time goes: a ``jax.profiler`` trace of a short rollout, summarised.

    python benchmarks/bench_mjx_profile.py [--widths 1000,28800] [--decisions 2] [--out profile.json]

For each width (pairs side by side, the paper grid's policies and corner types cycled, 1 task of
``--decisions`` decision steps, the default scene, steps logged without poses): compile and run once, then
run again under ``jax.profiler.trace`` and read the trace back (``jax.profiler.ProfileData``).
Prints per width: wall s of the traced run, its dependent physics steps (the batch's while-loop
trip counts x substeps), ms per dependent physics step, device events (kernels) per dependent
physics step, the device's busy fraction (summed event time over the traced span: the rest is
launch gaps and host round trips) and the ops with the most device time. JSON to --out.
"""

from __future__ import annotations

import argparse
import collections
import datetime
import glob
import json
import os
import sys
import tempfile
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))


def summarise_trace(path: str, top: int = 12) -> dict:
    """Device planes of an ``.xplane.pb``: events, summed event time, traced span, top ops by time.

    With no device plane (a CPU run) the XLA CPU client's host threads are summarised instead."""
    from jax.profiler import ProfileData

    pd = ProfileData.from_file(path)
    planes = [p for p in pd.planes if p.name.startswith("/device:")]
    kind = "device"
    if not planes:  # CPU: XLA runs on the host's client threads
        planes, kind = [p for p in pd.planes if p.name.startswith("/host:CPU")], "host"
    by_name = collections.Counter()
    n_events, busy, t0, t1 = 0, 0.0, None, None
    for plane in planes:
        lines = list(plane.lines)
        if kind == "host":
            lines = [ln for ln in lines if ln.name.startswith("tf_XLA")]
        else:  # the kernels on the streams; the derived lines (XLA Ops, XLA Modules, ...) repeat their time
            streams = [ln for ln in lines if ln.name.startswith("Stream")]
            lines = streams or [ln for ln in lines if not any(k in ln.name for k in ("Modules", "Steps", "Framework",
                                                                                      "Source", "XLA Ops"))]
        for line in lines:
            for e in line.events:
                d = float(e.duration_ns)
                n_events += 1
                busy += d
                by_name[e.name] += d
                s = float(e.start_ns)
                t0 = s if t0 is None else min(t0, s)
                t1 = s + d if t1 is None else max(t1, s + d)
    span = (t1 - t0) if t0 is not None else 0.0
    tops = [(name, t / max(busy, 1.0)) for name, t in by_name.most_common(top)]
    return dict(kind=kind, planes=[p.name for p in planes], events=n_events, busy_ns=busy, span_ns=span,
                busy_fraction=busy / span if span else None, top_ops=tops)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--widths", default="1000,28800")
    ap.add_argument("--decisions", type=int, default=2, help="decision steps of the one task (max_steps)")
    ap.add_argument("--trace-dir", default=None, help="where the traces go (default: a temporary directory)")
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)

    import jax

    from bench_physics import library
    from fabric_jax.humans.model import known_types
    from fabric_jax.sim.rollout import Scenario, rollout_pairs
    from fabric_jax.sim.scene import SceneConfig

    widths = [int(w) for w in args.widths.split(",")]
    scene = SceneConfig()
    # steps logged (their durations give the batch's while-loop trip counts); poses not
    sc = Scenario(n_tasks=1, max_steps=args.decisions, backend="mjx", scene=scene, log_steps=True, log_poses=False,
                  task_ids=tuple(range(29)))
    lib = library(18, 200)
    types = known_types().traits
    dev = jax.devices()[0]
    res = {"benchmark": "bench_mjx_profile", "date": datetime.datetime.now(datetime.timezone.utc).isoformat(
        timespec="seconds"), "device": str(dev), "device_kind": dev.device_kind, "jax": jax.__version__,
        "load_avg": os.getloadavg(), "command": " ".join([os.path.basename(sys.executable)] + sys.argv),
        "decisions": args.decisions, "widths": {}}
    root = args.trace_dir or tempfile.mkdtemp(prefix="mjx_profile_")
    for w in widths:
        pid = (np.arange(w) % 20).astype(np.int32)
        tid = (np.arange(w) % 16).astype(np.int32)
        run = lambda: jax.block_until_ready(rollout_pairs(jax.random.key(0), lib, types, pid, tid, sc))
        t0 = time.perf_counter()
        steps, _ = run()
        first = time.perf_counter() - t0
        d = os.path.join(root, f"w{w}")
        with jax.profiler.trace(d):
            t0 = time.perf_counter()
            steps, _ = run()
            wall = time.perf_counter() - t0
        ticks = np.rint(np.asarray(steps.duration) / scene.control_dt).astype(np.int64) * np.asarray(steps.valid)
        dep = int(ticks.reshape(w, -1).max(axis=0).sum()) * scene.n_substeps
        files = sorted(glob.glob(os.path.join(d, "**", "*.xplane.pb"), recursive=True))
        summ = summarise_trace(files[-1]) if files else {}
        r = dict(width=w, first_s=first, traced_wall_s=wall, dependent_physics_steps=dep,
                 ms_per_dependent_step=1e3 * wall / max(dep, 1),
                 events_per_dependent_step=summ.get("events", 0) / max(dep, 1), **summ)
        res["widths"][str(w)] = r
        busy = r.get("busy_fraction")
        print(f"width {w}: traced run {wall:.3f} s (first {first:.1f} s), {dep} dependent physics steps, "
              f"{r['ms_per_dependent_step']:.3f} ms each, {r['events_per_dependent_step']:.0f} {summ.get('kind', '?')} "
              f"events each, busy fraction {busy if busy is None else round(busy, 3)}", flush=True)
        for name, frac in summ.get("top_ops", [])[:8]:
            print(f"    {100 * frac:5.1f} %  {name[:100]}")
    if args.out:
        os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
        with open(args.out, "w") as f:
            json.dump(res, f, indent=2, default=float)
    return res


if __name__ == "__main__":
    main()
