"""Collect a Hydra multirun (``-m`` sweep) into one table.

Every job directory of the sweep (``multirun/<run_name>/<n>/``) contributes one row: its
overrides (one column per swept key), the scalar summaries of its stages
(``<stage>/<field>``), and, when the evaluate stage ran, the mean regret per selection
method (``regret/<method>``). Written as ``sweep.parquet`` and ``sweep.csv`` in the sweep
directory, automatically at the end of a multirun (``CollectSweep`` callback in
``conf/config.yaml``) or by hand: ``python -m pipelines.collect SWEEP_DIR``.
"""

from __future__ import annotations

import json
import logging
import sys
from pathlib import Path

import pandas as pd
from hydra.experimental.callback import Callback

log = logging.getLogger("fabric_jax.pipeline")


def _overrides(job: Path) -> dict:
    import yaml

    f = job / ".hydra" / "overrides.yaml"
    out = {}
    for item in yaml.safe_load(f.read_text()) or []:
        k, _, v = str(item).partition("=")
        out[k.lstrip("+~")] = v
    return out


def job_row(job: Path) -> dict:
    """One sweep job's overrides, stage summaries and regret by method."""
    row = {"job": job.name, **_overrides(job)}
    for rec in sorted(job.glob("*/stage.json")):
        stage = rec.parent.name
        try:
            summary = json.loads(rec.read_text()).get("summary", {})
        except ValueError:
            continue
        for k, v in summary.items():
            if isinstance(v, (int, float, str, bool)) or v is None:
                row[f"{stage}/{k}"] = v
    ev = job / "evaluate" / "evaluation.parquet"
    if ev.exists():
        df = pd.read_parquet(ev, columns=["method", "regret"])
        for m, r in df.groupby("method").regret.mean().items():
            row[f"regret/{m}"] = float(r)
    return row


def collect(sweep_dir: str | Path) -> pd.DataFrame:
    """The sweep table of ``sweep_dir`` (jobs ordered by number); also written beside it."""
    sweep_dir = Path(sweep_dir)
    jobs = [d for d in sweep_dir.iterdir() if d.is_dir() and (d / ".hydra" / "overrides.yaml").exists()]
    if not jobs:
        raise FileNotFoundError(f"{sweep_dir}: no sweep jobs (no <n>/.hydra/overrides.yaml)")
    jobs.sort(key=lambda d: (not d.name.isdigit(), int(d.name) if d.name.isdigit() else 0, d.name))
    table = pd.DataFrame([job_row(j) for j in jobs])
    table.to_parquet(sweep_dir / "sweep.parquet")
    table.to_csv(sweep_dir / "sweep.csv", index=False)
    return table


class CollectSweep(Callback):
    """Hydra callback: collect the sweep table when a multirun ends."""

    def on_multirun_end(self, config, **kwargs) -> None:
        sweep_dir = Path(config.hydra.sweep.dir)
        try:
            table = collect(sweep_dir)
        except FileNotFoundError as e:
            log.warning("collect: %s", e)
            return
        print(f"\nsweep of {len(table)} jobs -> {sweep_dir / 'sweep.parquet'}")
        print(table.to_string(index=False, max_colwidth=30))


def main(argv=None) -> int:
    args = sys.argv[1:] if argv is None else argv
    if len(args) != 1:
        print("usage: python -m pipelines.collect SWEEP_DIR", file=sys.stderr)
        return 2
    print(collect(args[0]).to_string(index=False, max_colwidth=30))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
