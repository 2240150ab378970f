"""The shared angular base: the few light x view components that every texel shares, stored once.

Why: a patch's coefficients code its texels' whole angular behaviour, so what all patches share
(the material's common reflectance lobe) is coded again in every patch, while PCA stores it once.
The base is the top components of the texel x (light, view) matrix of each YUV channel, chosen
over the channels by energy (every component costs the same bytes): per component an angular
image of A = L x V values and a weight per texel. The dictionaries then code only what is left
(:class:`ResidualStore`, a view over the working store that is never written), and every decoder
adds the base back before clamping. Its bytes come out of the archive's budget, and it exists
only in the linear domain without normalisation (where the residual is what the codec's error is
measured on).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .backends import Mixes
from .color import RGB_TO_YUV, YUV_TO_RGB
from .store import BTFStore

#: Section names in the archive (no ``.U``: that marks dictionary columns).
SECTIONS = ("base.angular", "base.spatial")


@dataclass
class Base:
    """``channel[i]``: the YUV channel (0, 1, 2) of component i; ``angular`` (A, n) its angular
    images (light-major, as stored), ``spatial`` (h, w, n) its texel weights from texel
    ``origin`` (y, x) on; both float32 holding the stored-precision values.

    >>> b = Base(np.array([0]), np.ones((4, 1), np.float32), np.full((2, 3, 1), 2.0, np.float32))
    >>> b.texel(1, 2, 2, 2)[:, 0, 0].tolist(), b.nbytes
    ([2.0, 0.0, 0.0], 20)
    """

    channel: np.ndarray
    angular: np.ndarray
    spatial: np.ndarray
    origin: tuple[int, int] = (0, 0)
    dtype: str = "<f2"

    @property
    def n(self) -> int:
        return int(self.channel.size)

    @property
    def nbytes(self) -> int:
        """What the archive stores for the base: both factor arrays at their precision."""
        return (self.angular.size + self.spatial.size) * np.dtype(self.dtype).itemsize

    def summary(self) -> dict:
        """The figures a report and ``info`` give."""
        return {
            "components": {c: int((self.channel == i).sum()) for i, c in enumerate("YUV")},
            "bytes": self.nbytes,
            "dtype": np.dtype(self.dtype).name,
        }

    def _weights(self, ys: np.ndarray, xs: np.ndarray) -> np.ndarray:
        """(..., n) texel weights at texel rows/columns (broadcast), edge texels replicated beyond."""
        h, w = self.spatial.shape[:2]
        y = np.clip(np.asarray(ys) - self.origin[0], 0, h - 1)
        x = np.clip(np.asarray(xs) - self.origin[1], 0, w - 1)
        return self.spatial[y, x]

    def _channels(self, weights: np.ndarray, angular: np.ndarray) -> np.ndarray:
        """(3, ..., m): per channel its components' weights (..., n) times ``angular`` (m, n) rows."""
        out = np.zeros((3,) + weights.shape[:-1] + angular.shape[:1], np.float32)
        for c in range(3):
            sel = np.flatnonzero(self.channel == c)
            if sel.size:
                out[c] = weights[..., sel] @ angular[:, sel].T
        return out

    def patches(self, ids: np.ndarray, patch: int, cols: int, n_light: int, n_view: int) -> np.ndarray:
        """(3, n, P, P, L, V) YUV of the base over patches ``ids`` of a grid ``cols`` patches wide."""
        w = self._patch_weights(ids, patch, cols)
        return self._channels(w, self.angular).reshape(3, len(w), patch, patch, n_light, n_view)

    def _patch_weights(self, ids: np.ndarray, patch: int, cols: int) -> np.ndarray:
        """(n, P, P, c) texel weights over patches ``ids`` of a grid ``cols`` patches wide."""
        ids = np.asarray(ids, np.int64)
        r = np.arange(patch)
        ys = (ids // cols)[:, None, None] * patch + r[None, :, None]
        xs = (ids % cols)[:, None, None] * patch + r[None, None, :]
        return self._weights(ys, xs)

    def texel(self, y: int, x: int, n_light: int, n_view: int) -> np.ndarray:
        """(3, L, V) YUV of the base at one texel."""
        return self._channels(self._weights(np.array([y]), np.array([x])), self.angular).reshape(3, n_light, n_view)

    def terms(self, mixes: Mixes, rect: tuple[int, int, int, int], n_view: int) -> tuple[np.ndarray, np.ndarray]:
        """The base of D mixed images over ``rect`` (x, y, w, h) as factors: the mixed angular rows
        (D, n), ``[d, k] = sum_ij light_w[d, i] view_w[d, j] angular[light[d, i] * n_view + view[d, j], k]``,
        and the texel weights (h, w, n); channel[k] of image d gains their product."""
        x, y, w, h = rect
        li, vi = np.asarray(mixes.light, np.int64), np.asarray(mixes.view, np.int64)
        rows = li[:, :, None] * n_view + vi[:, None, :]  # (D, ml, mv) light-major
        wts = np.asarray(mixes.light_w, np.float64)[:, :, None] * np.asarray(mixes.view_w, np.float64)[:, None, :]
        mixed = np.einsum("dij,dijn->dn", wts, self.angular[rows].astype(np.float64)).astype(np.float32)
        (oy, ox), (sh, sw) = self.origin, self.spatial.shape[:2]
        if oy <= y and y + h <= oy + sh and ox <= x and x + w <= ox + sw:  # inside: a view, no gather
            return mixed, self.spatial[y - oy : y - oy + h, x - ox : x - ox + w]
        return mixed, self._weights(np.arange(y, y + h)[:, None], np.arange(x, x + w)[None, :])

    def images(self, mixes: Mixes, rect: tuple[int, int, int, int], n_view: int) -> np.ndarray:
        """(D, h, w, 3) YUV: image d = sum_ij light_w[d, i] view_w[d, j] * base(light[d, i], view[d, j])."""
        mixed, weights = self.terms(mixes, rect, n_view)
        return np.moveaxis(self._channels(weights, mixed), 0, -1).transpose(2, 0, 1, 3)

    def top(self, n: int) -> Base | None:
        """The base of the first ``n`` components (:func:`fit_base` orders them by energy); None for 0."""
        if n <= 0:
            return None
        return Base(self.channel[:n], self.angular[:, :n], self.spatial[..., :n], self.origin, self.dtype)

    def save(self, path: str | Path) -> None:
        """Keep the base beside a run's checkpoint (a resumed run reuses it)."""
        np.savez(path, channel=self.channel, angular=self.angular, spatial=self.spatial, dtype=np.array(self.dtype))

    @classmethod
    def load(cls, path: str | Path) -> Base:
        with np.load(path) as z:
            return cls(z["channel"], z["angular"], z["spatial"], (0, 0), str(z["dtype"]))

    def blobs(self) -> list[tuple[str, np.ndarray]]:
        """The archive sections that hold the base."""
        return [(name, a.astype(self.dtype)) for name, a in zip(SECTIONS, (self.angular, self.spatial))]

    def header(self) -> dict:
        """The archive header's ``base`` entry: the channel of each component and where the texel weights begin."""
        return {"channels": [int(c) for c in self.channel], "origin": list(self.origin)}


def read_base(entry: dict | None, angular: np.ndarray | None, spatial: np.ndarray | None, where: str) -> Base | None:
    """The base an archive stores (its header entry and two sections), checked; None without one.

    >>> b = read_base({"channels": [0], "origin": [0, 0]}, np.ones((4, 1), "<f2"), np.ones((2, 2, 1), "<f2"), "a.sbtf")
    >>> b.n, b.dtype, b.nbytes
    (1, '<f2', 16)
    """
    from .errors import CorruptFileError

    if entry is None:
        return None
    try:
        channel = np.asarray(entry["channels"], np.int64).reshape(-1)
        origin = tuple(int(v) for v in entry["origin"])
    except (KeyError, TypeError, ValueError):
        raise CorruptFileError(f"{where}: malformed base entry {entry!r}") from None
    n = channel.size
    if (
        angular is None
        or spatial is None
        or len(origin) != 2
        or angular.ndim != 2
        or spatial.ndim != 3
        or angular.shape[1] != n
        or spatial.shape[2] != n
        or (n and (channel.min() < 0 or channel.max() > 2))
        or not (np.isfinite(angular).all() and np.isfinite(spatial).all())
    ):
        raise CorruptFileError(f"{where}: the base's sections do not hold its {n} components")
    return Base(channel, np.array(angular, np.float32), np.array(spatial, np.float32), origin, angular.dtype.str)  # type: ignore[arg-type]


def fit_base(store: BTFStore, components: int, seed: int = 0, batch: int = 4) -> Base | None:
    """The ``components`` largest components of the store's texel x angle matrices of Y, U and V
    (by energy, ties to the earlier channel), in two passes over the store: randomized subspace
    iteration with one power step and a Rayleigh-Ritz step (as :func:`sparsebtf.pca.subspace`,
    in float32 and ``batch`` patches at a time; the base need not be exact, the residual is
    whatever it leaves). The texel weights are the second pass's projections. float16 unless a
    texel's norm leaves its range (:data:`sparsebtf.pca.FLOAT16_RANGE`). None for ``components`` = 0.

    >>> with tiny_store() as st:
    ...     b = fit_base(st, 2)
    >>> b.channel.tolist(), b.angular.shape, b.spatial.shape, b.top(1).channel.tolist()
    ([0, 2], (16, 2), (6, 6, 2), [0])
    """
    from .pca import FLOAT16_RANGE

    if components <= 0:
        return None
    m, P = store.meta, store.patch
    A = m.n_light * m.n_view
    r = min(A, components + 10)
    rng = np.random.default_rng(seed)
    q = [np.linalg.qr(rng.standard_normal((A, r)))[0].astype(np.float32) for _ in range(3)]
    rgb_to_yuv = RGB_TO_YUV.astype(np.float32)
    proj = np.zeros((3, m.height, m.width, r), np.float32)
    top = 0.0
    for step in range(2):
        z = [np.zeros((A, r), np.float64) for _ in range(3)]
        for first, ref in store.iter_batches(batch):
            ids = np.arange(first, first + len(ref))
            ys = (ids // store.cols)[:, None, None] * P + np.arange(P)[None, :, None]
            xs = (ids % store.cols)[:, None, None] * P + np.arange(P)[None, None, :]
            keep = np.broadcast_to((ys < m.height) & (xs < m.width), (len(ids), P, P))  # no padding
            yuv = np.tensordot(rgb_to_yuv, ref, axes=([1], [1]))[:, keep]  # (3, t, L, V)
            yuv = yuv.reshape(3, -1, A)
            for c in range(3):
                y = yuv[c] @ q[c]
                if step == 0:
                    z[c] += yuv[c].T @ y
                else:
                    proj[c, np.broadcast_to(ys, keep.shape)[keep], np.broadcast_to(xs, keep.shape)[keep]] = y
                    top = max(top, float(np.sqrt(np.einsum("ta,ta->t", yuv[c], yuv[c]).max(initial=0.0))))
        if step == 0:
            q = [np.linalg.qr(zc)[0].astype(np.float32) for zc in z]
    chosen, energies, vecs = [], [], []
    for c in range(3):
        y = proj[c].reshape(-1, r).astype(np.float64)
        w, vec = np.linalg.eigh(y.T @ y)  # Rayleigh-Ritz: the energies and directions within span(q)
        energies.append(np.maximum(w[::-1], 0.0))
        vecs.append(vec[:, ::-1])
    ranked = sorted((-float(e), c, j) for c in range(3) for j, e in enumerate(energies[c][:components]))
    chosen = [(c, j) for _, c, j in ranked[:components]]  # largest first: top(n) is the n-component base
    lo, hi = FLOAT16_RANGE
    dtype = "<f2" if lo <= top <= hi else "<f4"
    channel = np.array([c for c, _ in chosen], np.int64)
    angular = np.stack([q[c].astype(np.float64) @ vecs[c][:, j] for c, j in chosen], 1)
    spatial = np.stack([proj[c].astype(np.float64) @ vecs[c][:, j] for c, j in chosen], -1)
    return Base(
        channel, angular.astype(dtype).astype(np.float32), spatial.astype(dtype).astype(np.float32), (0, 0), dtype
    )


class ResidualStore(BTFStore):
    """A working store with a base taken off: what the dictionaries are trained on and encode.
    Nothing is written; every read subtracts the base (in RGB) from the store's patches.

    >>> with tiny_store() as st:
    ...     b = fit_base(st, 3)
    ...     res = ResidualStore(st.path, b)
    ...     bool(np.abs(res.read_patches(0, 4)).max() < np.abs(st.read_patches(0, 4)).max())
    True
    """

    def __init__(self, path: str | Path, base: Base):
        super().__init__(path)
        self.base = base

    def read_patches(self, first: int, count: int) -> np.ndarray:
        blk = super().read_patches(first, count)
        m = self.meta
        yuv = self.base.patches(np.arange(first, first + count), self.patch, self.cols, m.n_light, m.n_view)
        rgb = np.tensordot(YUV_TO_RGB.astype(np.float32), yuv, axes=([1], [0]))  # (3, n, P, P, L, V)
        blk -= np.moveaxis(rgb, 0, 1)
        return blk

    def angular_image(self, light: int, view: int) -> np.ndarray:
        img = super().angular_image(light, view)
        m, one = self.meta, np.ones((1, 1))
        yuv = self.base.images(
            Mixes(np.array([[light]]), one, np.array([[view]]), one), (0, 0, m.width, m.height), m.n_view
        )
        return img - np.tensordot(yuv[0], YUV_TO_RGB.astype(np.float32), axes=([2], [1]))


def gathered(bases: list[Base], picks: list[tuple[int, int]], patch: int, cols: list[int]) -> Base:
    """One base over the sampled patches ``picks`` ((input, patch) pairs; input i's grid is
    ``cols[i]`` patches wide) laid side by side in one patch row, as the trial's store lays them
    out: every input's components, each weighted zero outside its own input's patches, so each
    patch gets its own input's base.

    >>> b = Base(np.array([0]), np.ones((4, 1), np.float32), np.arange(4.0, dtype=np.float32).reshape(2, 2, 1))
    >>> g = gathered([b, b], [(0, 3), (1, 1)], 1, [2, 2])
    >>> g.n, g.spatial[..., 0].tolist(), g.spatial[..., 1].tolist()
    (2, [[3.0, 0.0]], [[0.0, 1.0]])
    """
    ids = np.array([p for _, p in picks])
    owner = np.repeat([i for i, _ in picks], patch)  # the input of each texel column
    spatial = []
    for i, b in enumerate(bases):
        w = b._patch_weights(ids, patch, cols[i]).transpose(1, 0, 2, 3).reshape(patch, len(ids) * patch, -1)
        spatial.append(np.where((owner == i)[None, :, None], w, np.float32(0)))
    return Base(
        np.concatenate([b.channel for b in bases]),
        np.concatenate([b.angular for b in bases], axis=1),
        np.ascontiguousarray(np.concatenate(spatial, axis=2), dtype=np.float32),
        (0, 0),
        bases[0].dtype,
    )


def attach(path: str | Path, base: Base) -> Path:
    """An archive written without a base, with ``base`` added (its coefficients then code the
    residual of it): what the trial of auto settings measures a base candidate by.

    >>> from sparsebtf.archive import Archive
    >>> with tiny_store() as st:
    ...     b = fit_base(st, 1)
    >>> Archive(attach(tiny_archive(), b)).base.n
    1
    """
    from .archive import header_fields, read_sections, write_sections

    header, blobs = read_sections(path)
    return write_sections(path, dict(header_fields(header), base=base.header()), blobs + base.blobs())
