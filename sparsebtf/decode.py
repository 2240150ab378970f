"""Decoding from an archive: patches, angular images (sampled or interpolated), texels.

An angular image needs, per patch, only the rows of U3/U4 for its light/view: the seed's
equation (1) applied to the patch's few coefficients. Interpolation happens in coefficient space
by mixing U3/U4 rows (the product is bilinear in them, so this equals mixing decoded samples);
with per-image normalisation the mix runs over decoded sample pairs instead, which is exact too.
"""
from __future__ import annotations

import numpy as np

from .archive import CHANNELS, Archive
from .backends import Backend, NumpyBackend
from .btf import BTFMeta
from .color import YUV_TO_RGB
from .errors import ParameterError


class Decoder:
    """Random-access decoding of one archive; also a :class:`~sparsebtf.btf.Source`."""

    def __init__(self, archive: Archive | str, backend: Backend | None = None):
        self.archive = archive if isinstance(archive, Archive) else Archive(archive)
        self.backend = backend or NumpyBackend()
        self.meta: BTFMeta = self.archive.meta
        self.name = str(self.archive.path)
        self._norm = self.archive.normalisation()
        self._prepared: dict[tuple[str, bytes], tuple] = {}

    # -- whole patches --------------------------------------------------------------------------
    def patches(self, patch_ids: np.ndarray) -> np.ndarray:
        """(n, 3, P, P, L, V) RGB of the given patches (denormalised)."""
        a = self.archive
        patch_ids = np.asarray(patch_ids, dtype=np.int64)
        yuv = np.empty((3, len(patch_ids)) + a.dims, np.float32)
        for ci, c in enumerate(CHANNELS):
            d, cnt, loc, val = a.coefficients(c, patch_ids)
            yuv[ci] = self.backend.reconstruct(d, cnt, loc, val, a.ensembles[c])
        if self._norm is not None:
            yuv = yuv * self._norm[1][:, None, None, None] + self._norm[0][:, None, None, None]
        return np.moveaxis(np.tensordot(YUV_TO_RGB.astype(np.float32), yuv, axes=([1], [0])), 0, 1)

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
        return img[y0 - py0 * P: y1 - py0 * P, x0 - px0 * P: x1 - px0 * P]

    def texel(self, y: int, x: int) -> np.ndarray:
        """One texel's full light x view table (L, V, 3)."""
        self._check_rect(y, y + 1, x, x + 1)
        return self.read_texels(y, y + 1, x, x + 1)[0, 0]

    # -- angular images -------------------------------------------------------------------------
    def angular_image(self, light: int, view: int, crop: tuple[int, int, int, int] | None = None) -> np.ndarray:
        """The sampled angular image (light index, view index), optionally a crop (x, y, w, h)."""
        m = self.meta
        if not (0 <= light < m.n_light and 0 <= view < m.n_view):
            raise ParameterError(f"angular image (light {light}, view {view}) outside 0..{m.n_light - 1} x 0..{m.n_view - 1}")
        one = np.ones(1)
        return self.mixed_image(np.array([light]), one, np.array([view]), one, crop)

    def interpolated_image(self, theta_l: float, phi_l: float, theta_v: float, phi_v: float,
                           interp: str = "gaussian", crop: tuple[int, int, int, int] | None = None) -> np.ndarray:
        """The angular image at arbitrary directions (degrees), interpolated in coefficient space."""
        li, lw = self.meta.light.weights(theta_l, phi_l, interp)
        vi, vw = self.meta.view.weights(theta_v, phi_v, interp)
        return self.mixed_image(li[0], lw[0], vi[0], vw[0], crop)

    def mixed_image(self, lidx: np.ndarray, lw: np.ndarray, vidx: np.ndarray, vw: np.ndarray,
                    crop: tuple[int, int, int, int] | None = None) -> np.ndarray:
        """sum_ij lw_i vw_j * image(lidx_i, vidx_j), for all texels or a crop (x, y, w, h)."""
        x, y, w, h = crop if crop is not None else self._default_rect()
        self._check_rect(y, y + h, x, x + w)
        self.archive.check_directions(lidx, vidx)
        ids, py0, py1, px0, px1 = self._patch_ids(y, y + h, x, x + w)
        P = self.archive.patch
        if self._norm is None:
            yuv = self._coefficient_space(ids, lidx, lw, vidx, vw)
        else:
            yuv = np.zeros((3, len(ids), P, P), np.float32)
            for li, a in zip(lidx, lw):
                for vi, b in zip(vidx, vw):
                    one = np.ones(1)
                    sample = self._coefficient_space(ids, np.array([li]), one, np.array([vi]), one)
                    sample = sample * self._norm[1][:, li, vi, None, None, None] + self._norm[0][:, li, vi, None, None, None]
                    yuv += np.float32(a * b) * sample
        rgb = np.tensordot(YUV_TO_RGB.astype(np.float32), yuv, axes=([1], [0]))  # (3, n, P, P)
        img = rgb.reshape(3, py1 - py0, px1 - px0, P, P).transpose(1, 3, 2, 4, 0).reshape((py1 - py0) * P, (px1 - px0) * P, 3)
        return np.ascontiguousarray(img[y - py0 * P: y - py0 * P + h, x - px0 * P: x - px0 * P + w])

    def _coefficient_space(self, ids: np.ndarray, lidx: np.ndarray, lw: np.ndarray,
                           vidx: np.ndarray, vw: np.ndarray) -> np.ndarray:
        """(3, n, P, P) YUV of the patches for the mixed U3/U4 rows (no denormalisation)."""
        a = self.archive
        P, n3, n4 = a.patch, a.dims[2], a.dims[3]
        out = np.empty((3, len(ids), P, P), np.float32)
        for ci, c in enumerate(CHANNELS):
            ens = a.ensembles[c]
            d, base3, base4, cell, val = self._prepare(c, ids)
            u3 = sum(np.float32(w) * ens.factors[2].reshape(-1)[base3 + int(i) * n3] for i, w in zip(lidx, lw))
            u4 = sum(np.float32(w) * ens.factors[3].reshape(-1)[base4 + int(j) * n4] for j, w in zip(vidx, vw))
            core = np.bincount(cell, weights=val * u3 * u4, minlength=len(ids) * P * P)
            core = core.reshape(len(ids), P, P).astype(np.float32)
            out[ci] = np.einsum("nia,nab,njb->nij", ens.factors[0][d], core, ens.factors[1][d], optimize=True)
        return out

    def _default_rect(self) -> tuple[int, int, int, int]:
        """All texels, or in a subset archive the texels it holds."""
        sub = self.archive.subset
        if not sub:
            return (0, 0, self.meta.width, self.meta.height)
        P = self.archive.patch
        (py0, px0), (rows, cols) = sub["patch_origin"], sub["patch_grid"]
        y1, x1 = min(self.meta.height, (py0 + rows) * P), min(self.meta.width, (px0 + cols) * P)
        return (px0 * P, py0 * P, x1 - px0 * P, y1 - py0 * P)

    def _prepare(self, c: str, ids: np.ndarray) -> tuple:
        """Per coefficient, what every angular image of these patches needs, computed once:
        flat offsets into U3/U4 (row 0; add row * n), the (patch, l1, l2) cell, the value."""
        key = (c, np.asarray(ids, np.int64).tobytes())
        hit = self._prepared.get(key)
        if hit is None:
            a = self.archive
            n3, n4, P = a.dims[2], a.dims[3], a.patch
            d, cnt, loc, val = a.coefficients(c, ids)
            l1, l2, l3, l4 = np.unravel_index(loc, a.dims)
            kz = np.repeat(d, cnt)
            cell = (np.repeat(np.arange(len(ids)), cnt) * P + l1) * P + l2
            hit = (d, kz * n3 * n3 + l3, kz * n4 * n4 + l4, cell, val)
            if len(self._prepared) >= 8:
                self._prepared.pop(next(iter(self._prepared)))
            self._prepared[key] = hit
        return hit

    def _check_rect(self, y0: int, y1: int, x0: int, x1: int) -> None:
        m = self.meta
        if not (0 <= y0 < y1 <= m.height and 0 <= x0 < x1 <= m.width):
            raise ParameterError(f"texel rectangle x {x0}..{x1 - 1}, y {y0}..{y1 - 1} is outside the {m.width} x {m.height} texture")

    def close(self) -> None:
        self.archive.close()
