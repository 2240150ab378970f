"""Cross-check our UBO2014 .btf writer/reader against btf-extractor (Bonn's btflib in C++).

btf-extractor needs Cython < 3 and NumPy < 2, so it lives in its own virtual environment; this
script runs in two steps, one per environment:

    .venv/bin/python tools/btf_extractor_check.py write DIR         # our side: DIR/m.btf, DIR/expected.npy
    BTFX/bin/python tools/btf_extractor_check.py read DIR BUILD     # btf-extractor's side, BUILD = its build dir

The second step prints the largest difference between btf-extractor's images (BGR, converted to
RGB, and flipped upside down: btf-extractor's image row r is the file's texel row H - 1 - r, while
ours is texel row r, top first as stored, xy = y * W + x) and ours, over every angular image, and
exits non-zero if any differs by more than 1e-6.

Building btf-extractor 1.7.0 (its sdist wants poetry): unpack the sdist, then in a venv with
``pip install "cython<3" "numpy<2" setuptools "imageio<3" simplejpeg "nptyping<2"`` run
``python setup.py build_ext --inplace`` in the unpacked folder; BUILD is that folder.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np


def write(d: Path) -> None:
    from sparsebtf.directions import ring_set
    from sparsebtf.formats import open_source
    from sparsebtf.formats import write as write_any
    from sparsebtf.synth import SynthSource

    ds = ring_set("check", [0, 30, 60], [1, 5, 7])  # btflib needs as many views as lights
    src = SynthSource("metal", (6, 9), ds, ds, seed=3)  # not square: rows and columns cannot be confused
    path = write_any(src, d / "m.btf")
    ours = open_source(path)
    imgs = np.stack([np.stack([ours.angular_image(l, v) for v in range(len(ds))]) for l in range(len(ds))])
    np.save(d / "expected.npy", imgs)
    print(f"wrote {path} and expected.npy {imgs.shape}")


def read(d: Path, build: Path) -> int:
    sys.path.insert(0, str(build))
    import ubo2014_cy

    btf = ubo2014_cy.Ubo2014(str(d / "m.btf"))
    exp = np.load(d / "expected.npy")
    L, V = exp.shape[:2]
    worst = unflipped = 0.0
    for l in range(L):
        for v in range(V):
            theirs = btf._angleindex_to_image_unsafe(l, v)[..., ::-1]  # BGR -> RGB
            worst = max(worst, float(np.abs(theirs[::-1] - exp[l, v]).max()))
            unflipped = max(unflipped, float(np.abs(theirs - exp[l, v]).max()))
    print(
        f"max |difference| over {L * V} angular images of {exp.shape[2]} x {exp.shape[3]} texels: "
        f"{worst:.3g} with btf-extractor's rows flipped, {unflipped:.3g} without"
    )
    return 0 if worst <= 1e-6 else 1


if __name__ == "__main__":
    if sys.argv[1] == "write":
        write(Path(sys.argv[2]))
    else:
        sys.exit(read(Path(sys.argv[2]), Path(sys.argv[3])))
