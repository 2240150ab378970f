"""Would a decode-side deblocking filter pay? Per material: encode once, then blend the two texels
on each side of every patch border by a fraction alpha of their jump (alpha = 0: the decoded
image as it is) and measure, over every angular image, the linear-RGB MSE against the original
and the median seam visibility (mean step across patch borders / mean step inside patches;
sparsebtf.metrics.seam_visibility). Same archive, same storage: only the filter differs.

    python bench/deblock.py [--size 36] [--patch 6] [--materials leather,fabric,metal] [--alphas 0,0.1,0.2,0.3]
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import numpy as np

from sparsebtf.decode import Decoder
from sparsebtf.directions import ring_set
from sparsebtf.formats import write
from sparsebtf.metrics import seam_visibility
from sparsebtf.pipeline import run
from sparsebtf.spec import Job
from sparsebtf.store import BTFStore
from sparsebtf.synth import SynthSource


def deblock(img: np.ndarray, patch: int, alpha: float) -> np.ndarray:
    """Blend the texels either side of each patch border (columns, then rows) by ``alpha`` of their jump."""
    out = img.astype(np.float64)
    for axis in (1, 0):
        for b in range(patch, out.shape[axis], patch):
            a, c = np.take(out, b - 1, axis=axis).copy(), np.take(out, b, axis=axis).copy()
            idx = [slice(None)] * 3
            idx[axis] = b - 1
            out[tuple(idx)] = a + alpha * (c - a)
            idx[axis] = b
            out[tuple(idx)] = c - alpha * (c - a)
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--size", type=int, default=36)
    ap.add_argument("--patch", type=int, default=6)
    ap.add_argument("--materials", default="leather,fabric,metal")
    ap.add_argument("--alphas", default="0,0.1,0.2,0.3")
    a = ap.parse_args()
    light, view = ring_set("l", [0, 30, 60], [1, 4, 6]), ring_set("v", [0, 45], [1, 5])
    alphas = [float(x) for x in a.alphas.split(",")]
    print(
        f"{a.size} x {a.size} texels, {len(light)} x {len(view)} directions, {a.patch} x {a.patch} patches, tau 40,8,8"
    )
    print(f"{'material':<10}{'alpha':>7}{'mse':>12}{'vs alpha 0':>12}{'seams':>8}{'original':>10}")
    with tempfile.TemporaryDirectory() as tmp_name:
        tmp = Path(tmp_name)
        for m in a.materials.split(","):
            path = write(SynthSource(m, a.size, light, view, seed=2), tmp / f"{m}.npy")
            job = Job.from_json(
                {
                    "inputs": [str(path)],
                    "output": str(tmp / f"{m}.sbtf"),
                    "tau": [40, 8, 8],
                    "patch": a.patch,
                    "dictionaries": 4,
                    "samples": 16,
                    "max_outer": 3,
                    "normalise": "off",
                    "domain": "linear",
                    "backend": "numpy",
                }
            )
            run(job, checkpoint=tmp / f"ck-{m}")
            dec, st = Decoder(tmp / f"{m}.sbtf"), BTFStore(tmp / f"ck-{m}" / "store")
            pairs = [(li, vi) for li in range(len(light)) for vi in range(len(view))]
            decoded = [dec.angular_image(li, vi) for li, vi in pairs]
            ref = [st.angular_image(li, vi).astype(np.float64) for li, vi in pairs]
            orig = float(np.median([seam_visibility(r, a.patch) for r in ref]))
            base = None
            for alpha in alphas:
                imgs = [deblock(d, a.patch, alpha) for d in decoded]
                mse = float(np.mean([((i - r) ** 2).mean() for i, r in zip(imgs, ref)]))
                base = mse if base is None else base
                seams = float(np.median([seam_visibility(i, a.patch) for i in imgs]))
                print(f"{m:<10}{alpha:>7.2f}{mse:>12.4g}{mse / base:>12.3f}{seams:>8.3f}{orig:>10.3f}", flush=True)
            st.close()


if __name__ == "__main__":
    main()
