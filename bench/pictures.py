"""Original against decoded, per-patch and global allocation side by side, at a frontal and a
grazing direction: one PNG (a picture of what the sigma table measures).

An ensemble is trained by the pipeline on another texture of the material (HOSVD start, as
``bench/sigma.py --ensemble trained``); the material is encoded at SparseBTF(32) both ways.
Each tile is tone-mapped with the original's exposure, so brightness is comparable; the last
column is the absolute difference of the global archive, 3x brighter.

    python bench/pictures.py [--material fabric] [--size 40] [--out docs/allocation-fabric.png]
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import numpy as np
from common import image_grid, view_pair

from sparsebtf.decode import Decoder
from sparsebtf.defaults import PRESETS
from sparsebtf.directions import builtin
from sparsebtf.pipeline import run
from sparsebtf.spec import Job
from sparsebtf.store import BTFStore, ingest
from sparsebtf.synth import SynthSource


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--material", default="fabric")
    ap.add_argument("--size", type=int, default=40)
    ap.add_argument("--out", default="docs/allocation-fabric.png")
    a = ap.parse_args()
    ds = builtin("ubo2014")
    with tempfile.TemporaryDirectory() as tmp_name:
        tmp = Path(tmp_name)
        ingest(SynthSource(a.material, 40, ds, ds, seed=101), tmp / "train", 10).close()
        ingest(SynthSource(a.material, a.size, ds, ds, seed=1), tmp / "st", 10).close()
        train = {
            "kind": "train",
            "inputs": [str(tmp / "train")],
            "output": str(tmp / "e.sbens"),
            "samples": 16,
            "max_outer": 4,
            "max_inner": 2,
            "train_sparsity": list(PRESETS[32]),
        }
        ens = run(Job.from_json(train)).output
        decoders, mse = {}, {}
        for alloc in ("patch", "global"):
            job = {
                "inputs": [str(tmp / "st")],
                "output": str(tmp / f"{alloc}.sbtf"),
                "report": str(tmp / f"{alloc}.json"),
                "preset": 32,
                "ensemble": str(ens),
                "allocate": alloc,
                "pca": "off",
            }
            mse[alloc] = run(Job.from_json(job)).report["mse"]
            decoders[alloc] = Decoder(tmp / f"{alloc}.sbtf")
        st = BTFStore(tmp / "st")
        rows = {}
        for name, (li, vi) in view_pair(ds).items():
            orig = st.angular_image(li, vi)
            tiles = [("original", orig)] + [
                (f"{k}, MSE {mse[k]:.2g}", d.angular_image(li, vi)) for k, d in decoders.items()
            ]
            rows[name] = tiles + [("|global - original| x 3", np.abs(tiles[2][1] - orig) * 3)]
        title = f"{a.material}, {a.size} x {a.size} texels, SparseBTF(32): per-patch rule against global allocation"
        image_grid(a.out, rows, title)
        st.close()
    print(f"wrote {a.out}: MSE patch {mse['patch']:.4g}, global {mse['global']:.4g}")


if __name__ == "__main__":
    main()
