"""Encode benchmark: numpy's float32 GEMM rate beside the numpy backend's projection and encode.

Run side by side in one process; medians of repeated runs; ratios reported. Full-size data points
(10 x 10 x 151 x 151) with the original implementation's K = 8 Y dictionaries when
../shared/reference-data is present, else random orthonormal ones.

    python bench/encode.py [--batch 4] [--repeats 3]
"""
from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

import numpy as np

from sparsebtf.backends import NumpyBackend
from sparsebtf.ensemble import import_reference_bin, random_orthonormal

FLOP_PER_POINT_K = 2 * (2 * 151**3 * 100 + 2 * 10**3 * 22801)  # useful arithmetic of the four mode products


def median_time(fn, repeats: int) -> float:
    fn()  # warm-up: page faults and allocator
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--batch", type=int, default=4)
    ap.add_argument("--repeats", type=int, default=3)
    a = ap.parse_args()
    ref = Path(__file__).resolve().parents[2] / "shared" / "reference-data" / "DictEnsOrth4DY.bin"
    ens = import_reference_bin(ref) if ref.exists() else random_orthonormal(np.random.default_rng(0), 8, (10, 10, 151, 151))
    rng = np.random.default_rng(0)
    x = rng.random((a.batch, 10, 10, 151, 151), dtype=np.float32)
    m = rng.random((4096, 4096), dtype=np.float32)
    be = NumpyBackend()
    t_gemm = median_time(lambda: m @ m, a.repeats)
    gemm = 2 * 4096**3 / t_gemm / 1e9
    t_proj = median_time(lambda: be.project(x, ens), a.repeats)
    flop = FLOP_PER_POINT_K * ens.k * a.batch
    proj = flop / t_proj / 1e9
    t_enc = median_time(lambda: be.encode(x, ens, 885, 1e-5), max(1, a.repeats - 1))
    print(f"dictionaries: {'reference Y (K=8)' if ref.exists() else 'random (K=8)'}; batch {a.batch} full-size data points")
    print(f"{'stage':<28}{'ms/point':>10}{'GFLOP/s':>10}{'vs sgemm':>10}")
    print(f"{'numpy sgemm 4096^2':<28}{'':>10}{gemm:>10.1f}{1.0:>10.2f}")
    print(f"{'numpy projection (K=8)':<28}{t_proj / a.batch * 1e3:>10.1f}{proj:>10.1f}{proj / gemm:>10.2f}")
    print(f"{'numpy encode tau=885':<28}{t_enc / a.batch * 1e3:>10.1f}{flop / t_enc / 1e9:>10.1f}{'':>10}")
    try:
        from sparsebtf.backends import get_backend

        ocl = get_backend("opencl")
        t_ocl = median_time(lambda: ocl.project(x, ens), a.repeats)
        r = flop / t_ocl / 1e9
        print(f"{'opencl projection (K=8)':<28}{t_ocl / a.batch * 1e3:>10.1f}{r:>10.1f}{r / gemm:>10.2f}   [{ocl.device.name.strip()}]")
        print(f"opencl / numpy projection time: {t_ocl / t_proj:.2f}")
    except Exception as err:  # a benchmark reports what it could not run
        print(f"opencl projection: not run ({err})")
    print(f"selection share of encode: {(t_enc - t_proj) / t_enc:.0%}")
    print(f"projected full UBO2014 material (1600 patches x 3 channels), numpy encode: {t_enc / a.batch * 4800 / 60:.1f} min")


if __name__ == "__main__":
    main()
