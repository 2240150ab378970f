"""Does the fitted border filter pay? Per material: encode once (the filter fitted at encoding,
sparsebtf.deblock), then decode the same archive without the filter and with it, side by side:
linear-RGB MSE, PSNR and PU2-PSNR over the whole BTF, the median seam visibility over every
angular image (mean step across patch borders / mean step inside patches; the original's
alongside), and the decoding times (one whole angular image, one texel's table, and a full
error pass), medians of round-robin repeats. Same archive, same storage: only the filter differs.

    python bench/deblock.py [--size 40] [--patch 10] [--materials leather,fabric,brick,metal]
                            [--directions ubo2014|ring] [--seed 1] [--preset 32] [--repeats 5]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
from common import round_robin

from sparsebtf.archive import Archive
from sparsebtf.decode import Decoder
from sparsebtf.directions import builtin, ring_set
from sparsebtf.metrics import evaluate, seam_visibility
from sparsebtf.pipeline import run
from sparsebtf.spec import Job
from sparsebtf.store import BTFStore, ingest
from sparsebtf.synth import SynthSource


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--size", type=int, default=40)
    ap.add_argument("--patch", type=int, default=10)
    ap.add_argument("--materials", default="leather,fabric,brick,metal")
    ap.add_argument("--directions", choices=("ubo2014", "ring"), default="ubo2014")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--preset", type=int, default=32)
    ap.add_argument("--repeats", type=int, default=5)
    a = ap.parse_args()
    if a.directions == "ring":
        light, view = ring_set("l", [0, 30, 60], [1, 4, 6]), ring_set("v", [0, 45], [1, 5])
    else:
        light = view = builtin("ubo2014")
    print(
        f"{a.size} x {a.size} texels, {len(light)} x {len(view)} directions, {a.patch} x {a.patch} patches, "
        f"SparseBTF({a.preset}), linear, not normalised, ensemble trained on the input (the defaults otherwise)"
    )
    print(
        f"{'material':<9}{'filter':>7}{'mse':>11}{'ratio':>7}{'psnr':>7}{'pu2':>7}{'seams':>7}{'orig':>6}"
        f"{'image ms':>9}{'texel ms':>9}{'pass s':>8}{'fit s':>7}  weights y | x (k = 0, 1; mean of Y, U, V)"
    )
    with tempfile.TemporaryDirectory() as tmp_name:
        tmp = Path(tmp_name)
        for m in a.materials.split(","):
            store = tmp / f"{m}-store"
            ingest(SynthSource(m, a.size, light, view, seed=a.seed), store, a.patch).close()
            job = Job.from_json(
                {
                    "inputs": [str(store)],
                    "output": str(tmp / f"{m}.sbtf"),
                    "preset": a.preset,
                    "patch": a.patch,
                    "normalise": "off",
                    "domain": "linear",
                    "pca": "off",
                }
            )
            res = run(job)
            arc = Archive(res.output)
            entry = arc.header.get("deblock")
            fit_s = _fit_seconds(res.output, store)
            st = BTFStore(store)
            pairs = [(li, vi) for li in range(len(light)) for vi in range(len(view))][
                :: max(1, len(light) * len(view) // 200)
            ]
            orig = float(np.median([seam_visibility(st.angular_image(li, vi), a.patch) for li, vi in pairs]))
            decs = {"off": Decoder(res.output, deblock=False), "on": Decoder(res.output)}
            y, x = a.patch - 1, a.patch  # a texel at a border corner: the filter's costliest case
            times = round_robin(
                {
                    **{
                        f"image {k}": (lambda d=d: d.angular_image(len(light) // 2, len(view) // 2))
                        for k, d in decs.items()
                    },
                    **{f"texel {k}": (lambda d=d: d.texel(y, x)) for k, d in decs.items()},
                },
                a.repeats,
            )
            base = None
            for name, dec in decs.items():
                t = time.perf_counter()
                ev = evaluate(dec, st, pca=False)
                pass_s = time.perf_counter() - t
                base = ev["mse"] if base is None else base
                seams = float(np.median([seam_visibility(dec.angular_image(li, vi), a.patch) for li, vi in pairs]))
                w = "" if name == "off" or not entry else _weights(entry)
                print(
                    f"{m:<9}{name:>7}{ev['mse']:>11.4g}{ev['mse'] / base:>7.3f}{ev['psnr']:>7.2f}{ev['pu2_psnr']:>7.2f}"
                    f"{seams:>7.3f}{orig:>6.2f}{1e3 * times[f'image {name}']:>9.2f}{1e3 * times[f'texel {name}']:>9.2f}"
                    f"{pass_s:>8.1f}{fit_s if name == 'on' else 0:>7.1f}  {w if entry or name == 'off' else 'not stored'}",
                    flush=True,
                )
            st.close()


def _weights(entry: dict) -> str:
    w = np.asarray(entry["weights"]).mean(axis=1)
    return (
        f"{np.round(w[0], 3).tolist()} | {np.round(w[1], 3).tolist()}, held-out left {entry['sample_error_left']:.3f}"
    )


def _fit_seconds(path: Path, store: Path) -> float:
    """Time of the fit alone, on the written archive (the compress run includes it once)."""
    from sparsebtf.backends import get_backend
    from sparsebtf.compress import fit_deblock

    with BTFStore(store) as st:
        copy = path.with_name(path.stem + "-fit.sbtf")
        copy.write_bytes(path.read_bytes())
        t = time.perf_counter()
        fit_deblock(copy, st, get_backend(None))
        return time.perf_counter() - t


if __name__ == "__main__":
    main()
