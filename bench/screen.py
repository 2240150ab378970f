"""Screening benchmark: Algorithm 2 on all K dictionaries against ``--screen N`` (sparsebtf.screen).

Full-size data points (10 x 10 x 151 x 151) of synthetic materials, every channel, with the
original implementation's K = 8 ensembles when ../shared/reference-data is present (else random
orthonormal ones), as the default encode runs them: the global allocation's candidates and its
choice at the preset's tau and eps. Side by side in one process, round robin, medians. Per row:
time per point, speed-up over the exact encode, the share of points that keep the exact choice,
and the discarded energy at tau of the chosen dictionaries against the exact choice's (what the
allocation then starts from); the last table scales the times to a whole UBO2014 material
(400 x 400 texels: 1600 points per channel).

    python bench/screen.py [--materials fabric,leather,brick,metal] [--points 16] [--keep 1,2,3]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import round_robin  # noqa: E402

from sparsebtf import defaults
from sparsebtf.allocation import candidate_cap
from sparsebtf.backends import get_backend
from sparsebtf.compress import channels_of
from sparsebtf.directions import builtin
from sparsebtf.ensemble import import_reference_bin, random_orthonormal
from sparsebtf.screen import screened_selection
from sparsebtf.store import ingest
from sparsebtf.synth import SynthSource

REFERENCE = Path(__file__).resolve().parents[2] / "shared" / "reference-data"
TAU = dict(zip("YUV", defaults.PRESETS[defaults.PRESET]))
POINTS_PER_MATERIAL = 40 * 40


def material_points(material: str, n: int, seed: int) -> np.ndarray:
    """(3, n, 10, 10, 151, 151) YUV patches of a synthetic material at UBO2014's sampling."""
    side = 10 * int(np.ceil(np.sqrt(n)))
    with tempfile.TemporaryDirectory() as tmp:
        st = ingest(SynthSource(material, side, builtin("ubo2014"), seed=seed), Path(tmp) / "st", 10)
        points = channels_of(st.read_patches(0, n))
        st.close()
    return np.ascontiguousarray(points)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--materials", default="fabric,leather,brick,metal")
    ap.add_argument("--points", type=int, default=16)
    ap.add_argument("--seed", type=int, default=7, help="texture seed (the screening rank was chosen on seed 3)")
    ap.add_argument("--keep", default="1,2,3")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--batch", type=int, default=defaults.BATCH)
    ap.add_argument("--backend", default="opencl")
    a = ap.parse_args()
    be = get_backend(a.backend)
    rng = np.random.default_rng(0)
    ens = {
        c: import_reference_bin(REFERENCE / f"DictEnsOrth4D{c}.bin")
        if REFERENCE.exists()
        else random_orthonormal(rng, 8, (10, 10, 151, 151))
        for c in "YUV"
    }
    keeps = [int(k) for k in a.keep.split(",")]
    print(
        f"backend {be.name}; {'reference' if REFERENCE.exists() else 'random'} ensembles (K = 8); "
        f"{a.points} points per material, seed {a.seed}; rank {defaults.SCREEN_RANK}; medians of {a.repeats} rounds"
    )
    print(f"{'material':<9}{'ch':<4}{'keep':>5}{'ms/point':>10}{'speed-up':>10}{'same choice':>13}{'tail at tau':>13}")
    totals: dict[tuple[str, int], float] = {}
    for material in a.materials.split(","):
        yuv = material_points(material, a.points, a.seed)
        for ci, c in enumerate("YUV"):
            x, n = yuv[ci], int(np.prod(yuv.shape[2:]))
            cap = candidate_cap(TAU[c], n)

            def run(keep: int, x=x, c=c, cap=cap, n=n) -> tuple[np.ndarray, np.ndarray]:
                choices, tails = [], []
                for i in range(0, len(x), a.batch):
                    xb = np.ascontiguousarray(x[i : i + a.batch])
                    if keep:
                        sel = screened_selection(be, xb, ens[c], TAU[c], defaults.EPS, keep, defaults.SCREEN_RANK, cap)
                    else:
                        sel = be.candidates(xb, ens[c], cap)
                    choice = sel.choice_at(TAU[c], defaults.EPS * n)
                    choices.append(choice)
                    tails.append(sel.curves[np.arange(len(xb)), choice, TAU[c]])
                return np.concatenate(choices), np.concatenate(tails)

            results = {keep: run(keep) for keep in [0, *keeps]}
            med = round_robin({keep: (lambda keep=keep: run(keep)) for keep in [0, *keeps]}, a.repeats)
            for keep in [0, *keeps]:
                totals[material, keep] = totals.get((material, keep), 0.0) + med[keep] / len(x)
                same = float(np.mean(results[keep][0] == results[0][0]))
                ratio = results[keep][1].sum() / results[0][1].sum()
                label = "all" if keep == 0 else str(keep)
                print(
                    f"{material:<9}{c:<4}{label:>5}{med[keep] / len(x) * 1e3:>10.0f}{med[0] / med[keep]:>10.2f}"
                    f"{same:>13.2f}{ratio:>13.4f}"
                )
    print(f"\nwhole UBO2014 material ({POINTS_PER_MATERIAL} points x 3 channels), minutes at these rates")
    print(f"{'material':<9}" + "".join(f"{'all' if k == 0 else 'keep ' + str(k):>10}" for k in [0, *keeps]))
    for material in a.materials.split(","):
        row = "".join(f"{totals[material, k] * POINTS_PER_MATERIAL / 60:>10.1f}" for k in [0, *keeps])
        print(f"{material:<9}{row}")


if __name__ == "__main__":
    main()
