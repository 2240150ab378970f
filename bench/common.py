"""Shared by the benchmark scripts."""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable


def median_time(fn: Callable[[], object], repeats: int) -> float:
    """Median wall time of ``fn`` over ``repeats`` runs, after one warm-up (page faults, allocators, caches)."""
    fn()
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times)


def round_robin(fns: dict[str, Callable[[], object]], repeats: int, pause: float = 0.5) -> dict[str, float]:
    """Median wall time of each function, run once per round in turn with a pause before each
    (PoCL's and BLAS's worker threads spin for a while after their work; this lets them settle),
    after one warm-up each, so the machine's slow and fast spells hit all alike."""
    times: dict[str, list[float]] = {name: [] for name in fns}
    for fn in fns.values():
        fn()  # warm-up: compilation, buffers, page faults
    for _ in range(repeats):
        for name, fn in fns.items():
            time.sleep(pause)
            t = time.perf_counter()
            fn()
            times[name].append(time.perf_counter() - t)
    return {name: statistics.median(v) for name, v in times.items()}
