"""The end-of-run summary: what each stage did, read from the stage records."""

from __future__ import annotations

import json
from pathlib import Path

from pipelines.engine import stage_seconds, stage_summary


def print_summary(run_dir: Path, stages: list[str]) -> None:
    """Print one line per stage: the wall seconds its computation took (when it was computed, not reused:
    ``stage.json``'s ``seconds``), the process CPU seconds (``cpu_seconds``, where recorded) and its summary
    values; then the totals."""
    print(f"\nfabric_jax run: {run_dir}")
    total, total_cpu = 0.0, 0.0
    for name in stages:
        s = stage_summary(run_dir, name)
        secs = stage_seconds(run_dir, name)
        cpu = stage_seconds(run_dir, name, "cpu_seconds")
        total += secs or 0.0
        total_cpu += cpu or 0.0
        took = f"{secs:7.1f} s " if secs is not None else "        - "
        took += f"(cpu {cpu:6.1f} s) " if cpu is not None else ""
        table = s.pop("table", None) if isinstance(s, dict) else None
        print(f"  {name:<12} {took}" + ", ".join(f"{k}={format_value(v)}" for k, v in s.items()))
        if table:
            print(table)
    print(f"  {'total':<12} {total:7.1f} s (cpu {total_cpu:6.1f} s) (stage computations as recorded; reused stages "
          "count their first run)")


#: width (characters) of one list or dict value on a summary line; longer ones end in "... +N more"
VALUE_WIDTH = 100


def format_value(v, width: int = VALUE_WIDTH) -> str:
    """One summary value as text; lists and dicts are cut between items, never inside one
    (the full values are in the stage's ``stage.json``)."""
    if isinstance(v, bool) or v is None:
        return json.dumps(v)
    if isinstance(v, float):
        return f"{v:.4g}"
    if isinstance(v, (list, tuple)):
        return _items([format_value(x, width) for x in v], "[", "]", width)
    if isinstance(v, dict):
        return _items([f"{k}: {format_value(x, width)}" for k, x in v.items()], "{", "}", width)
    return str(v)


def _items(items: list[str], open_: str, close: str, width: int) -> str:
    shown, used = [], len(open_) + len(close)
    for it in items:
        if shown and used + len(it) + 2 > width:
            return f"{open_}{', '.join(shown)}, ... +{len(items) - len(shown)} more{close}"
        shown.append(it)
        used += len(it) + 2
    return f"{open_}{', '.join(shown)}{close}"
