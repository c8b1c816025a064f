"""Shared test fixtures. Tests read the vendored reference data in tests/data (the product never does).

``tests/data/reference/`` (GPL-3.0, from cangorur/human_robot_collaboration) and
``tests/data/benchmarks/`` (GPL-2.0, from AdaCompNUS/sarsop) are copies of the files the tests
read; see the README in each. ``FABRIC_SHARED`` (a directory holding ``reference/`` and
``benchmarks/``) overrides the location, e.g. to test against a fuller copy.
"""

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
DATA = Path(__file__).resolve().parent / "data"
SHARED = Path(os.environ["FABRIC_SHARED"]) if os.environ.get("FABRIC_SHARED") else DATA
REFERENCE = SHARED / "reference"
BENCH = SHARED / "benchmarks"


def pytest_configure(config):
    """Persist XLA compilations from the session's start, in every worker, where the pipeline keeps them
    (``$FABRIC_JAX_CACHE``, default ~/.cache/fabric_jax/jax; empty: off): test modules that compile the same
    program (the same solve or rollout shapes) compile it once, and a second run of the suite starts warm."""
    from pipelines.app import compilation_cache_dir

    path = compilation_cache_dir()
    if path:
        import jax

        jax.config.update("jax_compilation_cache_dir", path)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)


def pytest_xdist_auto_num_workers(config):
    """``-n auto`` (pyproject's addopts): one worker per core the process may use, at most 4. The suite is
    mostly XLA compiles, one core each; a test module stays on one worker (``--dist loadfile``), so its
    module fixtures are built once. Each worker peaks near 2 GB, hence the cap."""
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    return max(1, min(cores, 4))


@pytest.fixture(scope="session")
def shared_dir() -> Path:
    """The directory holding ``reference/`` and ``benchmarks/`` (tests/data unless FABRIC_SHARED)."""
    for d in (REFERENCE, BENCH):
        if not d.is_dir():
            pytest.fail(f"reference data not found at {d} (FABRIC_SHARED={os.environ.get('FABRIC_SHARED')!r})")
    return SHARED


@pytest.fixture(scope="session")
def reference_dir(shared_dir) -> Path:
    return shared_dir / "reference"


@pytest.fixture(scope="session")
def bench_dir(shared_dir) -> Path:
    return shared_dir / "benchmarks"


@pytest.fixture(scope="module", autouse=True)
def _free_compiled_programs_after_each_module():
    """Drop JAX's in-memory compiled programs after each test module. The suite runs ~70 modules in one
    process; without this their executables pile up (each module compiles its own solves and rollouts), and the
    full suite's process crashed inside an XLA compile late in the run."""
    yield
    import gc

    import jax

    jax.clear_caches()
    gc.collect()
