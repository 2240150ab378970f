"""Reconstruction error: MSE, PSNR, PU-PSNR, log MSE, per angular image, and the PCA baseline.

* PSNR: peak = the reference's largest sample (overall, or of each angular image for the
  per-image figures), in linear RGB.
* PU2-PSNR: PSNR after the perceptually uniform encoding of Aydin, Mantiuk and Seidel (2008) in
  its PU2 form (:func:`pu2_encode`: JND steps integrated from the HDR-VDP-2 joint rod-cone
  sensitivity, scaled so 0.8 and 80 cd/m^2 - the sRGB display range - map to 0 and 255; values
  outside go below 0 or above 255); peak 255, the encoding of sRGB white. Luminance scaling: the
  reference's 99th-percentile luminance is mapped to 100 cd/m^2 (display white), the encoding is
  clamped to 1e-5 .. 1e10 cd/m^2.
* sigma = e / e_PCA: the seed's error ratio against a truncated SVD of the texel x angle matrix
  per YUV channel, its factors stored as float16, at the archive's size less its header (payload,
  scales and any normalisation), streamed by randomized subspace iteration; also without the
  dictionaries' bytes (``sigma_pca_shared_dictionaries``), the fair figure when one
  ensemble serves many materials.
"""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np

from .archive import CHANNELS
from .color import RGB_TO_YUV, YUV_TO_RGB
from .compress import _valid_mask, to_yuv
from .decode import Decoder, FactorDecoder, decoded_patches
from .domain import white_luminance
from .errors import ParameterError
from .pca import subspace, texel_rows
from .pu2 import PU2_WHITE, PU_PEAK, pu2_encode
from .store import BTFStore


def psnr(mse: np.ndarray | float, peak: np.ndarray | float) -> np.ndarray:
    """PSNR in dB of a mean squared error against ``peak``; an exact match is infinite.

    >>> float(psnr(0.01, 1.0)), float(psnr(0.0, 1.0))
    (20.0, inf)
    """
    mse = np.asarray(mse, dtype=np.float64)
    with np.errstate(divide="ignore"):
        return np.where(
            mse > 0, 10 * np.log10(np.asarray(peak, dtype=np.float64) ** 2 / np.where(mse > 0, mse, 1)), np.inf
        )


def _quartiles(v: np.ndarray) -> dict:
    v = v[np.isfinite(v)] if np.isfinite(v).any() else v
    q = np.percentile(v, [0, 25, 50, 75, 100])
    return dict(zip(("min", "p25", "median", "p75", "max"), map(float, q)))


def evaluate(decoder: Decoder | FactorDecoder, reference: BTFStore, batch: int | None = None, pca: bool = True) -> dict:
    """All error figures of ``decoder`` against the reference store, streamed patch batch by batch.

    >>> from sparsebtf.decode import Decoder
    >>> arc = tiny_archive()
    >>> with tiny_store() as st:
    ...     r = evaluate(Decoder(arc), st, pca=False)
    >>> r["mse"] > 0 and r["psnr"] > 0
    True
    """
    _check_like(decoder, reference)
    valid = _valid_mask(reference)
    L, V = reference.meta.n_light, reference.meta.n_view
    n_tex = float(valid.sum())
    white = white_luminance(reference)
    sq_rgb = np.zeros((L, V))
    sq_yuv = np.zeros(3)
    sq_pu = np.zeros((L, V))
    peak_img = np.zeros((L, V))
    sq_log = 0.0
    lum_w = (RGB_TO_YUV[0] * (PU2_WHITE / white)).astype(np.float32)
    for ls, ref, dec, mask in _slices(decoder, reference, valid, batch):
        lc = ref.shape[-2]
        d = _difference(ref, dec, mask)
        sq_rgb[ls] += _sum_sq(d, lc, V)
        dy = to_yuv(d)  # linear: the YUV difference is the transformed RGB difference
        sq_yuv += [float(np.einsum("i,i->", c.reshape(-1), c.reshape(-1), dtype=np.float64)) for c in dy]
        peak_img[ls] = np.maximum(peak_img[ls], (ref if mask is None else ref * mask).max(axis=(0, 1, 2, 3)))
        dp = pu2_encode(np.einsum("c,nc...->n...", lum_w, dec)) - pu2_encode(np.einsum("c,nc...->n...", lum_w, ref))
        if mask is not None:
            dp *= mask[:, 0]
        sq_pu[ls] += (dp * dp).reshape(-1, lc, V).sum(axis=0)
        lg = np.log(np.maximum(dec, 0) + np.float32(1e-5)) - np.log(ref + np.float32(1e-5))
        if mask is not None:
            lg *= mask
        sq_log += float(_sum_sq(lg, lc, V).sum())
    mse_img = sq_rgb / (n_tex * 3)
    mse = float(sq_rgb.sum() / (n_tex * 3 * L * V))
    pu_mse_img = sq_pu / n_tex
    pu_peak = PU_PEAK
    out = {
        "mse": mse,
        "psnr": float(psnr(mse, peak_img.max())),
        "pu2_psnr": float(psnr(pu_mse_img.mean(), pu_peak)),
        "log_mse": float(sq_log / (n_tex * 3 * L * V)),
        "mse_yuv": {c: float(sq_yuv[i] / (n_tex * L * V)) for i, c in enumerate(CHANNELS)},
        "per_image": {
            "mse": _quartiles(mse_img.reshape(-1)),
            "psnr": _quartiles(psnr(mse_img, peak_img).reshape(-1)),
            "pu2_psnr": _quartiles(psnr(pu_mse_img, pu_peak).reshape(-1)),
            # The light x view map (4 significant digits): the console's heat map.
            "mse_map": [[float(f"{v:.4g}") for v in row] for row in mse_img.tolist()],
        },
        "peak": float(peak_img.max()),
        "white_luminance": white,
    }
    if pca:
        storage = decoder.storage()
        # Equal storage: everything the archive stores but its header (payload, scales, normalisation).
        spent = storage["payload_bytes"] + storage["scales_bytes"] + storage["normalisation_bytes"]
        # With an ensemble shared by many materials (as the released one, trained on 18), its bytes
        # are not this material's cost: the same comparison without them, from the same passes.
        coded = spent - storage["sections"]["dictionaries"]
        base, shared = pca_baselines(reference, [spent, coded])
        out["pca"] = base
        out["sigma_pca"] = mse / base["mse"] if base["mse"] > 0 else float("inf")
        out["pca_shared_dictionaries"] = shared
        out["sigma_pca_shared_dictionaries"] = mse / shared["mse"] if shared["mse"] > 0 else float("inf")
    return out


