"""A tiny end-to-end pipeline run, shared by the report and notebook tests.

``tiny_run`` runs ``python -m pipelines.train experiment=tiny hydra.run.dir=<tmp>`` once per
test session and returns the run directory: the first module that asks for it runs it, the others reuse
the directory, on every xdist worker (the run lies in the workers' common temporary root, under a file
lock). Import the fixture into a test module with
``from tests.fixtures_tiny_run import tiny_run  # noqa: F401``.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
from filelock import FileLock

REPO = Path(__file__).resolve().parent.parent
TIMEOUT_S = 900

_CACHE: dict[str, Path] = {}


def run_tiny_pipeline(run_dir: Path, *overrides: str) -> Path:
    """Run the whole pipeline at ``experiment=tiny`` into ``run_dir``; fail with its log on error."""
    cmd = [sys.executable, "-m", "pipelines.train", "experiment=tiny", f"hydra.run.dir={run_dir}",
           "progress=false", *overrides]
    env = dict(os.environ, PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    proc = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=TIMEOUT_S)
    if proc.returncode != 0:
        pytest.fail(f"tiny pipeline run failed (rc {proc.returncode}): {' '.join(cmd)}\n"
                    f"--- stdout\n{proc.stdout[-4000:]}\n--- stderr\n{proc.stderr[-8000:]}", pytrace=False)
    return run_dir


@pytest.fixture(scope="session")
def tiny_run(tmp_path_factory) -> Path:
    """The run directory of one tiny pipeline run (session-scoped: computed once for all xdist workers)."""
    if "dir" not in _CACHE:
        root = tmp_path_factory.getbasetemp()
        if os.environ.get("PYTEST_XDIST_WORKER"):  # each worker's basetemp is a folder of the session's common root
            root = root.parent
        run_dir, done = root / "tiny_run" / "run", root / "tiny_run" / "done"
        run_dir.parent.mkdir(parents=True, exist_ok=True)
        with FileLock(str(root / "tiny_run.lock")):
            if not done.exists():
                run_tiny_pipeline(run_dir)
                done.write_text("ok\n")
        _CACHE["dir"] = run_dir
    return _CACHE["dir"]
