"""Decoding from an archive: patches, angular images (sampled or interpolated), texels.

An angular image needs, per patch, only the rows of U3/U4 for its light/view: the seed's
equation (1) applied to the patch's few coefficients. Interpolation happens in coefficient space
by mixing U3/U4 rows (the product is bilinear in them, so this equals mixing decoded samples);
with per-image normalisation the mix runs over decoded sample pairs instead, which is exact too.
"""

from __future__ import annotations

import threading
from pathlib import Path

import numpy as np

from .archive import CHANNELS, Archive
from .backends import Backend, Finish, ImageRequest, Mixes, PatchCoefficients, dispatch, finished
from .btf import BTFMeta
from .color import YUV_TO_RGB
from .deblock import axis_correction, borders, weights_of
from .domain import Domain
from .errors import FormatError, ParameterError


def parse_crop(value: str | list | tuple | None) -> tuple[int, int, int, int] | None:
    """A crop ``x,y,w,h`` (text or four integers) as a tuple; None stays None. Whether it fits
    the texture is the decoder's check.

    >>> parse_crop("0,0,64,32")
    (0, 0, 64, 32)
    """
    if value is None:
        return None
    items = value.split(",") if isinstance(value, str) else list(value) if isinstance(value, (list, tuple)) else [value]
    try:
        if len(items) != 4 or any(
            isinstance(v, bool) or (isinstance(v, str) and not v.strip().isdigit()) for v in items
        ):
            raise ValueError
        vals = tuple(int(v) for v in items)
        if any(not isinstance(v, (int, str)) for v in items) or any(v < 0 or v >= 10**9 for v in vals):
            raise ValueError
    except (TypeError, ValueError):
        raise ParameterError(f"crop = {value!r}: expected x,y,w,h (four non-negative integers)") from None
    return vals  # type: ignore[return-value]


class _Images:
    """What every decoder offers on top of its :meth:`mixed_images`: sampled and interpolated
    angular images, with the same checks and messages whatever the codec."""

    meta: BTFMeta
    clamp: bool

    def mixed_images(self, mixes: Mixes, crop: tuple[int, int, int, int] | None = None) -> np.ndarray:
        raise NotImplementedError

    def _clamped(self, rgb: np.ndarray) -> np.ndarray:
        """In place: negative radiance (ringing of a truncated sum) to zero, unless ``clamp`` is off."""
        if self.clamp:
            np.maximum(rgb, 0.0, out=rgb)
        return rgb

    def angular_image(self, light: int, view: int, crop: tuple[int, int, int, int] | None = None) -> np.ndarray:
        """The sampled angular image (light index, view index), optionally a crop (x, y, w, h)."""
        check_image(self.meta, light, view)
        one = np.ones(1)
        return self.mixed_image(np.array([light]), one, np.array([view]), one, crop)

    def interpolated_image(
        self,
        theta_l: float,
        phi_l: float,
        theta_v: float,
        phi_v: float,
        interp: str = "gaussian",
        crop: tuple[int, int, int, int] | None = None,
    ) -> np.ndarray:
        """The angular image at arbitrary directions (degrees), interpolated in coefficient space."""
        return self.interpolated_images(np.array([[theta_l, phi_l, theta_v, phi_v]]), interp, crop)[0]

    def interpolated_images(
        self, directions: np.ndarray, interp: str = "gaussian", crop: tuple[int, int, int, int] | None = None
    ) -> np.ndarray:
        """(D, h, w, 3) images for a batch of (theta_l, phi_l, theta_v, phi_v) rows in degrees."""
        d = np.asarray(directions, dtype=np.float64).reshape(-1, 4)
        li, lw = self.meta.light.weights(d[:, 0], d[:, 1], interp)
        vi, vw = self.meta.view.weights(d[:, 2], d[:, 3], interp)
        return self.mixed_images(Mixes(li, lw, vi, vw), crop)

    def mixed_image(
        self,
        lidx: np.ndarray,
        lw: np.ndarray,
        vidx: np.ndarray,
        vw: np.ndarray,
        crop: tuple[int, int, int, int] | None = None,
    ) -> np.ndarray:
        """sum_ij lw_i vw_j * image(lidx_i, vidx_j), for all texels or a crop (x, y, w, h)."""
        return self.mixed_images(Mixes(*(np.asarray(v)[None] for v in (lidx, lw, vidx, vw))), crop)[0]

    def _check_rect(self, y0: int, y1: int, x0: int, x1: int) -> None:
        check_rect(self.meta, y0, y1, x0, x1)


