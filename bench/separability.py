"""Why SparseBTF beats PCA on some materials and not on others: light x view separability.

SparseBTF's dictionaries are products of a light basis and a view basis, so a texel's 151 x 151
light x view table costs about as many coefficients as the table's rank; PCA pays for an angular
component once for the whole texture and one value per texel after that. A material whose
texels share a few angular images but whose tables are of high rank (a mirror-direction lobe)
favours PCA; one whose texels vary much but whose tables are of low rank favours SparseBTF.

Per material (Y channel of a crop; seed 1 for the synthetic ones): the number of singular values
needed to leave relative residual energy under each threshold - of the texel x angle matrix (PCA's
components) and of each texel's light x view table (median over texels). Then, side by side at
one storage point, the relative residual energy of PCA with ``--components`` components and of
an oracle SparseBTF: each 10 x 10 patch coded with its best ``--tau`` coefficients in its own
HOSVD basis (a dictionary fitted to that patch alone; not a strict bound - Algorithm 1 run on
one leather patch alone from this start lowered its share from 0.19 to 0.15 - but no shared
ensemble fits every patch as well).
The defaults are SparseBTF(32)'s tau_Y and the number of PCA components the same bytes buy at
400 x 400 texels (bench/sigma.py).

With ``--half``, the oracle is also run after Rusinkiewicz's half/difference reparameterisation
of the angular axes (issue 13's optional study), at equal storage: each texel's light x view table
is resampled onto a half-vector x difference-vector grid of the same sampling (by the decoder's
angular interpolation, ``--resample``, gaussian by default), coded there, and resampled back onto
the measured light x view samples, where its error is measured. The round trip alone (no coding) is reported as well: it is
the floor the reparameterisation starts from.

    python bench/separability.py [--materials fabric,leather,metal,uniform] [--size 40]
                                 [--tau 885] [--components 9] [--half] [--resample gaussian]
                                 [--input BTF]   (a crop of --size texels of any readable BTF)
"""

from __future__ import annotations

import argparse

import numpy as np

from sparsebtf.backends.numpy_backend import mode_products
from sparsebtf.color import RGB_TO_YUV
from sparsebtf.directions import DirectionSet, builtin
from sparsebtf.formats import open_source
from sparsebtf.synth import SynthSource
from sparsebtf.train import hosvd_start

THRESHOLDS = (1e-2, 1e-3, 1e-4)


def rank_at(s: np.ndarray, threshold: float) -> int:
    """Fewest leading singular values whose discarded tail holds under ``threshold`` of the energy."""
    e = s.astype(np.float64) ** 2
    tail = np.cumsum(e[::-1])[::-1]  # tail[i] = energy of s[i:], summed from the small end
    return int(np.argmax(np.append(tail, 0.0) <= threshold * e.sum()))


def tail_fraction(energies: np.ndarray, keep: int) -> float:
    """Share of the energy outside the ``keep`` largest of ``energies``, the tail summed directly."""
    e = np.sort(energies.ravel())
    return float(e[: max(e.size - keep, 0)].sum() / e.sum()) if e.sum() > 0 else 0.0


def oracle_residual(y: np.ndarray, patch: int, tau: int) -> float:
    """Median over ``patch`` x ``patch`` blocks of y (h, w, L, V) of the residual energy share of
    the best ``tau`` coefficients in the block's own HOSVD basis."""
    h, w = y.shape[:2]
    out = []
    for r in range(0, h - patch + 1, patch):
        for c in range(0, w - patch + 1, patch):
            x = y[None, r : r + patch, c : c + patch].astype(np.float64)
            basis = hosvd_start(x, 1, np.random.default_rng(0))
            core = mode_products(x, tuple(f[0] for f in basis.factors), transpose=True)
            out.append(tail_fraction(core**2, tau))
    return float(np.median(out))


def _rot_z(v: np.ndarray, a: np.ndarray) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.stack([c * v[..., 0] - s * v[..., 1], s * v[..., 0] + c * v[..., 1], v[..., 2]], axis=-1)


