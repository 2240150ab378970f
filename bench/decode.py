"""Decoding speed from an archive of the paper's configuration (400 x 400 texels, 10 x 10 patches,
151 x 151 directions, K = 8, SparseBTF(32): every patch at tau = 885 / 64 / 64 coefficients).

The archive's coefficients are random (decoding cost does not depend on their values), so no
22 GB BTF is needed. Prints medians of one sampled angular image, one interpolated (gaussian, 3 x 3
directions) image, a batch of 16 interpolated images, a crop and one texel's full table, numpy and
OpenCL side by side (ratio = numpy / OpenCL time): called back to back (a renderer's sequence of
requests) and, round robin, each after a pause (a request after idle: worker threads asleep,
caches cold). Then per backend a data point's reconstruction
(one channel) and full decode (three channels to RGB) beside its projection on K = 8 dictionaries.

Then the same archive as the defaults often write it: with a shared angular base (3 components,
Y 2 and V 1, as on leather) and/or a fitted border filter (depth 2). Their images are finished on
the device (``Finish``: filter, crop, base, colour); the column "host finish" is the same decode
with that last step in numpy on the host, as before it moved (the OpenCL decode to YUV, then
:func:`~sparsebtf.backends.finished` and the colour matrix), round robin; the device finish also
back to back, as the first table's "in sequence" columns.

    python bench/decode.py [--repeats 5]
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import median_time, round_robin  # noqa: E402

from sparsebtf.angular_base import Base
from sparsebtf.archive import ChannelData, write_archive
from sparsebtf.backends import NumpyBackend, finished, get_backend
from sparsebtf.btf import BTFMeta
from sparsebtf.decode import Decoder
from sparsebtf.directions import builtin
from sparsebtf.ensemble import random_orthonormal

IDLE_S = 0.2  # a pause before each timed call of the idle columns: worker threads asleep again
FLOP_PER_POINT_K = 2 * (2 * 151**3 * 100 + 2 * 10**3 * 22801)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=int, default=5)
    a = ap.parse_args()
    rng = np.random.default_rng(0)
    dims = (10, 10, 151, 151)
    ds = builtin("ubo2014")
    ens = {c: random_orthonormal(rng, 8, dims).rounded_float16() for c in "YUV"}
    chans = {}
    for c, tau in zip("YUV", (885, 64, 64)):
        counts = np.full(1600, tau)
        locs = np.concatenate([np.sort(rng.choice(2280100, tau, replace=False)) for _ in range(1600)])
        chans[c] = ChannelData(
            rng.integers(0, 8, 1600), counts, locs, rng.standard_normal(1600 * tau).astype(np.float32)
        )
    meta = BTFMeta(400, 400, ds, ds)
    header = {
        "meta": meta.to_dict(),
        "patch": 10,
        "rows": 40,
        "cols": 40,
        "padding": [0, 0],
        "data_point": list(dims),
        "params": {"tau": [885, 64, 64]},
        "normalised": False,
    }
    with tempfile.TemporaryDirectory() as tmp:
        path = write_archive(Path(tmp) / "paper.sbtf", header, ens, chans)
        decoders = [Decoder(path, NumpyBackend())]
        try:
            decoders.append(Decoder(path, get_backend("opencl")))
        except Exception as err:  # a benchmark reports what it could not run
            print(f"opencl: not run ({err})")
        print(f"archive: {path.stat().st_size} bytes (paper configuration, SparseBTF(32))")
        names = [d.backend.name for d in decoders]
        print(
            f"in sequence (back to back), then after {IDLE_S} s idle (round robin); ratio = numpy / opencl in sequence"
        )
        print(
            f"{'operation':<52}"
            + "".join(f"{n + ' ms':>15}" for n in names + [n + " idle" for n in names])
            + f"{'ratio':>8}"
        )
        dirs = np.column_stack(
            [rng.uniform(0, 75, 16), rng.uniform(-180, 180, 16), rng.uniform(0, 75, 16), rng.uniform(-180, 180, 16)]
        )
        rows = [
            ("one sampled 400x400 RGB angular image", lambda d: d.angular_image(40, 100)),
            (
                "one interpolated image (gaussian, 3x3 dirs)",
                lambda d: d.interpolated_image(33.0, 47.0, 61.0, -150.0, "gaussian"),
            ),
            ("16 interpolated images in one batch, per image", lambda d: d.interpolated_images(dirs, "gaussian")),
            ("one 100x100 crop of a sampled image", lambda d: d.angular_image(40, 100, (150, 150, 100, 100))),
            ("one texel's 151x151 table", lambda d: d.texel(123, 321)),
        ]
        for name, fn in rows:
            per = 16 if name.startswith("16") else 1
            ts = [median_time(functools.partial(fn, d), a.repeats) / per for d in decoders]
            idle = round_robin({d.backend.name: functools.partial(fn, d) for d in decoders}, a.repeats, IDLE_S)
            ts += [t / per for t in idle.values()]
            ratio = f"{ts[0] / ts[1]:>8.2f}" if len(decoders) > 1 else ""
            print(f"{name:<52}" + "".join(f"{t * 1e3:>15.1f}" for t in ts) + ratio)
        ids = np.arange(4)
        y = chans["Y"]
        x = rng.random((4,) + dims, dtype=np.float32)
        print(f"{'per data point, 4 at a time':<52}{'ms':>12}{'vs proj.':>10}")
        for d in decoders:
            be, reps = d.backend, max(1, a.repeats // 2)
            tp = median_time(lambda: be.project(x, ens["Y"]), reps) / 4
            tr = (
                median_time(
                    lambda: be.reconstruct(
                        y.dictionary[:4], y.counts[:4], y.locations[: 4 * 885], y.values[: 4 * 885], ens["Y"]
                    ),
                    reps,
                )
                / 4
            )
            tf = median_time(lambda: d.patches(ids), reps) / 4
            for name, t in (
                (f"projection, Y, K = 8, {be.name}", tp),
                (f"reconstruction, Y (tau 885), {be.name}", tr),
                (f"full decode, 3 channels to RGB, {be.name}", tf),
            ):
                print(f"{name:<52}{t * 1e3:>12.1f}{t / tp:>10.2f}")
        if len(decoders) > 1:
            extras(Path(tmp), header, ens, chans, decoders[1].backend, dirs, rng, a.repeats)


def host_finished(dec: Decoder):
    """``dec`` with the images' last step on the host: its backend's requests lose their
    ``finish``, which numpy then applies with the colour matrix and the clamp."""
    inner = dec.backend

    class HostFinish:
        name = inner.name

        def images(self, req):
            if req.finish is None:
                return inner.images(req)
            raw = inner.images(dataclasses.replace(req, matrix=np.eye(3, dtype=np.float32), floor=None, finish=None))
            out = np.tensordot(finished(raw, req.finish), req.matrix, axes=([3], [1]))
            return np.maximum(out, np.float32(req.floor), out=out) if req.floor is not None else out

        def __getattr__(self, op):
            return getattr(inner, op)

    dec.backend = HostFinish()
    return dec


def extras(tmp: Path, header: dict, ens: dict, chans: dict, backend, dirs: np.ndarray, rng, repeats: int) -> None:
    """The archive with a base, a border filter and both: OpenCL with the device finish beside the host's."""
    base = Base(
        np.array([0, 0, 2]),
        rng.standard_normal((151 * 151, 3)).astype(np.float16).astype(np.float32),
        rng.standard_normal((400, 400, 3)).astype(np.float16).astype(np.float32),
    )
    deblock = {"depth": 2, "weights": (0.1 * rng.standard_normal((2, 3, 2))).tolist()}
    print("\nthe defaults' extras, OpenCL, ms per image: in sequence (back to back), and round robin (rr: each")
    print("call after the others' work):")
    heads = ("one, in seq.", "one, rr", "host fin., rr", "16, in seq.", "16, rr", "host fin., rr")
    print(f"{'archive':<16}" + "".join(f"{h:>15}" for h in heads))
    for name, b, d in (
        ("plain", None, None),
        ("base", base, None),
        ("border filter", None, deblock),
        ("both", base, deblock),
    ):
        h = dict(header, **({"deblock": d} if d else {}))
        path = write_archive(tmp / f"{name.replace(' ', '-')}.sbtf", h, ens, chans, base=b)
        dev, host = Decoder(path, backend), host_finished(Decoder(path, backend))
        fns = {}
        for tag, dec in (("dev", dev), ("host", host)):
            fns[tag + "1"] = functools.partial(dec.angular_image, 40, 100)
            fns[tag + "16"] = functools.partial(dec.interpolated_images, dirs, "gaussian")
        t = {k + "seq": median_time(fns[k], repeats) for k in ("dev1", "dev16")} | round_robin(fns, repeats, 0.0)
        keys = ("dev1seq", "dev1", "host1", "dev16seq", "dev16", "host16")
        print(f"{name:<16}" + "".join(f"{t[k] * 1e3 / (16 if '16' in k else 1):>15.1f}" for k in keys))


if __name__ == "__main__":
    main()
