"""Where does a material's PU2 error come from? Encode a synthetic material in each domain (ensemble
trained on another texture of it, SparseBTF(32), global allocation, unnormalised) and split the
squared PU2 error over every ``--stride``-th light and view by the original's luminance (a
fraction of the material's white, the metric's 100 cd/m^2).

    python bench/pu2_bins.py [--material brick] [--size 40] [--domains linear,log-display] [--stride 4]
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import numpy as np
from sigma import ensemble_file

from sparsebtf.color import RGB_TO_YUV
from sparsebtf.decode import open_decoder
from sparsebtf.directions import builtin
from sparsebtf.domain import white_luminance
from sparsebtf.pipeline import run
from sparsebtf.pu2 import PU2_WHITE, PU_PEAK, pu2_encode
from sparsebtf.spec import Job
from sparsebtf.store import BTFStore, ingest
from sparsebtf.synth import SynthSource

EDGES = np.array([0, 1e-4, 1e-3, 1e-2, 3e-2, 0.1, 0.3, 1, np.inf])


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--material", default="brick")
    ap.add_argument("--size", type=int, default=40)
    ap.add_argument("--domains", default="linear,log-display")
    ap.add_argument("--stride", type=int, default=4, help="every n-th light and view")
    a = ap.parse_args()
    ds = builtin("ubo2014")
    with tempfile.TemporaryDirectory() as tmp_name:
        tmp = Path(tmp_name)
        other, path = tmp / "train", tmp / "m"
        ingest(SynthSource(a.material, 40, ds, ds, seed=101), other, 10).close()
        ingest(SynthSource(a.material, a.size, ds, ds, seed=1), path, 10).close()
        store = BTFStore(path)
        lum = RGB_TO_YUV[0] * (PU2_WHITE / white_luminance(store))
        print(f"{a.material}, {a.size} x {a.size} texels, every {a.stride}th light and view")
        print(f"{'domain':<12}{'Y / white':>18}{'samples':>9}{'PU err^2':>10}{'rms PU':>8}")
        for dom in a.domains.split(","):
            ens = ensemble_file(tmp, other, 32, "hosvd", False, dom)
            job = Job.from_json(
                {
                    "inputs": [str(path)],
                    "output": str(tmp / f"{dom}.sbtf"),
                    "report": str(tmp / f"{dom}.json"),
                    "preset": 32,
                    "pca": "off",
                    "normalise": False,
                    "ensemble": str(ens),
                    "domain": dom,
                }
            )
            report = run(job).report
            dec = open_decoder(job.output)
            sq, n = np.zeros(len(EDGES) - 1), np.zeros(len(EDGES) - 1)
            for li in range(0, store.meta.n_light, a.stride):
                for vi in range(0, store.meta.n_view, a.stride):
                    ref = store.angular_image(li, vi).astype(np.float64) @ lum
                    err = (pu2_encode(ref) - pu2_encode(dec.angular_image(li, vi).astype(np.float64) @ lum)) ** 2
                    b = np.searchsorted(EDGES, ref.ravel() / PU2_WHITE, side="right") - 1
                    sq += np.bincount(b, err.ravel(), len(sq))
                    n += np.bincount(b, minlength=len(sq))
            dec.close()
            print(f"{dom:<12} MSE {report['mse']:.3e}, PU2-PSNR {report['pu2_psnr']:.2f} (whole BTF)")
            for i in range(len(sq)):
                share, rms = sq[i] / sq.sum(), np.sqrt(sq[i] / max(n[i], 1))
                band = f"[{EDGES[i]:.0e}, {EDGES[i + 1]:.0e})"
                print(f"{'':<12}{band:>18}{n[i] / n.sum():>9.3f}{share:>10.3f}{rms:>8.1f}")
            psnr = 10 * np.log10(PU_PEAK**2 * n.sum() / sq.sum())
            print(f"{'':<12}{'sampled PU2-PSNR':>18}{psnr:>27.2f}")
        store.close()


if __name__ == "__main__":
    main()
