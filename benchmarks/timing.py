"""The timing helper the benchmark scripts share (run them as ``python benchmarks/NAME.py``)."""

from __future__ import annotations

import time
from typing import Callable


def best_of(fn: Callable[[], object], repeats: int = 5) -> float:
    """Seconds of the fastest of ``repeats`` calls of ``fn``, after one warm-up call
    (allocator, oneDNN primitive cache); the minimum is the figure least disturbed by other load."""
    fn()
    times = []
    for _ in range(max(1, repeats)):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)