def _rot_y(v: np.ndarray, a: np.ndarray) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.stack([c * v[..., 0] + s * v[..., 2], v[..., 1], -s * v[..., 0] + c * v[..., 2]], axis=-1)


def _angles(v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(theta, phi) in degrees of unit vectors, theta clamped to the horizon (a direction below it
    takes the horizon's samples)."""
    theta = np.degrees(np.arccos(np.clip(v[..., 2], -1.0, 1.0)))
    return np.minimum(theta, 90.0), np.degrees(np.arctan2(v[..., 1], v[..., 0]))


def half_diff(light: np.ndarray, view: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rusinkiewicz's half vector h and difference vector d (the light seen from h's frame).

    >>> from sparsebtf.directions import unit_vectors
    >>> l, v = unit_vectors(np.array([30.0]), np.array([0.0])), unit_vectors(np.array([30.0]), np.array([180.0]))
    >>> h, d = half_diff(l, v)
    >>> h.round(6).tolist(), np.allclose(from_half_diff(h, d), (l, v))
    ([[0.0, 0.0, 1.0]], True)
    """
    h = light + view
    h /= np.linalg.norm(h, axis=-1, keepdims=True)
    theta, phi = np.arccos(np.clip(h[..., 2], -1.0, 1.0)), np.arctan2(h[..., 1], h[..., 0])
    return h, _rot_y(_rot_z(light, -phi), -theta)


def from_half_diff(h: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The (light, view) pair of a half and a difference vector: the inverse of :func:`half_diff`."""
    theta, phi = np.arccos(np.clip(h[..., 2], -1.0, 1.0)), np.arctan2(h[..., 1], h[..., 0])
    light = _rot_z(_rot_y(d, theta), phi)
    return light, 2.0 * np.sum(light * h, axis=-1, keepdims=True) * h - light


def resampling(to_l: np.ndarray, to_v: np.ndarray, lights: DirectionSet, views: DirectionSet, method: str):
    """(index (M, n), weight (M, n)) into a flattened light x view table of the M query pairs
    (to_l, to_v), by the decoder's angular interpolation ``method`` in each set."""
    li, lw = lights.weights(*_angles(to_l), method)
    vi, vw = views.weights(*_angles(to_v), method)
    idx = (li[:, :, None] * len(views) + vi[:, None, :]).reshape(len(li), -1)
    return idx, (lw[:, :, None] * vw[:, None, :]).reshape(len(li), -1)


def resample(y: np.ndarray, idx: np.ndarray, w: np.ndarray, chunk: int = 50) -> np.ndarray:
    """Tables y (T, L * V) resampled at the query pairs of :func:`resampling`: (T, M)."""
    out = np.empty((len(y), len(idx)))
    for a in range(0, len(y), chunk):
        out[a : a + chunk] = np.einsum("tmk,mk->tm", y[a : a + chunk][:, idx], w)
    return out


def half_diff_residuals(
    y: np.ndarray, lights: DirectionSet, views: DirectionSet, patch: int, tau: int, method: str = "gaussian"
) -> tuple[float, float]:
    """(round trip, oracle) median residual energy shares of the blocks of y (h, w, L, V) taken
    through the half/difference grid and back, without and with coding each block by its best
    ``tau`` coefficients in its own HOSVD basis there. The grid's half vectors are the light
    samples and its difference vectors the view samples, so it costs what the measured grid does;
    ``method`` is the angular interpolation both ways."""
    h, w, nl, nv = y.shape
    # The grid: every (h_i, d_j), as the (light, view) pair it stands for.
    gh, gd = np.repeat(lights.vectors, nv, axis=0), np.tile(views.vectors, (nl, 1))
    fwd = resampling(*from_half_diff(gh, gd), lights, views, method)
    # The measured samples: every (l_i, v_j), as the grid's (h, d) pair.
    back = resampling(*half_diff(gh, gd), lights, views, method)
    trip, coded = [], []
    for r in range(0, h - patch + 1, patch):
        for c in range(0, w - patch + 1, patch):
            x = y[r : r + patch, c : c + patch].reshape(patch * patch, nl * nv).astype(np.float64)
            hd = resample(x, *fwd).reshape(1, patch, patch, nl, nv)
            basis = hosvd_start(hd, 1, np.random.default_rng(0))
            factors = tuple(f[0].astype(np.float64) for f in basis.factors)
            core = mode_products(hd, factors, transpose=True)
            flat = core.ravel()
            flat[np.argsort(np.abs(flat), kind="stable")[: max(flat.size - tau, 0)]] = 0.0
            kept = mode_products(core, factors, transpose=False).reshape(patch * patch, -1)
            energy = float(np.sum(x**2))
            for out, z in ((trip, hd.reshape(patch * patch, -1)), (coded, kept)):
                out.append(float(np.sum((resample(z, *back) - x) ** 2)) / energy)
    return float(np.median(trip)), float(np.median(coded))


def ranks(y: np.ndarray, components: int) -> tuple[list[int], list[float], float]:
    """(PCA ranks, median per-texel table ranks, PCA residual share at ``components``) of Y (T, L, V)."""
    pca = np.linalg.svd(y.reshape(len(y), -1).astype(np.float64), compute_uv=False)
    tables = np.linalg.svd(y.astype(np.float64), compute_uv=False)  # (T, min(L, V))
    return (
        [rank_at(pca, t) for t in THRESHOLDS],
        [float(np.median([rank_at(s, t) for s in tables])) for t in THRESHOLDS],
        tail_fraction(pca**2, components),
    )


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--materials", default="fabric,leather,metal,uniform")
    ap.add_argument("--size", type=int, default=40, help="texels on each side of the crop")
    ap.add_argument("--tau", type=int, default=885, help="coefficients per patch of the oracle SparseBTF")
    ap.add_argument("--components", type=int, default=9, help="PCA components at the same storage")
    ap.add_argument("--input", default=None, help="a BTF file instead of the synthetic materials")
    ap.add_argument("--half", action="store_true", help="also code through the half/difference grid")
    ap.add_argument("--resample", default="gaussian", help="angular interpolation to and from that grid")
    a = ap.parse_args()
    ds = builtin("ubo2014")
    sources = (
        [open_source(a.input)] if a.input else [SynthSource(m, a.size, ds, ds, seed=1) for m in a.materials.split(",")]
    )
    head = (
        "".join(f"{f'pca {t:g}':>11}" for t in THRESHOLDS)
        + "".join(f"{f'texel {t:g}':>13}" for t in THRESHOLDS)
        + f"{f'pca@{a.components}':>10}{f'oracle@{a.tau}':>12}"
        + (f"{'h/d trip':>10}{f'h/d@{a.tau}':>10}" if a.half else "")
    )
    print(
        f"Y channel, {a.size} x {a.size} texels: singular values needed for relative residual energy under each "
        f"threshold; residual energy shares of PCA and an oracle SparseBTF at one storage point"
    )
    print(f"{'material':<28}{head}")
    for src in sources:
        m = src.meta
        h, w = min(a.size, m.height), min(a.size, m.width)
        rgb = src.read_texels(0, h, 0, w)  # (h, w, L, V, 3)
        y = np.tensordot(rgb, RGB_TO_YUV[0], axes=([4], [0]))  # (h, w, L, V)
        pca, texel, pca_res = ranks(y.reshape(h * w, m.n_light, m.n_view), a.components)
        print(
            f"{m.extra.get('material', src.name):<28}"
            + "".join(f"{r:>11d}" for r in pca)
            + "".join(f"{r:>13.0f}" for r in texel)
            + f"{pca_res:>10.2e}{oracle_residual(y, 10, a.tau):>12.2e}"
            + (
                "".join(f"{v:>10.2e}" for v in half_diff_residuals(y, m.light, m.view, 10, a.tau, a.resample))
                if a.half
                else ""
            ),
            flush=True,
        )
        src.close()


if __name__ == "__main__":
    main()