def check_image(meta, light: int, view: int) -> None:
    """A sampled angular image's indices, within the BTF's.

    >>> check_image(tiny.meta, 4, 0)
    Traceback (most recent call last):
    ...
    sparsebtf.errors.ParameterError: angular image (light 4, view 0) outside 0..3 x 0..3
    """
    if not (0 <= light < meta.n_light and 0 <= view < meta.n_view):
        raise ParameterError(
            f"angular image (light {light}, view {view}) outside 0..{meta.n_light - 1} x 0..{meta.n_view - 1}"
        )


def check_rect(meta, y0: int, y1: int, x0: int, x1: int) -> None:
    """A texel rectangle within the texture, at least one texel wide and high.

    >>> check_rect(tiny.meta, 0, 7, 0, 1)
    Traceback (most recent call last):
    ...
    sparsebtf.errors.ParameterError: texel rectangle x 0..0, y 0..6 is outside the 6 x 6 texture
    >>> check_rect(tiny.meta, 0, 5, 2, 2)
    Traceback (most recent call last):
    ...
    sparsebtf.errors.ParameterError: texel rectangle of 0 x 5 texels (width x height) is empty
    """
    if y1 <= y0 or x1 <= x0:
        raise ParameterError(f"texel rectangle of {x1 - x0} x {y1 - y0} texels (width x height) is empty")
    if not (0 <= y0 < y1 <= meta.height and 0 <= x0 < x1 <= meta.width):
        raise ParameterError(
            f"texel rectangle x {x0}..{x1 - 1}, y {y0}..{y1 - 1} is outside the {meta.width} x {meta.height} texture"
        )


