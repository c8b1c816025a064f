"""Shared test fixtures. Tests may read ../shared (the reference data); the product never does."""

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("FABRIC_SHARED", REPO.parent / "shared"))
REFERENCE = SHARED / "reference"
BENCH = SHARED / "benchmarks"


@pytest.fixture(scope="session")
def shared_dir() -> Path:
    if not SHARED.is_dir():
        pytest.fail(f"reference data not found at {SHARED} (set FABRIC_SHARED)")
    return SHARED


@pytest.fixture(scope="session")
def reference_dir(shared_dir) -> Path:
    return shared_dir / "reference"


@pytest.fixture(scope="session")
def bench_dir(shared_dir) -> Path:
    return shared_dir / "benchmarks"