#: Bytes of patches one error pass reads and decodes at once (``batch=None``): larger blocks are
#: fresh pages on every allocation here, and batch 1 ran linear_mse 2-3.5x faster than batch 4
#: on a 40 x 40 UBO2014 material.
PASS_BYTES = 16 << 20


def _slices(
    decoder: Decoder | FactorDecoder, reference: BTFStore, valid: np.ndarray, batch: int | None
) -> Iterator[tuple[slice, np.ndarray, np.ndarray, np.ndarray | None]]:
    """(lights, reference, decoded, mask of the real texels or None) in slices of about 8 MB.

    Temporaries of 32 MB and more are fresh pages on every allocation (glibc maps them), which
    made the error passes several times slower; the slices keep every temporary small."""
    P, V = reference.patch, reference.meta.n_view
    if batch is None:  # patches of at most 16 MB in all: a 27 MB UBO2014 patch goes one at a time
        batch = max(1, PASS_BYTES // (reference.patch_values * 3 * 4))
    for first, ref in reference.iter_batches(batch):
        dec = decoded_patches(decoder, P, reference.cols, first, len(ref))
        v = valid[first : first + len(ref)]
        mask = None if v.all() else v.astype(np.float32)[:, None, :, :, None, None]
        step = max(1, (8 << 20) // (len(ref) * 3 * P * P * V * 4))
        for l0 in range(0, reference.meta.n_light, step):
            ls = slice(l0, l0 + step)
            yield ls, ref[..., ls, :], dec[..., ls, :], mask


def _difference(ref: np.ndarray, dec: np.ndarray, mask: np.ndarray | None) -> np.ndarray:
    """decoded - reference over the real texels, in float32 (sums of it are taken in float64)."""
    d = dec - ref
    if mask is not None:
        d *= mask
    return d


def _sum_sq(d: np.ndarray, L: int, V: int) -> np.ndarray:
    """Per angular image, the float64 sum of squares of float32 ``d`` (..., L, V)."""
    d = d.reshape(-1, L * V)
    return np.einsum("ij,ij->j", d, d, dtype=np.float64).reshape(L, V)


def _check_like(decoder: Decoder | FactorDecoder, reference: BTFStore) -> None:
    a, b = decoder.meta, reference.meta
    if (a.height, a.width, a.n_light, a.n_view) != (b.height, b.width, b.n_light, b.n_view):
        raise ParameterError(
            f"reference {reference.path} is {b.width} x {b.height} texels x {b.n_light} x {b.n_view} directions, "
            f"the decoded BTF {a.width} x {a.height} x {a.n_light} x {a.n_view}"
        )


def linear_mse(decoder: Decoder | FactorDecoder, reference: BTFStore, batch: int | None = None) -> float:
    """Linear-RGB MSE of the decoded BTF (clamped, as decoded) over the real texels: one pass.

    >>> from sparsebtf.decode import Decoder
    >>> with tiny_store() as st:
    ...     a, b = linear_mse(Decoder(tiny_archive()), st), evaluate(Decoder(tiny_archive()), st, pca=False)["mse"]
    >>> bool(abs(a - b) <= 1e-9 * b)
    True
    """
    _check_like(decoder, reference)
    valid = _valid_mask(reference)
    L, V = reference.meta.n_light, reference.meta.n_view
    sq = np.zeros((L, V))  # per angular image, then summed: the very sums evaluate() takes
    for ls, ref, dec, mask in _slices(decoder, reference, valid, batch):
        sq[ls] += _sum_sq(_difference(ref, dec, mask), ref.shape[-2], V)
    return float(sq.sum() / (float(valid.sum()) * 3 * L * V))


def seam_visibility(img: np.ndarray, patch: int) -> float:
    """Block artefacts of one (H, W, 3) image: the mean absolute step between neighbouring texels
    across patch borders over the same inside patches (1 for an image without blocks).

    >>> img = np.zeros((4, 4, 3)); img[:, 2:] = 1.0
    >>> seam_visibility(img, 2) > 1, seam_visibility(np.ones((4, 4, 3)), 2)
    (True, 1.0)
    """
    steps = []
    for axis in (0, 1):
        d = np.abs(np.diff(img.astype(np.float64), axis=axis)).mean(axis=2)
        border = (np.arange(d.shape[axis]) % patch) == patch - 1
        steps.append((np.compress(border, d, axis=axis), np.compress(~border, d, axis=axis)))
    across = np.concatenate([s[0].reshape(-1) for s in steps])
    inside = np.concatenate([s[1].reshape(-1) for s in steps])
    if across.size == 0 or inside.size == 0 or inside.mean() == 0:
        return 1.0 if across.size == 0 or across.mean() == 0 else float("inf")
    return float(across.mean() / inside.mean())


def seams(decoder: Decoder, reference: BTFStore, unfiltered: Decoder | None = None) -> dict:
    """:func:`seam_visibility` of the decoded and the original image at a frontal and a grazing
    (light, view) pair: a decoded ratio well above the original's is visible blocking. With
    ``unfiltered`` (the same archive without its border filter) also that decoder's, as
    ``without_filter``.

    >>> from sparsebtf.decode import Decoder
    >>> with tiny_store() as st:
    ...     sorted(seams(Decoder(tiny_archive()), st)["frontal"])
    ['decoded', 'light', 'original', 'view']
    """
    m, P = reference.meta, reference.patch
    out = {}
    for name, pick in (("frontal", np.argmin), ("grazing", np.argmax)):
        li, vi = int(pick(m.light.theta_deg)), int(pick(m.view.theta_deg))
        out[name] = {
            "light": li,
            "view": vi,
            "decoded": seam_visibility(decoder.angular_image(li, vi), P),
            "original": seam_visibility(reference.angular_image(li, vi), P),
        }
        if unfiltered is not None:
            out[name]["without_filter"] = seam_visibility(unfiltered.angular_image(li, vi), P)
    return out


def pca_baseline(store: BTFStore, budget_bytes: int, power_iterations: int = 3, seed: int = 0) -> dict:
    """MSE of a truncated SVD per YUV channel with float16 factors using ``budget_bytes`` in all.

    Components are shared out equally between channels: n = budget / (3 * 2 * (T + A)). The top-n
    right singular vectors come from seeded randomized subspace iteration with a Rayleigh-Ritz
    step (Halko, Martinsson and Tropp 2011), streamed patch by patch, so memory is bounded by
    a patch and by A x (n + oversampling), never by the BTF; the subspace is exact whenever it
    is at least as wide as the matrix's rank. It reads the store ``power_iterations + 2`` times.

    >>> with tiny_store() as st:
    ...     base = pca_baseline(st, budget_bytes=2000)
    >>> base["mse"] > 0 and base["components"] >= 1
    True
    """
    return pca_baselines(store, [budget_bytes], power_iterations, seed)[0]


def pca_baselines(store: BTFStore, budgets: list[int], power_iterations: int = 3, seed: int = 0) -> list[dict]:
    """:func:`pca_baseline` for each of ``budgets``, all from the subspace of the largest one
    and one final pass: the store is read ``power_iterations + 2`` times in all, not that many
    times per budget (at 400 x 400 texels each read is 44 GB). A smaller budget's components are
    the leading Ritz vectors of the wider subspace, nearer the singular vectors than a subspace
    of its own width would give.

    >>> with tiny_store() as st:
    ...     [b["components"] for b in pca_baselines(st, [400, 800])]
    [1, 2]
    """
    m = store.meta
    valid = _valid_mask(store)
    T, A = int(valid.sum()), m.n_light * m.n_view
    ns = [min(max(1, int(b // (3 * 2 * (T + A)))), T, A) for b in budgets]
    sub = subspace(store, max(ns), power_iterations, seed, transform=RGB_TO_YUV)
    basis = [b[:, : max(ns)].astype(np.float16).astype(np.float64) for b in sub.basis]
    sq = np.zeros(len(ns))
    for _, rows in texel_rows(store, valid):
        yuv = np.tensordot(RGB_TO_YUV, rows, axes=([1], [0]))
        coef = [(yuv[c] @ basis[c]).astype(np.float16).astype(np.float64) for c in range(3)]
        for i, n in enumerate(ns):  # column j of coef depends on basis column j only
            rec = np.stack([coef[c][:, :n] @ basis[c][:, :n].T for c in range(3)])
            sq[i] += float(((np.tensordot(YUV_TO_RGB, rec, axes=([1], [0])) - rows) ** 2).sum())
    return [{"components": n, "bytes": int(3 * 2 * n * (T + A)), "mse": e / (T * A * 3)} for n, e in zip(ns, sq)]
