"""``fabric-solve`` beside SARSOP's ``pomdpsol`` on the same models, same time limits, same machine.

    bash tools/build_sarsop.sh                      # once: SARSOP from source into build/sarsop/
    python benchmarks/bench_sarsop.py [--models tag rs44 rs57 rs78 user_study simulation hallway hallway2]
                                      [--time-limits 10 100] [--long-models rs57 user_study]
                                      [--belief-points 64] [--memory-limit 4GB] [--out result.json]
                                      [--solvers ours sarsop] [--clock wall|cpu]

Every (model, time limit) runs both solvers one after the other in fresh processes:

- ours: ``python -m fabric_jax.solvers.cli MODEL --time-limit T --memory-limit M --belief-points N`` (the anytime
  solve; since 2026-12-19b the limit counts the whole solve, compiles included (reported apart as ``compile_s``),
  not the process start or the model's generation; before, it counted solving after the first compile);
- SARSOP: ``pomdpsol MODEL --timeout T`` (its ``Time`` column counts solving after parsing/initial bounds).

The models and their files (both solvers read the same model):

- ``tag``: ``generators.tag()`` written as Cassandra ``.pomdp`` (870 states);
- ``rsNK``: RockSample(n, k); ours from ``generator:rock_sample:n=N,k=K`` (``SparsePOMDP`` lists), SARSOP from
  ``generators.rock_sample_pomdpx(n, k)`` (factored POMDPX, robot ``fullyObs``), the same model
  (tests/test_pomdpx_factored.py checks the factored file reads back to the generator's model);
- ``user_study``, ``simulation``: the shipped A-POMDPs (``models.library``) written as ``.pomdp``;
- ``hallway``, ``hallway2``: SARSOP's own ``examples/POMDP/Hallway{,2}.pomdp`` (from its source tree).

Clocks: ours' limit is wall-clock seconds (``--clock cpu``: CPU seconds of the process, all threads, as
``fabric-solve --clock cpu``); SARSOP's is CPU seconds (``std::clock``), so on a loaded CPU its 10 s take longer
in wall time. Both are recorded (``wall_s``; ``cpu_s`` user + system of the process).

Recorded per run: lower and upper bound at b0, wall and CPU seconds of the process, peak RSS of that process
(GNU time's maximum resident set size: Python and XLA included for ours), the 1-minute load average before and after
(the CPU is shared), ours' iterations and compile seconds, SARSOP's own last ``Time`` row.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
ROCKS = {"rs44": (4, 4), "rs57": (5, 7), "rs78": (7, 8)}
MODELS = ["tag", "rs44", "rs57", "rs78", "user_study", "simulation", "hallway", "hallway2"]


def model_files(name: str, workdir: Path, sarsop_dir: Path):
    """(ours' PATH argument, SARSOP's model file, (S, A, Z)) for a benchmark name."""
    from fabric_jax.models import generators, library
    from fabric_jax.models.cassandra import read_pomdp, write_pomdp

    if name in ROCKS:
        n, k = ROCKS[name]
        path = workdir / f"{name}.pomdpx"
        generators.rock_sample_pomdpx(n, k, path=path)
        m = generators.rock_sample(n, k, sparse=True)
        return f"generator:rock_sample:n={n},k={k}", path, (m.n_states, m.n_actions, m.n_obs)
    if name in ("hallway", "hallway2"):
        path = sarsop_dir / "examples" / "POMDP" / ("Hallway.pomdp" if name == "hallway" else "Hallway2.pomdp")
        if not path.is_file():
            raise FileNotFoundError(f"{path}: run tools/build_sarsop.sh first (it unpacks SARSOP's examples)")
        m = read_pomdp(path)
        return str(path), path, (m.n_states, m.n_actions, m.n_obs)
    m = generators.tag() if name == "tag" else library.base_apomdp(name)
    path = workdir / f"{name}.pomdp"
    write_pomdp(m, path)
    return str(path), path, (m.n_states, m.n_actions, m.n_obs)


def _run(cmd, cwd):
    """Run cmd; (rc, stdout, stderr, wall seconds, peak RSS MiB of that process, CPU seconds (user + system),
    load before, load after). Peak and CPU come from GNU time (``%M %U %S``): a child forked straight from this
    Python process would count the parent's pages it held before exec."""
    load0 = os.getloadavg()[0]
    stats_file = Path(cwd) / "time.txt"
    t0 = time.perf_counter()
    proc = subprocess.run(["/usr/bin/time", "-f", "%M %U %S", "-o", str(stats_file), *cmd], cwd=cwd,
                          capture_output=True, text=True)
    wall = time.perf_counter() - t0
    last = stats_file.read_text().strip().splitlines()[-1].split() if stats_file.is_file() else []
    try:
        rss, cpu = int(last[0]) / 1024, float(last[1]) + float(last[2])
    except (IndexError, ValueError):
        rss = cpu = None
    return proc.returncode, proc.stdout, proc.stderr, wall, rss, cpu, load0, os.getloadavg()[0]


