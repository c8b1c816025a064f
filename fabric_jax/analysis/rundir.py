"""Loading the parquet tables of a pipeline run directory (``outputs/<run_name>/``).

The layout is the stages' contract (one sub-folder per stage): ``humans/``, ``library/``,
``abps_models/``, ``evaluate/``. ``load_run(run_dir)`` reads them into a ``RunTables``;
a missing file or a missing column raises ``RunDirError`` naming the file, the stage that
writes it and the columns.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Mapping

import pandas as pd

__all__ = ["RunDirError", "RunTables", "TABLES", "load_run", "load_table"]


class RunDirError(FileNotFoundError):
    """A run directory lacks a table (or a table lacks a column); the message names both."""


@dataclasses.dataclass(frozen=True)
class TableSpec:
    stage: str
    file: str
    columns: tuple[str, ...]  # the columns the analyses read (the table may have more)


TABLES: dict[str, TableSpec] = {
    "types": TableSpec("humans", "types.parquet", ("type_id", "name", "kind")),
    "behaviour": TableSpec("humans", "behaviour.parquet",
                           ("type_id", "name", "kind", "success_rate", "human_success_rate", "warnings",
                            "duration", "n_steps")),
    "likelihood": TableSpec("humans", "likelihood.parquet", ("true_type", "model_type", "loglik", "rank")),
    "library_report": TableSpec("library", "report.parquet",
                                ("candidate", "name", "source", "mean_utility", "lower", "upper", "pruned",
                                 "cluster", "medoid", "kept", "reason")),
    "tasks": TableSpec("abps_models", "tasks.parquet",
                       ("policy_id", "type_id", "policy", "type", "utility", "task_success", "success_rate")),
    "performance": TableSpec("abps_models", "performance.parquet",
                             ("policy_id", "policy", "type_id", "type", "mu", "sigma")),
    "evaluation": TableSpec("evaluate", "evaluation.parquet",
                            ("scenario", "method", "seed", "task", "policy_changed", "switch", "utility",
                             "oracle_utility", "regret", "success_rate", "human_contribution", "efficiency",
                             "warnings")),
    "steps": TableSpec("abps_models", "steps.parquet",
                       ("pair", "task", "step", "policy_id", "type_id", "robot_action", "true_state")),
    "short_term": TableSpec("evaluate", "short_term.parquet",
                            ("controller", "type_id", "type", "seed", "task", "task_success",
                             "human_success_rate", "human_contribution", "efficiency", "warnings", "utility")),
}


@dataclasses.dataclass(frozen=True)
class RunTables:
    """The DataFrames of one run (a table not requested is None)."""

    run_dir: Path
    types: pd.DataFrame | None = None
    behaviour: pd.DataFrame | None = None
    likelihood: pd.DataFrame | None = None
    library_report: pd.DataFrame | None = None
    tasks: pd.DataFrame | None = None
    performance: pd.DataFrame | None = None
    evaluation: pd.DataFrame | None = None
    short_term: pd.DataFrame | None = None
    steps: pd.DataFrame | None = None

    def require(self, *names: str) -> None:
        """Refuse if any of ``names`` was not loaded."""
        missing = [n for n in names if getattr(self, n) is None]
        if missing:
            raise RunDirError(f"run {self.run_dir}: tables {missing} were not loaded "
                              f"(load_run(..., tables=...) must include them)")


def _path(run_dir: Path, spec: TableSpec, stage_dirs: Mapping[str, Path] | None) -> Path:
    base = Path(stage_dirs[spec.stage]) if stage_dirs and spec.stage in stage_dirs else run_dir / spec.stage
    return base / spec.file


def load_table(run_dir, name: str, stage_dirs: Mapping[str, Path] | None = None) -> pd.DataFrame:
    """One table by its name in ``TABLES``; checks that the file exists and has the needed columns."""
    if name not in TABLES:
        raise KeyError(f"load_table: unknown table {name!r}; tables: {', '.join(TABLES)}")
    spec = TABLES[name]
    path = _path(Path(run_dir), spec, stage_dirs)
    if not path.is_file():
        raise RunDirError(f"run directory {run_dir}: missing table {path} (table {name!r}, written by the "
                          f"{spec.stage!r} stage; run `python -m pipelines.{spec.stage}` or `pipelines.train`)")
    df = pd.read_parquet(path)
    lacking = [c for c in spec.columns if c not in df.columns]
    if lacking:
        raise RunDirError(f"{path}: missing columns {lacking} (table {name!r}; has {list(df.columns)})")
    if df.empty:
        raise RunDirError(f"{path}: table {name!r} has no rows")
    return df


def load_run(run_dir, tables=None, stage_dirs: Mapping[str, Path] | None = None) -> RunTables:
    """Read the tables of a run directory.

    tables: names from ``TABLES`` (default: all); stage_dirs: optional {stage: directory}
    overriding ``<run_dir>/<stage>`` (the report stage passes its inputs). Every missing
    file is named in one ``RunDirError``.
    """
    run_dir = Path(run_dir)
    if not run_dir.is_dir() and not stage_dirs:
        raise RunDirError(f"run directory {run_dir} does not exist (run `python -m pipelines.train` first, "
                          f"or set FABRIC_RUN_DIR)")
    names = tuple(TABLES) if tables is None else tuple(tables)
    for n in names:
        if n not in TABLES:
            raise KeyError(f"load_run: unknown table {n!r}; tables: {', '.join(TABLES)}")
    missing = {n: _path(run_dir, TABLES[n], stage_dirs) for n in names}
    missing = {n: p for n, p in missing.items() if not p.is_file()}
    if missing:
        stages = sorted({TABLES[n].stage for n in missing})
        raise RunDirError(f"run directory {run_dir}: missing tables {[str(p) for p in missing.values()]} "
                          f"(written by the stages {stages}; run `python -m pipelines.train`)")
    return RunTables(run_dir=run_dir, **{n: load_table(run_dir, n, stage_dirs) for n in names})
