"""Shared timing helper of the benchmark scripts (they print medians; tests never time)."""

from __future__ import annotations

import statistics
import time


def median_ms(fun, repeat: int) -> float:
    """Median wall time of ``fun()`` over ``repeat`` calls, in ms."""
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fun()
        times.append(time.perf_counter() - t0)
    return 1e3 * statistics.median(times)
