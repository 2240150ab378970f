"""Encode benchmark: numpy's float32 GEMM rate beside the numpy backend's projection and encode.

Run side by side in one process; medians of repeated runs; ratios reported. Full-size data points
(10 x 10 x 151 x 151) with the original implementation's K = 8 Y dictionaries when
../shared/reference-data is present, else random orthonormal ones.

    python bench/encode.py [--batch 4] [--repeats 3]
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import median_time  # noqa: E402

from sparsebtf.backends import NumpyBackend
from sparsebtf.ensemble import import_reference_bin, random_orthonormal

FLOP_PER_POINT_K = 2 * (2 * 151**3 * 100 + 2 * 10**3 * 22801)  # useful arithmetic of the four mode products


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
    backends = [NumpyBackend()]
    try:
        from sparsebtf.backends import get_backend

        backends.append(get_backend("opencl"))
    except Exception as err:  # a benchmark reports what it could not run
        print(f"opencl: not run ({err})")
    t_gemm = median_time(lambda: m @ m, a.repeats)
    gemm = 2 * 4096**3 / t_gemm / 1e9
    flop = FLOP_PER_POINT_K * ens.k * a.batch
    print(f"dictionaries: {'reference Y (K=8)' if ref.exists() else 'random (K=8)'}; batch {a.batch} full-size data points; medians of {a.repeats}")
    print(f"{'stage':<34}{'ms/point':>10}{'GFLOP/s':>10}{'vs sgemm':>10}")
    print(f"{'numpy sgemm 4096^2':<34}{'':>10}{gemm:>10.1f}{1.0:>10.2f}")
    res = {}
    for be in backends:
        t_proj = median_time(lambda: be.project(x, ens), a.repeats)
        t_enc = median_time(lambda: be.encode(x, ens, 885, 1e-5), a.repeats)
        res[be.name] = (t_proj, t_enc)
        for what, t in (("projection", t_proj), ("encode tau=885", t_enc)):
            r = flop / t / 1e9
            print(f"{be.name + ' ' + what:<34}{t / a.batch * 1e3:>10.1f}{r:>10.1f}{r / gemm:>10.2f}")
    if "opencl" in res:
        ocl = backends[1]

        def device_projection() -> None:
            ocl._project_device(x, ens)
            ocl.queue.finish()

        t_dev = median_time(device_projection, a.repeats)
        r = flop / t_dev / 1e9
        print(f"{'opencl projection (on device)':<34}{t_dev / a.batch * 1e3:>10.1f}{r:>10.1f}{r / gemm:>10.2f}")
        (pn, en), (po, eo) = res["numpy"], res["opencl"]
        dev = backends[1].device.name.strip()
        print(f"opencl device: {dev}")
        print(f"encode speed-up opencl vs numpy: {en / eo:.2f}x; device projection vs numpy projection: {pn / t_dev:.2f}x")
        print(f"opencl selection + compaction: {(eo - t_dev) / a.batch * 1e3:.1f} ms/point = {(eo - t_dev) / t_dev:.0%} of device projection")
        print("(opencl 'projection' above includes reading all K coefficient tensors back and reordering them on the host)")
    for name, (_, t_enc) in res.items():
        print(f"projected full UBO2014 material (1600 patches x 3 channels), {name} encode: {t_enc / a.batch * 4800 / 60:.1f} min")


if __name__ == "__main__":
    main()