class Decoder(_Images):
    """Random-access decoding of one archive; also a :class:`~sparsebtf.btf.Source`.

    Radiance is non-negative: decoded RGB is clamped at zero (``clamp=False`` gives the raw sum,
    e.g. to look at one signed YUV channel). An archive's fitted border filter
    (:mod:`sparsebtf.deblock`) is applied on every path; ``deblock=False`` decodes without it.
    An archive's shared angular base (:mod:`sparsebtf.angular_base`) is added on every path,
    after the filter (which corrects the coefficients' error); ``base=False`` leaves it out.

    >>> dec = Decoder(tiny_archive())
    >>> dec.angular_image(1, 2).shape, dec.interpolated_image(30, 10, 0, 0, "bilinear").shape, dec.texel(2, 3).shape
    ((6, 6, 3), (6, 6, 3), (4, 4, 3))
    """

    def __init__(
        self,
        archive: Archive | str,
        backend: Backend | None = None,
        clamp: bool = True,
        deblock: bool = True,
        base: bool = True,
    ):
        self.archive = archive if isinstance(archive, Archive) else Archive(archive)
        self.clamp = clamp
        self._base = self.archive.base if base else None
        # The archive's fitted border filter (sparsebtf.deblock); deblock=False decodes without it.
        self._deblock = (
            weights_of(self.archive.header.get("deblock"), str(self.archive.path), self.archive.patch)
            if deblock
            else None
        )
        self.backend = dispatch(backend)
        self.meta: BTFMeta = self.archive.meta
        self.name = str(self.archive.path)
        self._norm = self.archive.normalisation()
        self._domain = Domain.from_json(self.archive.header.get("domain"))
        self._prepared: dict[tuple[str, bytes], PatchCoefficients] = {}
        self._lock = threading.Lock()

    # -- whole patches --------------------------------------------------------------------------
    def patches(self, patch_ids: np.ndarray) -> np.ndarray:
        """(n, 3, P, P, L, V) RGB of the given patches (denormalised, deblocked, clamped)."""
        return self._clamped(self._to_rgb(self.channels(patch_ids)))

    def channels(self, patch_ids: np.ndarray, deblock: bool = True) -> np.ndarray:
        """(3, n, P, P, L, V): the coded channels of the given patches as the archive's domain
        holds them (YUV, or log-luminance and relative chroma), denormalised; deblocked unless
        ``deblock`` is False (the border filter works here, where the codec made its error);
        with the base added."""
        a = self.archive
        patch_ids = np.asarray(patch_ids, dtype=np.int64)
        ch = np.empty((3, len(patch_ids)) + a.dims, np.float32)
        for ci, c in enumerate(CHANNELS):
            d, cnt, loc, val = a.coefficients(c, patch_ids)
            ch[ci] = self.backend.reconstruct(d, cnt, loc, val, a.ensembles[c])
        ch = self._denormalised(ch)
        if deblock and self._deblock is not None:
            ch = self._deblocked(patch_ids, ch)
        if self._base is not None:
            ch += self._base.patches(patch_ids, a.patch, a.cols, *a.dims[2:])
        return ch

    def _denormalised(self, ch: np.ndarray) -> np.ndarray:
        """Coded channels (3, n, a, b, L, V) times the per-angular-image std plus mean, in place."""
        if self._norm is not None:  # in place: the batch's arrays are large
            ch *= self._norm[1][:, None, None, None]
            ch += self._norm[0][:, None, None, None]
        return ch

    def _to_rgb(self, ch: np.ndarray) -> np.ndarray:
        """Denormalised coded channels (3, n, ...) to linear RGB (n, 3, ...), unclamped."""
        yuv = self._domain.inverse(ch)
        # One (3 x 3)(3 x m) product per patch straight into (n, 3, ...): no transposed copy.
        n = yuv.shape[1]
        rgb = np.empty((n, 3) + yuv.shape[2:], np.float32)
        np.matmul(YUV_TO_RGB.astype(np.float32), yuv.reshape(3, n, -1).transpose(1, 0, 2), out=rgb.reshape(n, 3, -1))
        return rgb

    def _texels(self, patch_ids: np.ndarray, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
        """(3, n, r, q, L, V) denormalised coded channels of the texels (rows x cols, patch-local)
        of each patch, straight from its coefficients: the U1/U2 rows first, then one
        (L x n3)(n3 x n4)(n4 x V) product per texel, so a patch's edge costs its share of a patch."""
        a = self.archive
        ids, rows, cols = (np.asarray(v, np.int64) for v in (patch_ids, rows, cols))
        ch = np.empty((3, len(ids), len(rows), len(cols)) + a.dims[2:], np.float32)
        for ci, c in enumerate(CHANNELS):
            u1, u2, u3, u4 = a.ensembles[c].factors
            d, cnt, loc, val = a.coefficients(c, ids)
            l1, l2, l3, l4 = np.unravel_index(loc, a.dims)
            kz = np.repeat(d, cnt)[:, None]
            w = (
                val[:, None, None]
                * u1[kz, rows[None], l1[:, None]][:, :, None]
                * u2[kz, cols[None], l2[:, None]][:, None]
            )
            core = np.zeros((len(ids),) + a.dims[2:] + (len(rows), len(cols)), np.float32)
            np.add.at(core, (np.repeat(np.arange(len(ids)), cnt), l3, l4), w)
            for k in np.unique(d):
                sel = np.flatnonzero(d == k)
                ch[ci, sel] = u3[k] @ core[sel].transpose(0, 3, 4, 1, 2) @ u4[k].T
        return self._denormalised(ch)

    def _rect(self, y0: int, y1: int, x0: int, x1: int) -> np.ndarray:
        """(h, w, 3, L, V) denormalised coded channels of a small texel rectangle, patch by patch."""
        P, cols = self.archive.patch, self.archive.cols
        out = np.empty((y1 - y0, x1 - x0, 3) + self.archive.dims[2:], np.float32)
        for py in range(y0 // P, -(-y1 // P)):
            for px in range(x0 // P, -(-x1 // P)):
                ya, yb, xa, xb = max(y0, py * P), min(y1, py * P + P), max(x0, px * P), min(x1, px * P + P)
                t = self._texels([py * cols + px], np.arange(ya, yb) - py * P, np.arange(xa, xb) - px * P)
                out[ya - y0 : yb - y0, xa - x0 : xb - x0] = t[:, 0].transpose(1, 2, 0, 3, 4)
        return out

    def _area(self) -> tuple[int, int, int, int]:
        """(y0, y1, x0, x1): the texels this archive stores (a subset's scene and its context
        patches); the filter reads no texel outside it, so patch borders on its edge are not filtered."""
        sub = self.archive.subset
        x, y, w, h = self._grid_rect(sub["patch_origin"], sub["patch_grid"]) if sub else self._default_rect()
        return y, y + h, x, x + w

    def _deblocked(self, ids: np.ndarray, ch: np.ndarray) -> np.ndarray:
        """Coded channels ``ch`` (3, n, P, P, L, V) of patches ``ids`` deblocked in place: the jump
        at each of a patch's four borders (against its neighbour's edge texels, decoded from
        coefficients, where the neighbour is inside the decoded area) moves the patch's texels
        within the filter's depth of it; all jumps are taken before any texel moves."""
        a, P, w = self.archive, self.archive.patch, self._deblock
        y0, y1, x0, x1 = self._area()
        py, px = np.divmod(ids, a.cols)
        full, jumps = np.arange(P), []
        for axis, side in ((0, -1), (0, 1), (1, -1), (1, 1)):
            qy, qx = (py + side, px) if axis == 0 else (py, px + side)
            sel = np.flatnonzero((qy * P >= y0) & (qy * P < y1) & (qx * P >= x0) & (qx * P < x1))
            if sel.size:
                edge, m = [P - 1 if side < 0 else 0], (0 if side < 0 else P - 1)
                nbr = self._texels(qy[sel] * a.cols + qx[sel], *((edge, full) if axis == 0 else (full, edge)))
                sel = slice(None) if sel.size == len(ids) else sel  # a slice keeps the in-place updates views
                own = ch[:, sel, m : m + 1] if axis == 0 else ch[:, sel, :, m : m + 1]
                jumps.append((axis, side, sel, own - nbr if side < 0 else nbr - own))  # x[b] - x[b - 1]
        for axis, side, sel, d in jumps:
            for k in range(w.shape[2]):
                t = k if side < 0 else P - 1 - k  # the patch's texel b + k (moves down) or b - 1 - k (up)
                step = (w[axis, :, k].reshape(3, 1, 1, 1, 1, 1) * d) * (-1 if side < 0 else 1)
                if axis == 0:
                    ch[:, sel, t : t + 1] += step
                else:
                    ch[:, sel, :, t : t + 1] += step
        return ch

    def _patch_ids(self, y0: int, y1: int, x0: int, x1: int) -> tuple[np.ndarray, int, int, int, int]:
        P, cols = self.archive.patch, self.archive.cols
        py0, py1, px0, px1 = y0 // P, -(-y1 // P), x0 // P, -(-x1 // P)
        ids = (np.arange(py0, py1)[:, None] * cols + np.arange(px0, px1)[None, :]).reshape(-1)
        return ids, py0, py1, px0, px1

    def read_texels(self, y0: int, y1: int, x0: int, x1: int) -> np.ndarray:
        P = self.archive.patch
        ids, py0, py1, px0, px1 = self._patch_ids(y0, y1, x0, x1)
        blk = self.patches(ids).reshape(py1 - py0, px1 - px0, 3, P, P, *self.archive.dims[2:])
        # (py, px, c, i, j, l, v) -> (py, i, px, j, l, v, c)
        img = blk.transpose(0, 3, 1, 4, 5, 6, 2).reshape((py1 - py0) * P, (px1 - px0) * P, *self.archive.dims[2:], 3)
        return img[y0 - py0 * P : y1 - py0 * P, x0 - px0 * P : x1 - px0 * P]

    def texel(self, y: int, x: int) -> np.ndarray:
        """One texel's full light x view table (L, V, 3), from its patch's coefficients alone (per
        channel sum_c v_c U1[y', l1] U2[x', l2] U3[:, l3] U4[:, l4]^T); deblocked, it also decodes
        the texels of the borders within the filter's depth (at most four more per axis)."""
        self._check_rect(y, y + 1, x, x + 1)
        t, fixes = None, []  # t: this texel's (3, L, V) coded channels
        if self._deblock is not None:
            P, depth, (y0, y1, x0, x1) = self.archive.patch, self._deblock.shape[2], self._area()
            for axis, at, lo, hi in ((0, y, y0, y1), (1, x, x0, x1)):
                a0, a1 = max(lo, at - depth), min(hi, at + depth + 1)
                where = borders(a0, a1 - a0, P, lo, hi)
                if where.size:  # the line through this texel, decoded at the borders' two sides only
                    shape = (a1 - a0, 1) if axis == 0 else (1, a1 - a0)
                    line = np.zeros(shape + (3,) + self.archive.dims[2:], np.float32)
                    for i in sorted({at - a0, *where.tolist(), *(where - 1).tolist()}):
                        pos = (i, 0) if axis == 0 else (0, i)
                        if t is not None and i == at - a0:
                            line[pos] = t
                        else:
                            ty, tx = (a0 + i, x) if axis == 0 else (y, a0 + i)
                            line[pos] = self._rect(ty, ty + 1, tx, tx + 1)[0, 0]
                    at_line = (at - a0, 0) if axis == 0 else (0, at - a0)
                    t = line[at_line].copy() if t is None else t
                    fixes.append(axis_correction(line, axis, where, self._deblock[axis])[at_line])
        t = self._rect(y, y + 1, x, x + 1)[0, 0] if t is None else t
        t = sum(fixes, t)
        if self._base is not None:
            t = t + self._base.texel(y, x, *self.archive.dims[2:])
        rgb = self._to_rgb(t[:, None])[0]  # (3, L, V)
        return self._clamped(np.ascontiguousarray(np.moveaxis(rgb, 0, -1), dtype=np.float32))

    # -- angular images -------------------------------------------------------------------------
    def mixed_images(self, mixes: Mixes, crop: tuple[int, int, int, int] | None = None) -> np.ndarray:
        """(D, h, w, 3): image d = sum_ij light_w[d, i] view_w[d, j] * image(light[d, i], view[d, j])."""
        x, y, w, h = crop if crop is not None else self._default_rect()
        self._check_rect(y, y + h, x, x + w)
        self.archive.check_directions(np.asarray(mixes.light).reshape(-1), np.asarray(mixes.view).reshape(-1))
        if self._deblock is None:
            return self._mixed(mixes, (x, y, w, h), (x, y, w, h), None)
        # The filter needs the texels up to its depth beyond the crop (inside the decoded area).
        d, (ay0, ay1, ax0, ax1), P = self._deblock.shape[2], self._area(), self.archive.patch
        ey0, ey1, ex0, ex1 = max(ay0, y - d), min(ay1, y + h + d), max(ax0, x - d), min(ax1, x + w + d)
        where = (borders(ey0, ey1 - ey0, P, ay0, ay1), borders(ex0, ex1 - ex0, P, ax0, ax1))
        return self._mixed(mixes, (ex0, ey0, ex1 - ex0, ey1 - ey0), (x, y, w, h), where)

    def _mixed(
        self, mixes: Mixes, rect: tuple[int, int, int, int], crop: tuple[int, int, int, int], where
    ) -> np.ndarray:
        """:meth:`mixed_images` of a checked crop (x, y, w, h) decoded over ``rect``, which holds
        it and the texels the border filter reads at the borders ``where`` (None: no filter); the
        filter, the crop and the base (:class:`~sparsebtf.backends.Finish`) run before the images
        leave the archive's domain."""
        x, y, w, h = rect
        ids, py0, py1, px0, px1 = self._patch_ids(y, y + h, x, x + w)
        n_mix = len(mixes.light)
        window = (y - py0 * self.archive.patch, x - px0 * self.archive.patch, h, w)
        floor = 0.0 if self.clamp else None
        local = (crop[1] - y, crop[0] - x, crop[3], crop[2])
        weights = None if where is None else self._deblock
        if self._norm is None and self._domain.linear:
            if where is None and self._base is None:
                return self._request(ids, px1 - px0, window, mixes, YUV_TO_RGB, floor)
            fin = Finish(local, weights, where or (np.empty(0, np.int64),) * 2)
            if self._base is not None:
                fin.channel = self._base.channel
                fin.angular, fin.spatial = self._base.terms(mixes, crop, self.meta.n_view)
            return self._request(ids, px1 - px0, window, mixes, YUV_TO_RGB, floor, fin)
        # Normalised per angular image, or a non-linear domain: mix decoded samples, all pairs
        # decoded in one batch.
        lidx, vidx = np.asarray(mixes.light), np.asarray(mixes.view)
        ml, mv = lidx.shape[1], vidx.shape[1]
        li = np.repeat(lidx, mv, axis=1).reshape(-1)
        vi = np.tile(vidx, (1, ml)).reshape(-1)
        one = np.ones((len(li), 1))
        samples = self._request(ids, px1 - px0, window, Mixes(li[:, None], one, vi[:, None], one), np.eye(3), None)
        if self._norm is not None:  # (D ml mv, h, w, 3) * per (image, channel) std + mean
            samples = samples * self._norm[1][:, li, vi].T[:, None, None] + self._norm[0][:, li, vi].T[:, None, None]
        if where is not None:
            samples = finished(samples, Finish(local, weights, where))
        h, w = samples.shape[1:3]
        samples = np.moveaxis(self._domain.inverse(np.moveaxis(samples, 3, 0)), 0, 3).reshape(n_mix, ml * mv, h, w, 3)
        wts = (np.asarray(mixes.light_w)[:, :, None] * np.asarray(mixes.view_w)[:, None, :]).reshape(n_mix, ml * mv)
        yuv = np.einsum("dshwc,ds->dhwc", samples, wts.astype(np.float32))
        rgb = np.tensordot(yuv, YUV_TO_RGB.astype(np.float32), axes=([3], [1]))
        return self._clamped(np.ascontiguousarray(rgb, dtype=np.float32))

    def _request(self, ids: np.ndarray, cols: int, window, mixes: Mixes, matrix, floor, finish=None) -> np.ndarray:
        """(D, h, w, 3) from the backend: the patches ``ids`` (a block ``cols`` wide) under ``mixes``."""
        arc = self.archive
        req = ImageRequest(
            tuple(self._prepare(c, ids) for c in CHANNELS),
            tuple(arc.ensembles[c] for c in CHANNELS),
            mixes,
            cols,
            window,
            np.asarray(matrix, np.float32),
            floor,
            finish,
        )
        return self.backend.images(req)

    def _default_rect(self) -> tuple[int, int, int, int]:
        """All texels, or in a subset archive the texels of the scene's patches."""
        sub = self.archive.subset
        return (
            self._grid_rect(
                sub.get("scene_patch_origin", sub["patch_origin"]), sub.get("scene_patch_grid", sub["patch_grid"])
            )
            if sub
            else (0, 0, self.meta.width, self.meta.height)
        )

    def _check_rect(self, y0: int, y1: int, x0: int, x1: int) -> None:
        """Within the texture and, in a subset archive, within its scene's patches (its context
        patches only feed the border filter)."""
        check_rect(self.meta, y0, y1, x0, x1)
        if self.archive.subset:
            x, y, w, h = self._default_rect()
            if not (y <= y0 and y1 <= y + h and x <= x0 and x1 <= x + w):
                raise ParameterError(
                    f"{self.archive.path}: texels x {x0}..{x1 - 1}, y {y0}..{y1 - 1} are not in this subset archive "
                    f"(its scene's patches hold x {x}..{x + w - 1}, y {y}..{y + h - 1})"
                )

    def _grid_rect(self, origin, grid) -> tuple[int, int, int, int]:
        """(x, y, w, h) of the texels of a block of patches (its first patch, rows x cols)."""
        P, (py0, px0), (rows, cols) = self.archive.patch, origin, grid
        y1, x1 = min(self.meta.height, (py0 + rows) * P), min(self.meta.width, (px0 + cols) * P)
        return (px0 * P, py0 * P, x1 - px0 * P, y1 - py0 * P)

    def _prepare(self, c: str, ids: np.ndarray) -> PatchCoefficients:
        """One channel's coefficients of these patches laid out for decoding, built once (and kept
        for the last few patch sets, so a sequence of images pays the unpacking once)."""
        key = (c, np.asarray(ids, np.int64).tobytes())
        with self._lock:  # one decoder may serve concurrent requests (the service's threads)
            hit = self._prepared.get(key)
        if hit is None:
            a = self.archive
            d, cnt, loc, val = a.coefficients(c, ids)
            l1, l2, l3, l4 = np.unravel_index(loc, a.dims)
            hit = PatchCoefficients(d, np.concatenate([[0], np.cumsum(cnt)]), l1 * a.dims[1] + l2, l3, l4, val)
            with self._lock:
                if len(self._prepared) >= 8:
                    self._prepared.pop(next(iter(self._prepared)))
                self._prepared[key] = hit
        return hit

    def storage(self) -> dict:
        """The archive's bytes by section group (:meth:`Archive.storage`)."""
        return self.archive.storage()

    def close(self) -> None:
        self.archive.close()


class FactorDecoder(_Images):
    """Random-access decoding of a DFMF ``.btf`` (the PCA codec's output, or a UBO2014 file):
    per channel an angular image is SxV times the U rows of its light/view pairs, so it touches
    every texel's factors once and no other direction; mixes are of decoded samples, which is
    exact for the log-YUV colour model too.

    >>> from sparsebtf.pca import compress_pca
    >>> with tiny_store() as st:
    ...     _ = compress_pca(st, tmp / "p.btf", budget_bytes=6 * 2 * 53)
    >>> dec = FactorDecoder(tmp / "p.btf")
    >>> dec.angular_image(1, 2).shape, dec.interpolated_image(30, 10, 0, 0, "bilinear").shape, dec.texel(2, 3).shape
    ((6, 6, 3), (6, 6, 3), (4, 4, 3))
    """

    def __init__(self, path: str | Path, clamp: bool = True):
        from .formats.dfmf import DFMFSource

        self.source = DFMFSource(path)
        self.clamp = clamp
        self.meta: BTFMeta = self.source.meta
        self.name = str(path)

    def mixed_images(self, mixes: Mixes, crop: tuple[int, int, int, int] | None = None) -> np.ndarray:
        """(D, h, w, 3): image d = sum_ij light_w[d, i] view_w[d, j] * image(light[d, i], view[d, j])."""
        m = self.meta
        x, y, w, h = crop if crop is not None else (0, 0, m.width, m.height)
        self._check_rect(y, y + h, x, x + w)
        li, vi = np.asarray(mixes.light, np.int64), np.asarray(mixes.view, np.int64)
        if li.size and (li.min() < 0 or li.max() >= m.n_light or vi.min() < 0 or vi.max() >= m.n_view):
            raise ParameterError(f"direction indices outside 0..{m.n_light - 1} x 0..{m.n_view - 1}")
        rows = vi[:, None, :] * m.n_light + li[:, :, None]  # (D, ml, mv): DFMF rows are view-major
        wts = np.asarray(mixes.light_w, np.float64)[:, :, None] * np.asarray(mixes.view_w, np.float64)[:, None, :]
        pairs, where = np.unique(rows.reshape(-1), return_inverse=True)
        ch = np.stack(
            [self.source._sxv(c, y, y + h, x, x + w) @ self.source._channels[c].u[pairs].T for c in range(3)], -1
        )  # (h * w, pairs, 3)
        rgb = self.source._to_rgb(ch, self.clamp).astype(np.float64)
        mix = np.zeros((len(rows), len(pairs)))
        np.add.at(mix, (np.repeat(np.arange(len(rows)), rows[0].size), where), wts.reshape(-1))
        out = np.einsum("dp,tpc->dtc", mix, rgb).astype(np.float32)
        return out.reshape(len(rows), h, w, 3)

    def read_texels(self, y0: int, y1: int, x0: int, x1: int) -> np.ndarray:
        self._check_rect(y0, y1, x0, x1)
        return self.source.read_texels(y0, y1, x0, x1)

    def texel(self, y: int, x: int) -> np.ndarray:
        """One texel's light x view table (L, V, 3)."""
        return self.read_texels(y, y + 1, x, x + 1)[0, 0]

    def storage(self) -> dict:
        """Bytes of the file: the factors (U, SxV and scale values: the payload) and the rest."""
        size = Path(self.name).stat().st_size
        m = self.meta
        cols, rows = m.width * m.height, m.n_light * m.n_view
        payload = sum(ch.k * (rows + cols + 1) * ch.dtype.itemsize for ch in self.source._channels)
        return {
            "total_bytes": size,
            "payload_bytes": payload,
            "sections": {"factors": payload, "dictionaries": 0},
            "scales_bytes": 0,
            "normalisation_bytes": 0,
            "header_and_padding_bytes": size - payload,
        }

    def close(self) -> None:
        self.source.close()


def output_suffix(path: str | Path) -> str:
    """The file name suffix of a codec's output, by its signature: ``.btf`` for a DFMF file
    (the PCA codec), else ``.sbtf``.

    >>> output_suffix(tiny_archive())
    '.sbtf'
    """
    from .formats.dfmf import SIGNATURES

    if Path(path).is_dir():
        raise FormatError(f"{path}: a folder, not a .sbtf archive or a .btf")
    with open(path, "rb") as f:
        return ".btf" if f.read(10).startswith(SIGNATURES[1]) else ".sbtf"


def open_decoder(path: str | Path, backend: Backend | None = None, clamp: bool = True) -> Decoder | FactorDecoder:
    """The decoder of a codec's output, by its signature: ``.sbtf`` archive or DFMF ``.btf``.

    >>> type(open_decoder(tiny_archive())).__name__
    'Decoder'
    """
    return FactorDecoder(path, clamp) if output_suffix(path) == ".btf" else Decoder(path, backend, clamp)


def decoded_patches(decoder: Decoder | FactorDecoder, patch: int, cols: int, first: int, count: int) -> np.ndarray:
    """Patches ``first .. first + count - 1`` of a ``patch``-texel grid with ``cols`` columns,
    as (n, 3, P, P, L, V) RGB like a working store's (edge texels replicated into the padding),
    from any decoder: what error measurement compares against the store.

    >>> with tiny_store() as st:
    ...     a, b = decoded_patches(Decoder(tiny_archive()), 3, 2, 1, 2), Decoder(tiny_archive()).patches([1, 2])
    >>> bool(np.array_equal(a, b))
    True
    """
    if isinstance(decoder, Decoder) and decoder.archive.patch == patch and decoder.archive.cols == cols:
        return decoder.patches(np.arange(first, first + count))
    m, P = decoder.meta, patch
    out = []
    for pid in range(first, first + count):
        y0, x0 = (pid // cols) * P, (pid % cols) * P
        t = decoder.read_texels(y0, min(m.height, y0 + P), x0, min(m.width, x0 + P))  # (h, w, L, V, 3)
        t = np.pad(t, ((0, P - t.shape[0]), (0, P - t.shape[1]), (0, 0), (0, 0), (0, 0)), mode="edge")
        out.append(np.moveaxis(t, -1, 0))
    return np.stack(out)