def run_ours(arg, limit, args, workdir):
    cmd = [sys.executable, "-m", "fabric_jax.solvers.cli", arg, "--time-limit", str(limit), "--belief-points",
           str(args.belief_points), "--memory-limit", args.memory_limit, "--out", str(workdir / "ours.policy"),
           "--clock", args.clock, *args.ours_args]
    rc, out, err, wall, rss, cpu, l0, l1 = _run(cmd, workdir)
    row = {"solver": "fabric-solve", "rc": rc, "wall_s": round(wall, 2), "peak_rss_mib": None if rss is None else round(rss, 1),
           "cpu_s": cpu,
           "load_before": l0, "load_after": l1}
    if rc == 0:
        rec = json.loads(out.strip().splitlines()[-1])
        row.update(lower=rec["lower"], upper=rec["upper"], iterations=rec["iterations"],
                   compile_s=rec["compile_seconds"], solve_s=rec["seconds"])
    est = [ln for ln in err.splitlines() if "estimated peak" in ln]
    row["estimate"] = est[0] if est else None
    if rc != 0:
        row["stderr"] = err.strip()[-1500:]
    return row


_ROW = re.compile(r"^\s*([0-9.]+)\s+(\d+)\s+(\d+)\s+(-?[0-9.eE+-]+)\s+(-?[0-9.eE+-]+)\s+(-?[0-9.eE+-]+)\s+(\d+)\s+(\d+)\s*$")


def parse_sarsop(text: str):
    """The last progress row of pomdpsol's table: Time, #Trial, #Backup, LBound, UBound, Precision, #Alphas,
    #Beliefs; None when there is none."""
    rows = [m.groups() for m in map(_ROW.match, text.splitlines()) if m]
    if not rows:
        return None
    t, trial, backup, lb, ub, prec, alphas, beliefs = rows[-1]
    return {"time_s": float(t), "trials": int(trial), "backups": int(backup), "lower": float(lb), "upper": float(ub),
            "alphas": int(alphas), "beliefs": int(beliefs)}


def run_sarsop(path, limit, args, workdir):
    exe = Path(args.sarsop_dir) / "src" / "pomdpsol"
    cmd = [str(exe), str(path), "--timeout", str(limit), "--output", str(workdir / "sarsop.policy")]
    rc, out, err, wall, rss, cpu, l0, l1 = _run(cmd, workdir)
    row = {"solver": "sarsop", "rc": rc, "wall_s": round(wall, 2), "peak_rss_mib": None if rss is None else round(rss, 1),
           "cpu_s": cpu,
           "load_before": l0, "load_after": l1}
    last = parse_sarsop(out)
    if last:
        row.update(last)
    if rc != 0 or not last:
        row["output"] = (out + err).strip()[-1500:]
    return row


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--models", nargs="+", default=MODELS, choices=MODELS)
    p.add_argument("--time-limits", nargs="+", type=float, default=[10.0, 100.0])
    p.add_argument("--long-models", nargs="*", default=None,
                   help="models run at limits above the first (default: every model)")
    p.add_argument("--belief-points", type=int, default=64)
    p.add_argument("--memory-limit", default="4GB")
    p.add_argument("--sarsop-dir", default=str(ROOT / "build" / "sarsop"))
    p.add_argument("--out", default=None)
    p.add_argument("--clock", choices=["wall", "cpu"], default="wall", help="what ours' --time-limit counts")
    p.add_argument("--solvers", nargs="+", default=["ours", "sarsop"], choices=["ours", "sarsop"],
                   help="which side(s) to run (default both; one side alone where the CPU is shared)")
    p.add_argument("--ours-args", default="", help="further fabric-solve options, one string, e.g. "
                   "'--expansion trials --trials 8'")
    args = p.parse_args(argv)
    args.ours_args = args.ours_args.split()
    exe = Path(args.sarsop_dir) / "src" / "pomdpsol"
    if not exe.is_file():
        sys.exit(f"bench_sarsop: {exe} not found: run tools/build_sarsop.sh first")
    commit = (Path(args.sarsop_dir) / "COMMIT").read_text().strip() if (Path(args.sarsop_dir) / "COMMIT").is_file() else None
    rows = []
    result = {"benchmark": "bench_sarsop", "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
              "command": " ".join([Path(sys.executable).name, *sys.argv]), "host": platform.processor() or platform.machine(),
              "cpu_count": os.cpu_count(), "sarsop_commit": commit, "belief_points": args.belief_points,
              "memory_limit": args.memory_limit, "clock": args.clock, "ours_args": args.ours_args, "rows": rows}
    print("| model | S / A / Z | limit s | solver | lower | upper | wall s | peak RSS MiB | load |", flush=True)
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- |", flush=True)
    with tempfile.TemporaryDirectory() as td:
        work = Path(td)
        for i, limit in enumerate(args.time_limits):
            names = args.models if i == 0 or args.long_models is None else [m for m in args.models if m in args.long_models]
            for name in names:
                ours_arg, sarsop_path, shape = model_files(name, work, Path(args.sarsop_dir))
                runs = {"ours": lambda: run_ours(ours_arg, limit, args, work),
                        "sarsop": lambda: run_sarsop(sarsop_path, limit, args, work)}
                for row in (runs[s]() for s in args.solvers):
                    row.update(model=name, shape=list(shape), time_limit=limit)
                    rows.append(row)
                    lo, up = row.get("lower"), row.get("upper")
                    fmt = (lambda x: "–" if x is None else f"{x:.3f}")
                    print(f"| {name} | {shape[0]} / {shape[1]} / {shape[2]} | {limit:g} | {row['solver']} | {fmt(lo)} | "
                          f"{fmt(up)} | {row['wall_s']:.1f} | {fmt(row['peak_rss_mib'])} | "
                          f"{row['load_before']:.1f}→{row['load_after']:.1f} |"
                          + ("" if row["rc"] == 0 else f" rc={row['rc']}"), flush=True)
                if args.out:  # after every model: a cut-off run keeps what it measured
                    Path(args.out).write_text(json.dumps(result, indent=2))
    if args.out:
        print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
