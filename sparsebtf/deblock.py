"""Decode-side deblocking with weights the encoder fits: each patch border's jump, spread over the
texels either side of it.

Every patch is coded on its own, so its truncated sum leaves a step at its borders that the
material does not have (leather with the defaults at 100 x 100: seams 5.96 against the
original's 1.06, BENCHMARKS.md). At a border b between texels b - 1 and b of one axis, with the
jump d = x[b] - x[b - 1] of the decoded channel, the filter adds ``w[axis, c, k] * d`` to
texel b - 1 - k and subtracts it from texel b + k, for k < :func:`depth_for` (both axes' terms
from the undeblocked image, so the filter is linear in the image and in its weights).

It works on the channels the codec coded, denormalised: YUV in the linear domain (where
interpolating filtered images is filtering the interpolated one), log-luminance and relative
chroma in the log domains, so a shadow beside a highlight moves by a fraction of the step in
log-luminance, not by a fraction of the highlight. Per angular image, normalisation is affine in
every texel alike, so filtering before or after it is the same.

A fixed blend made the error of an HDR metal 76- to 675-fold worse, where real highlight edges fall
on patch borders. So the weights, one per axis, channel and depth (12 numbers in the archive
header), are the least-squares fit to the original on sampled 2 x 2 blocks of patches, all
angular samples (:func:`fit`), and a material whose borders carry real edges gets weights near
zero. The gain is cross-validated between two halves of the blocks; a filter whose held-out gain
is under :data:`MIN_GAIN` is not stored, so decoding pays nothing.

Random access stays: a texel needs the texels at the borders within ``depth`` of it, its patch's
edge and its neighbour's (at most 2 x 2 more per axis); a patch needs its four neighbours' edge
rows and columns.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from .errors import CorruptFileError

DEPTH = 2  # texels each side of a border the filter moves (fewer in patches under 2 * DEPTH texels)
BLOCKS = (
    8  # 2 x 2 patch blocks the fit decodes (spread over the patch grid): 16 took twice as long for the same weights
)
MIN_GAIN = 0.005  # a fit that lowers the sampled squared error by less than this stores nothing
CHUNK = 4096  # angular samples per step of the fit (keeps its temporaries small)


def depth_for(patch: int) -> int:
    """Texels each side of a border the filter touches: :data:`DEPTH`, at most half a patch.

    >>> depth_for(10), depth_for(3), depth_for(1)
    (2, 1, 0)
    """
    return min(DEPTH, patch // 2)


def borders(start: int, length: int, patch: int, lo: int, hi: int) -> np.ndarray:
    """Local positions b of the patch borders in the texels [start, start + length) of one axis
    that have a texel on both sides in it and lie strictly inside the decodable extent [lo, hi).

    >>> borders(5, 12, 4, 0, 20).tolist()   # texels 5..16: borders at 8, 12 and 16
    [3, 7, 11]
    >>> borders(5, 12, 4, 0, 16).tolist()   # 16 is the texture's edge: no border there
    [3, 7]
    """
    b = np.arange(-(-max(start + 1, lo + 1) // patch) * patch, min(start + length, hi), patch)
    return b - start


def axis_correction(img: np.ndarray, axis: int, where: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """The filter's term along ``axis`` (0: y, 1: x) of ``img`` (H, W, 3, ...), the undeblocked
    channels, for the borders at local positions ``where`` and ``weights`` (3, depth).

    >>> img = np.zeros((1, 4, 3)); img[:, 2:] = 1.0
    >>> (img + axis_correction(img, 1, np.array([2]), np.full((3, 1), 0.25)))[0, :, 0].tolist()
    [0.0, 0.25, 0.75, 1.0]
    """
    out = np.zeros_like(img)
    where = np.asarray(where, np.int64)
    if where.size == 0:
        return out
    x, o = np.moveaxis(img, axis, 0), np.moveaxis(out, axis, 0)  # views: the axis first, channels third
    d = x[where] - x[where - 1]  # the jumps, (borders, other axis, 3, ...)
    shape = (1, 1, 3) + (1,) * (img.ndim - 3)
    for k in range(weights.shape[1]):
        step = weights[:, k].reshape(shape).astype(img.dtype) * d
        # Texels b - 1 - k and b + k of different borders never coincide (depth <= patch / 2).
        for t, sign in ((where - 1 - k, 1), (where + k, -1)):
            ok = (t >= 0) & (t < x.shape[0])
            o[t[ok]] += sign * step[ok]
    return out


def apply(img: np.ndarray, weights: np.ndarray, where: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
    """``img`` (H, W, 3, ...) deblocked: both axes' terms added (``where``: the y and x borders).

    >>> img = np.zeros((4, 4, 3)); img[2:] = 1.0
    >>> w = np.zeros((2, 3, 1)); w[0] = 0.5
    >>> apply(img, w, (np.array([2]), np.array([2])))[:, 0, 0].tolist()
    [0.0, 0.5, 0.5, 1.0]
    """
    return img + axis_correction(img, 0, where[0], weights[0]) + axis_correction(img, 1, where[1], weights[1])


def solve(gram: np.ndarray, rhs: np.ndarray) -> np.ndarray:
    """Per channel the weights minimising |e + G w|^2 from the normal equations (gram = G^T G,
    rhs = G^T e; float64), (3, n).

    >>> solve(np.eye(2)[None].repeat(3, 0), -np.ones((3, 2)) * 0.5)[0].tolist()
    [0.5, 0.5]
    """
    return np.stack([np.linalg.lstsq(g, -r, rcond=1e-10)[0] for g, r in zip(gram, rhs)])


def left_after(w: np.ndarray, gram: np.ndarray, rhs: np.ndarray, sq: np.ndarray) -> float:
    """|e + G w|^2 / |e|^2 over all channels, from the normal equations' sums (sq = e^T e).

    >>> left_after(np.full((3, 1), 0.5), np.ones((3, 1, 1)), -np.full((3, 1), 0.5), np.ones(3))
    0.75
    """
    after = sq + 2 * np.einsum("cj,cj->c", w, rhs) + np.einsum("cj,cjk,ck->c", w, gram, w)
    return float(after.sum() / sq.sum()) if sq.sum() > 0 else 1.0


def fit(
    decoded: Callable[[np.ndarray], np.ndarray],
    original: Callable[[np.ndarray], np.ndarray],
    grid: tuple[int, int],
    patch: int,
    extent: tuple[int, int],
    blocks: int = BLOCKS,
    min_gain: float = MIN_GAIN,
    to_channels: Callable[[np.ndarray], np.ndarray] | None = None,
) -> dict | None:
    """Fit the weights on up to ``blocks`` 2 x 2 blocks of patches spread over the ``grid``
    (rows, cols); ``decoded`` / ``original`` give patches (n, 3, P, P, L, V) by index: the
    undeblocked decode's channels and the reference, which ``to_channels`` (if given) maps to the
    same domain a few light rows at a time (whole patches would be 100 MB temporaries). The gain is cross-validated: the weights fitted on every
    other block are measured on the others, both ways, so a filter that only fits noise is not
    kept. None when there are fewer than two blocks or the held-out error falls by less than
    ``min_gain``; else the header entry: weights (2 axes, 3 channels, depth) fitted on all blocks
    and the held-out squared error's fraction that remains.

    A ramp along x decoded as a staircase (each 4-texel patch at its mean; 2 x 3 patches):

    >>> ramp = np.arange(12.0)[None, :] / 8 + np.zeros((8, 1))            # (y, x) texels
    >>> orig = ramp.reshape(2, 4, 3, 4).transpose(0, 2, 1, 3).reshape(6, 1, 4, 4, 1, 1)
    >>> orig = np.repeat(orig, 3, axis=1).astype(np.float32)             # (patches, channels, 4, 4, 1, 1)
    >>> dec = np.broadcast_to(orig.mean(axis=3, keepdims=True), orig.shape)
    >>> got = fit(lambda i: dec[i], lambda i: orig[i], (2, 3), 4, (8, 12))
    >>> got["weights"][1][0], got["sample_error_left"]   # x borders, channel 0: texels either side exact again
    ([0.375, 0.125], 0.5)
    """
    rows, cols = grid
    depth = depth_for(patch)
    if depth == 0 or (rows < 2 and cols < 2):
        return None
    br, bc = min(2, rows), min(2, cols)
    origins = [(py, px) for py in range(rows - br + 1) for px in range(cols - bc + 1)]
    picks = sorted({int(round(i)) for i in np.linspace(0, len(origins) - 1, min(blocks, len(origins)))})
    if len(picks) < 2:
        return None
    n = 2 * depth
    gram, rhs, sq = np.zeros((2, 3, n, n)), np.zeros((2, 3, n)), np.zeros((2, 3))  # per half: every other block
    units = [(j // depth, np.eye(depth)[j % depth][None].repeat(3, axis=0)) for j in range(n)]  # (axis, (3, depth))
    for half, (py, px) in enumerate(origins[i] for i in picks):
        ids = (np.arange(py, py + br)[:, None] * cols + np.arange(px, px + bc)[None, :]).reshape(-1)
        h, w = min(br * patch, extent[0] - py * patch), min(bc * patch, extent[1] - px * patch)
        where = tuple(borders(o * patch, ln, patch, 0, e) for o, ln, e in zip((py, px), (h, w), extent))
        dec, ref = decoded(ids), original(ids)
        step = max(1, CHUNK // dec.shape[5])
        # The fields are zero but within ``depth`` of a border: their sums need only those texels.
        near = [np.zeros(ln, bool) for ln in (h, w)]
        for a in (0, 1):
            for b in where[a]:
                near[a][max(0, b - depth) : b + depth] = True
        cross = near[0][:, None] | near[1][None, :]
        for l0 in range(0, dec.shape[4], step):
            part = ref[..., l0 : l0 + step, :]
            r = _texels(part if to_channels is None else to_channels(part), br, bc)[:h, :w]
            d = _texels(dec[..., l0 : l0 + step, :], br, bc)[:h, :w]
            # The unit fields, per channel as rows of a (2 depth) x (texels x samples) matrix: the
            # normal equations' sums are then BLAS products.
            g = np.stack([axis_correction(d, axis, where[axis], unit)[cross] for axis, unit in units])
            g = g.transpose(2, 0, 1, 3).reshape(3, n, -1).astype(np.float64)  # (3, fields, texels x samples)
            e = d - r
            sq[half % 2] += np.einsum("hwcn,hwcn->c", e, e, dtype=np.float64)
            e = e[cross].transpose(1, 0, 2).reshape(3, -1).astype(np.float64)
            gram[half % 2] += g @ g.transpose(0, 2, 1)
            rhs[half % 2] += (g @ e[:, :, None])[:, :, 0]
    held_out = sum(
        left_after(solve(gram[i], rhs[i]), gram[1 - i], rhs[1 - i], sq[1 - i]) * sq[1 - i].sum() for i in (0, 1)
    )
    left = float(held_out / sq.sum()) if sq.sum() > 0 else 1.0
    if left > 1 - min_gain:
        return None
    weights = solve(gram.sum(axis=0), rhs.sum(axis=0))
    return {
        "depth": depth,
        "weights": weights.reshape(3, 2, depth).transpose(1, 0, 2).tolist(),
        "sample_error_left": left,
    }


def _texels(p: np.ndarray, rows: int, cols: int) -> np.ndarray:
    """(rows * cols, 3, P, P, l, V) patches of a block (or some of their light rows) -> (rows P,
    cols P, 3, l V) texels."""
    n, c, P, _, L, V = p.shape
    return p.reshape(rows, cols, c, P, P, L * V).transpose(0, 3, 1, 4, 2, 5).reshape(rows * P, cols * P, c, L * V)


def weights_of(entry: object, where: str, patch: int) -> np.ndarray | None:
    """The (2, 3, depth) float32 weights of an archive's ``deblock`` header entry (None: no
    filter), checked: a malformed entry is a corrupt archive (``where`` names it).

    >>> weights_of({"depth": 1, "weights": [[[0.1], [0.2], [0.3]], [[0.0], [0.0], [0.0]]]}, "a.sbtf", 10).shape
    (2, 3, 1)
    >>> weights_of({"depth": 3, "weights": [1.0]}, "a.sbtf", 10)
    Traceback (most recent call last):
    ...
    sparsebtf.errors.CorruptFileError: a.sbtf: header entry deblock is not a filter of depth 1..5 with 2 x 3 x depth finite weights
    """
    if entry is None:
        return None
    try:
        depth = entry["depth"]  # type: ignore[index]
        w = np.asarray(entry["weights"], np.float64)  # type: ignore[index]
        ok = type(depth) is int and 1 <= depth <= max(1, patch // 2) and w.shape == (2, 3, depth)
        ok = ok and bool(np.isfinite(w).all()) and float(np.abs(w).max()) < 1e6
    except (TypeError, KeyError, ValueError):
        ok = False
    if not ok:
        raise CorruptFileError(
            f"{where}: header entry deblock is not a filter of depth 1..{max(1, patch // 2)} "
            "with 2 x 3 x depth finite weights"
        )
    return w.astype(np.float32)
