"""Human-type fit benchmark: ``fabric_jax.learning.types.fit_types`` on a step table.

    python benchmarks/bench_type_fit.py STEPS.parquet [--grid-points 3] [--steps 20] [--humans N]
                                        [--repeat 2] [--out result.json]

STEPS.parquet: a step table with ``code9``/``robot_action`` (e.g. a run's
``abps_models/steps.parquet``; the default run's has 16 humans, 1,920 sequences, 30,554 steps).
Every logged human is fitted in one ``fit_types`` call, as ``python -m pipelines.fit`` does.
Reported per call: wall and process CPU seconds (all threads; on a shared machine the CPU time
is the steadier figure), the seconds in each phase (grid start, refinement, curvature), the
refinement steps taken; the first call includes the compiles, later ones do not.
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import os
import platform
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("steps_table", type=Path)
    ap.add_argument("--grid-points", type=int, default=3)
    ap.add_argument("--steps", type=int, default=20, help="cap on Adam refinement steps")
    ap.add_argument("--humans", type=int, default=None, help="fit only the first N humans")
    ap.add_argument("--repeat", type=int, default=2)
    ap.add_argument("--out", default=None)
    a = ap.parse_args(argv)

    import jax
    import pandas as pd

    from fabric_jax.learning.types import fit_types, type_data_from_table

    data = list(type_data_from_table(pd.read_parquet(a.steps_table), source=str(a.steps_table)).values())
    data = data[: a.humans] if a.humans else data
    calls = []
    for _ in range(a.repeat):
        c0, w0 = time.process_time(), time.perf_counter()
        marks = {}

        def tick(done, total, phase):
            key = phase.split(":")[0].split(" ")[0]
            marks.setdefault(key, time.perf_counter() - w0)

        fits = fit_types(data, grid_points=a.grid_points, steps=a.steps, progress=tick)
        wall, cpu = time.perf_counter() - w0, time.process_time() - c0
        order = [k for k in ("grid", "refining", "curvature", "done") if k in marks]
        phases = {k: round(marks[order[i + 1]] - marks[k], 2) for i, k in enumerate(order[:-1])}
        calls.append(dict(wall_s=round(wall, 2), cpu_s=round(cpu, 2), phases_wall_s=phases,
                          refinement_steps=max(len(f.history) for f in fits)))
        print(json.dumps(calls[-1]), flush=True)
    res = dict(benchmark="type_fit", date=dt.date.today().isoformat(), host=platform.node(),
               cpu=platform.processor() or platform.machine(), cores=os.cpu_count(),
               device=str(jax.devices()[0]), table=str(a.steps_table), humans=len(data),
               sequences=sum(len(d["codes"]) for d in data), steps=int(sum(d["mask"].sum() for d in data)),
               grid_points=a.grid_points, max_steps=a.steps, calls=calls,
               command=" ".join([Path(sys.argv[0]).name] + (argv if argv is not None else sys.argv[1:])))
    print(json.dumps(res))
    if a.out:
        Path(a.out).write_text(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
