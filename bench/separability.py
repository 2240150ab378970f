"""Why SparseBTF beats PCA on some materials and not on others: light x view separability.

SparseBTF's dictionaries are products of a light basis and a view basis, so a texel's 151 x 151
light x view table costs about as many coefficients as the table's rank; PCA pays for an angular
component once for the whole texture and one value per texel after that. A material whose
texels share a few angular images but whose tables are of high rank (a mirror-direction lobe)
favours PCA; one whose texels vary much but whose tables are of low rank favours SparseBTF.

Per material (Y channel of a crop; seed 1 for the synthetic ones): the number of singular values needed to leave relative
residual energy under each threshold - of the texel x angle matrix (PCA's components) and of each
texel's light x view table (median over texels, the separable bases' cost per texel).

    python bench/separability.py [--materials fabric,leather,metal,uniform] [--size 40]
                                 [--input BTF]   (a crop of --size texels of any readable BTF)
"""
from __future__ import annotations

import argparse

import numpy as np

from sparsebtf.color import RGB_TO_YUV
from sparsebtf.directions import builtin
from sparsebtf.formats import open_source
from sparsebtf.synth import SynthSource

THRESHOLDS = (1e-2, 1e-3, 1e-4)


def rank_at(s: np.ndarray, threshold: float) -> int:
    """Fewest leading singular values whose discarded tail holds under ``threshold`` of the energy."""
    e = s.astype(np.float64) ** 2
    tail = np.cumsum(e[::-1])[::-1]  # tail[i] = energy of s[i:], summed from the small end
    return int(np.argmax(np.append(tail, 0.0) <= threshold * e.sum()))


def ranks(y: np.ndarray) -> tuple[list[int], list[float]]:
    """(PCA ranks, median per-texel table ranks) of Y samples shaped (T, L, V)."""
    pca = np.linalg.svd(y.reshape(len(y), -1).astype(np.float64), compute_uv=False)
    tables = np.linalg.svd(y.astype(np.float64), compute_uv=False)  # (T, min(L, V))
    return ([rank_at(pca, t) for t in THRESHOLDS],
            [float(np.median([rank_at(s, t) for s in tables])) for t in THRESHOLDS])


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--materials", default="fabric,leather,metal,uniform")
    ap.add_argument("--size", type=int, default=40, help="texels on each side of the crop")
    ap.add_argument("--input", default=None, help="a BTF file instead of the synthetic materials")
    a = ap.parse_args()
    ds = builtin("ubo2014")
    sources = ([open_source(a.input)] if a.input else
               [SynthSource(m, a.size, ds, ds, seed=1) for m in a.materials.split(",")])
    head = "".join(f"{f'pca {t:g}':>11}" for t in THRESHOLDS) + "".join(f"{f'texel {t:g}':>13}" for t in THRESHOLDS)
    print(f"Y channel, {a.size} x {a.size} texels; singular values needed for relative residual energy under each threshold")
    print(f"{'material':<28}{head}")
    for src in sources:
        m = src.meta
        h, w = min(a.size, m.height), min(a.size, m.width)
        rgb = src.read_texels(0, h, 0, w)  # (h, w, L, V, 3)
        y = np.tensordot(rgb, RGB_TO_YUV[0], axes=([4], [0])).reshape(h * w, m.n_light, m.n_view)
        pca, texel = ranks(y)
        print(f"{m.extra.get('material', src.name):<28}" + "".join(f"{r:>11d}" for r in pca) + "".join(f"{r:>13.0f}" for r in texel),
              flush=True)
        src.close()


if __name__ == "__main__":
    main()
