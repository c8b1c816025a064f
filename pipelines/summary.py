"""The end-of-run summary: what each stage did, read from the stage records."""

from __future__ import annotations

import json
from pathlib import Path

from pipelines.engine import stage_summary


def print_summary(run_dir: Path, stages: list[str]) -> None:
    print(f"\nfabric_jax run: {run_dir}")
    for name in stages:
        s = stage_summary(run_dir, name)
        table = s.pop("table", None) if isinstance(s, dict) else None
        print(f"  {name:<12} " + ", ".join(f"{k}={_fmt(v)}" for k, v in s.items()))
        if table:
            print(table)


def _fmt(v):
    if isinstance(v, float):
        return f"{v:.4g}"
    if isinstance(v, (list, dict)):
        return json.dumps(v)[:80]
    return str(v)
