"""Shared by the benchmark scripts."""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable

import numpy as np


def median_time(fn: Callable[[], object], repeats: int) -> float:
    """Median wall time of ``fn`` over ``repeats`` runs, after one warm-up (page faults, allocators, caches)."""
    fn()
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times)


def recompact_limited(limit: int, fn: Callable[..., object], *args: object) -> object:
    """``fn(*args)`` with the OpenCL selection's second compaction bounded at ``limit`` allowances
    (``RECOMPACT_LIMIT``; 4 before the fifteenth session), to time the old bound beside the new."""
    from sparsebtf.backends import opencl

    before, opencl.RECOMPACT_LIMIT = opencl.RECOMPACT_LIMIT, limit
    try:
        return fn(*args)
    finally:
        opencl.RECOMPACT_LIMIT = before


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


def view_pair(ds) -> dict[str, tuple[int, int]]:
    """(light, view) indices of the frontal and the most grazing sampled direction of a set."""
    front, graze = int(np.argmin(ds.theta_deg)), int(np.argmax(ds.theta_deg))
    return {"frontal": (front, front), "grazing": (graze, graze)}


def image_grid(path, rows: dict[str, list[tuple[str, np.ndarray]]], title: str) -> None:
    """One PNG: a row of tiles per direction, each row tone-mapped with its first tile's exposure
    (the original's), so brightness compares across the row."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from sparsebtf.formats.images import tonemap_png

    cols = max(len(t) for t in rows.values())
    fig, ax = plt.subplots(len(rows), cols, figsize=(2.5 * cols, 2.7 * len(rows)), squeeze=False)
    for r, (name, tiles) in enumerate(rows.items()):
        exposure = 1.0 / max(float(np.percentile(tiles[0][1], 99)), 1e-12)
        for c in range(cols):
            ax[r, c].axis("off")
            if c < len(tiles):
                ax[r, c].imshow(tonemap_png(tiles[c][1], exposure), interpolation="nearest")
                ax[r, c].set_title(f"{name}: {tiles[c][0]}", fontsize=7)
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=72)
    plt.close(fig)
