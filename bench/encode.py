"""Encode benchmark: numpy's float32 GEMM rate beside the backends' projection and encode, and
the projection plus 4 tau selection that the global allocation runs per batch.

Run side by side in one process; medians of repeated runs; ratios reported. Full-size data points
(10 x 10 x 151 x 151) with the original implementation's K = 8 Y dictionaries when
../shared/reference-data is present, else random orthonormal ones. Uniform random points, and
(``--real``) as many Y patches of a synthetic leather; on those the OpenCL encode also runs with
the selection's old second-compaction bound ("limit 4"), beside the current one.

    python bench/encode.py [--batch 4] [--repeats 3] [--real]
"""

from __future__ import annotations

import argparse
import statistics
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import recompact_limited, round_robin  # noqa: E402

from sparsebtf.backends import NumpyBackend
from sparsebtf.ensemble import import_reference_bin, random_orthonormal

FLOP_PER_POINT_K = 2 * (2 * 151**3 * 100 + 2 * 10**3 * 22801)  # useful arithmetic of the four mode products


def leather_points(n: int) -> np.ndarray:
    """(n, 10, 10, 151, 151) Y patches of a synthetic leather (seed 1), as an encode reads them."""
    import tempfile

    from sparsebtf.compress import channels_of
    from sparsebtf.directions import builtin
    from sparsebtf.store import ingest
    from sparsebtf.synth import SynthSource

    side = 10 * int(np.ceil(np.sqrt(n)))
    with tempfile.TemporaryDirectory() as tmp:
        st = ingest(SynthSource("leather", side, builtin("ubo2014"), seed=1), Path(tmp) / "st", 10)
        points = channels_of(st.read_patches(0, n))[0]
        st.close()
    return np.ascontiguousarray(points)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--batch", type=int, default=4)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--real", action="store_true", help="also encode real (synthetic leather) Y patches")
    a = ap.parse_args()
    ref = Path(__file__).resolve().parents[2] / "shared" / "reference-data" / "DictEnsOrth4DY.bin"
    ens = (
        import_reference_bin(ref)
        if ref.exists()
        else random_orthonormal(np.random.default_rng(0), 8, (10, 10, 151, 151))
    )
    rng = np.random.default_rng(0)
    x = rng.random((a.batch, 10, 10, 151, 151), dtype=np.float32)
    m = rng.random((4096, 4096), dtype=np.float32)
    backends = [NumpyBackend()]
    try:
        from sparsebtf.backends import get_backend

        backends.append(get_backend("opencl"))
    except Exception as err:  # a benchmark reports what it could not run
        print(f"opencl: not run ({err})")
    flop = FLOP_PER_POINT_K * ens.k * a.batch
    stages = {"numpy sgemm 4096^2": lambda: m @ m}
    for be in backends:
        stages[f"{be.name} projection"] = lambda be=be: be.project(x, ens)
        stages[f"{be.name} encode tau=885"] = lambda be=be: be.encode(x, ens, 885, 1e-5)
        # what the global allocation runs instead: projection and 4 tau candidates, kept on the device
        stages[f"{be.name} global: candidates 4x885"] = lambda be=be: be.candidates(x, ens, 4 * 885)
    if len(backends) > 1:
        ocl = backends[1]

        def device_projection() -> None:
            ocl._project_device(x, ens)
            ocl.queue.finish()

        stages["opencl projection (on device)"] = device_projection
        split: list[dict] = []

        def encode_split() -> None:
            ocl.encode(x, ens, 885, 1e-5)
            split.append(dict(ocl.last_timings))

        stages["opencl encode tau=885"] = encode_split
        if a.real:
            real = leather_points(a.batch)
            stages["opencl encode, leather Y"] = lambda: ocl.encode(real, ens, 885, 1e-5)
            stages["opencl encode, leather Y, limit 4"] = lambda: recompact_limited(4, ocl.encode, real, ens, 885, 1e-5)
            limited = stages["opencl encode, leather Y, limit 4"]
            for label, run in (("now", stages["opencl encode, leather Y"]), ("4", limited)):
                before = ocl.selection_fallbacks
                run()
                print(
                    f"leather Y, limit {label}: {ocl.selection_fallbacks - before} batch(es) fell back to the exact cuts"
                )
    med = round_robin(stages, a.repeats)
    gemm = 2 * 4096**3 / med["numpy sgemm 4096^2"] / 1e9
    print(
        f"dictionaries: {'reference Y (K=8)' if ref.exists() else 'random (K=8)'}; batch {a.batch} full-size data points; "
        f"medians of {a.repeats} round-robin rounds"
    )
    print(f"{'stage':<34}{'ms/point':>10}{'GFLOP/s':>10}{'vs sgemm':>10}")
    print(f"{'numpy sgemm 4096^2':<34}{'':>10}{gemm:>10.1f}{1.0:>10.2f}")
    for name, t in med.items():
        if name.startswith("numpy sgemm"):
            continue
        r = flop / t / 1e9
        print(f"{name:<34}{t / a.batch * 1e3:>10.1f}{r:>10.1f}{r / gemm:>10.2f}")
    if len(backends) > 1:
        t_dev, en, eo, pn = (
            med[k]
            for k in (
                "opencl projection (on device)",
                "numpy encode tau=885",
                "opencl encode tau=885",
                "numpy projection",
            )
        )
        print(f"opencl device: {backends[1].device.name.strip()}")
        print(
            f"encode speed-up opencl vs numpy: {en / eo:.2f}x; device projection vs numpy projection: {pn / t_dev:.2f}x"
        )
        sp = [d["selection"] / d["projection"] for d in split[1:]]
        sel = statistics.median(d["selection"] for d in split[1:])
        print(
            f"opencl selection (histograms, compaction, exact finish and membership on the device, read-back), timed inside each encode: "
            f"{sel / a.batch * 1e3:.1f} ms/point = {statistics.median(sp):.0%} of that call's projection "
            f"(range {min(sp):.0%}-{max(sp):.0%})"
        )
        print(
            "(opencl 'projection' above includes reading all K coefficient tensors back and reordering them on the host)"
        )
    runs = [(be.name, f"{be.name} encode tau=885") for be in backends]
    runs += [("opencl, at leather Y's rate", "opencl encode, leather Y")] if "opencl encode, leather Y" in med else []
    for name, key in runs:
        print(
            f"projected full UBO2014 material (1600 patches x 3 channels), {name} encode: "
            f"{med[key] / a.batch * 4800 / 60:.1f} min"
        )


if __name__ == "__main__":
    main()
