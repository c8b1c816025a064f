"""Test helper: the peak of Python allocations inside a block (for 'refused before allocating' checks)."""

from __future__ import annotations

import tracemalloc
from contextlib import contextmanager


@contextmanager
def traced_peak():
    """Trace allocations in the block; the yielded list holds the peak in bytes once the block ends."""
    peak: list[int] = []
    tracemalloc.start()
    try:
        yield peak
    finally:
        peak.append(tracemalloc.get_traced_memory()[1])
        tracemalloc.stop()
