"""Time the default CPU run (issue 19): ``python -m pipelines.train run_name=<new>`` end to end, per stage.

Each run gets a fresh run directory (so every stage computes) and the compile cache of ``$FABRIC_JAX_CACHE``
(run once beforehand to fill it: the goal is the warm figure). Per run it records the process's wall seconds
and CPU seconds (user + sys of the child, from ``getrusage``), the load average before and after, and per stage
the wall and CPU seconds of its ``stage.json``; ``overhead`` is the process wall time outside the stages
(interpreter start, imports, Hydra, config checks, the summary).

    python benchmarks/bench_default_run.py --runs 2 --prefix bench --out benchmarks/results/default_run_cpu_<date>.json
    python benchmarks/bench_default_run.py --runs 1 -- solver.max_iter=40    # extra overrides after --
    python benchmarks/bench_default_run.py --runs 1 --split    # + where JAX's time goes (benchmarks/jax_split.py)

``--split`` runs each process under ``benchmarks/jax_split.py``: per run, the count and seconds of tracing,
lowering and compiling / loading from the compile cache, the cache's hits, and the traced-program cache's
(``fabric_jax.jitcache``, ``jit_cache`` config key) files before and after.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time
import uuid
from pathlib import Path

STAGES = ("humans", "library", "abps_models", "evaluate", "fidelity", "export", "report")


def _loadavg() -> str:
    try:
        return " ".join(Path("/proc/loadavg").read_text().split()[:3])
    except OSError:
        return "n/a"


def _traced_files() -> int | None:
    root = os.environ.get("FABRIC_JAX_CACHE", str(Path.home() / ".cache" / "fabric_jax" / "jax"))
    d = Path(root) / "traced" if root else None
    return None if d is None or not d.is_dir() else sum(1 for _ in d.glob("*.jexp"))


def one_run(run_name: str, overrides: list[str], cwd: Path, split: bool = False) -> dict:
    """One ``pipelines.train`` process: wall, CPU (user + sys), load before / after, per-stage seconds
    (``split``: under ``jax_split.py``, with its totals)."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    load0 = _loadavg()
    cmd = [sys.executable, "-m", "pipelines.train"]
    split_out = cwd / "outputs" / f"{run_name}.jax_split.json"
    if split:
        split_out.parent.mkdir(parents=True, exist_ok=True)
        cmd = [sys.executable, str(Path(__file__).resolve().parent / "jax_split.py"), str(split_out), "-m",
               "pipelines.train"]
    traced0 = _traced_files()
    t0 = time.perf_counter()
    proc = subprocess.run([*cmd, f"run_name={run_name}", "progress=false", *overrides], cwd=cwd,
                          capture_output=True, text=True)
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if proc.returncode != 0:
        raise SystemExit(f"run {run_name} failed (exit {proc.returncode}):\n{proc.stderr[-4000:]}")
    rd = cwd / "outputs" / run_name
    stages = {}
    for s in STAGES:
        f = rd / s / "stage.json"
        if f.is_file():
            rec = json.loads(f.read_text())
            stages[s] = {"wall_s": rec.get("seconds"), "cpu_s": rec.get("cpu_seconds")}
    user, sys_ = after.ru_utime - before.ru_utime, after.ru_stime - before.ru_stime
    extra = {"traced_files_before": traced0, "traced_files_after": _traced_files()}
    if split and split_out.is_file():
        sd = json.loads(split_out.read_text())
        extra["jax_split"] = {"totals": sd["totals"], "cache_events": sd["cache_events"],
                              "top": sd["per_function"][:15]}
    return {**extra, "run_name": run_name, "wall_s": round(wall, 2), "cpu_s": round(user + sys_, 2),
            "user_s": round(user, 2), "sys_s": round(sys_, 2),
            "overhead_wall_s": round(wall - sum(v["wall_s"] or 0.0 for v in stages.values()), 2),
            "overhead_cpu_s": round(user + sys_ - sum(v["cpu_s"] or 0.0 for v in stages.values()), 2),
            "load_before": load0, "load_after": _loadavg(), "stages": stages}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=2, help="warm runs (each in a fresh run directory)")
    ap.add_argument("--prefix", default="bench", help="run_name prefix (a random suffix is added)")
    ap.add_argument("--fill", action="store_true", help="one run first to fill the compile cache (not reported)")
    ap.add_argument("--out", type=Path, default=None, help="write the results JSON here")
    ap.add_argument("--note", default="", help="free text stored with the results (code, machine)")
    ap.add_argument("--split", action="store_true", help="run under jax_split.py: tracing / lowering / compile seconds")
    ap.add_argument("overrides", nargs="*", help="Hydra overrides passed to pipelines.train (after --)")
    a = ap.parse_args()
    cwd = Path(__file__).resolve().parent.parent
    tag = uuid.uuid4().hex[:6]
    if a.fill:
        one_run(f"{a.prefix}-fill-{tag}", a.overrides, cwd, a.split)
    runs = []
    for i in range(a.runs):
        r = one_run(f"{a.prefix}-{tag}-{i}", a.overrides, cwd, a.split)
        runs.append(r)
        print(json.dumps(r), flush=True)
    doc = {"what": "python -m pipelines.train run_name=<new> progress=false " + " ".join(a.overrides),
           "date": time.strftime("%Y-%m-%d"), "cpus": os.cpu_count(), "cache": os.environ.get("FABRIC_JAX_CACHE", "default"),
           "note": a.note, "runs": runs}
    if a.out is not None:
        a.out.parent.mkdir(parents=True, exist_ok=True)
        a.out.write_text(json.dumps(doc, indent=1))


if __name__ == "__main__":
    main()
