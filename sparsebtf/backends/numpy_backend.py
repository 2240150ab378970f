"""The numpy reference backend: mode products as large BLAS products, exact thresholding."""

from __future__ import annotations

import weakref
from collections.abc import Callable

import numpy as np

from ..ensemble import Ensemble
from .base import Encoded, ImageRequest, Mixes, PatchCoefficients, Selection, finished, mixed_tensors


def mode_products(
    x: np.ndarray,
    mats: tuple[np.ndarray, ...],
    transpose: bool,
    out: np.ndarray | None = None,
    work: tuple[np.ndarray, np.ndarray] | None = None,
) -> np.ndarray:
    """x (B, n1, n2, n3, n4) times the four matrices (transposed for projection) along modes 1..4.

    Each mode is one large GEMM per data point that contracts the last axis of the current
    layout and writes the new axis first (C = U^T M^T, a transposed operand BLAS reads in
    place): four such rotations, modes 4, 3, 2, 1, bring the layout back to (n1, n2, n3, n4).
    The obvious alternative, mode 3 as a batched product of 100 small 151 x 151 GEMMs, ran at
    half its speed in some processes on the development machine; these four calls did not.

    >>> eye = tuple(np.eye(n, dtype=np.float32) for n in (2, 2, 3, 3))
    >>> x = np.arange(36, dtype=np.float32).reshape(1, 2, 2, 3, 3)
    >>> bool(np.array_equal(mode_products(x, eye, transpose=True), x))
    True
    """
    b, n, dtype = x.shape[0], x[0].size, np.result_type(x, *mats)
    w1, w2 = (np.empty(n, dtype), np.empty(n, dtype)) if work is None else (w[:n] for w in work)
    res = np.empty(x.shape, dtype) if out is None else out
    steps = tuple(reversed(mats)) if transpose else tuple(m.T for m in reversed(mats))
    for i in range(b):
        _rotations(x[i], steps, (w1, w2, w1, res[i]))
    return res


def _rotations(src: np.ndarray, steps: tuple[np.ndarray, ...], dsts: tuple[np.ndarray, ...]) -> None:
    """Contract the last axis of ``src`` with each ``u`` in turn (C = u^T M^T, the new axis first)."""
    for u, dst in zip(steps, dsts):
        z = u.shape[0]
        np.matmul(u.T, src.reshape(-1, z).T, out=dst.reshape(u.shape[1], -1))
        src = dst


def threshold(
    s: np.ndarray, tau: int, eps_sum: float, rest: float = 0.0, index: np.ndarray | None = None
) -> tuple[int, float, np.ndarray, np.ndarray, np.ndarray]:
    """Smallest count c <= tau whose discarded energy is <= eps_sum, for one coefficient tensor.

    Returns (count, discarded energy, the (at most) tau non-zero candidate locations and their
    float32 values in descending magnitude, lower index first among equals, and the discarded
    energy for every count 0..tau - the error-vs-sparsity curve, free once the candidates are sorted). The discarded energy is always a direct
    float64 sum of the discarded squares, never total minus kept. A fast backend passes only the
    candidates it kept, with ``rest`` the energy of those it left out and ``index`` their locations.

    >>> count, tail, loc, val, curve = threshold(np.array([3.0, -4.0, 0.5, 0.0], np.float32), tau=3, eps_sum=0.3)
    >>> count, tail, loc.tolist(), val.tolist(), curve.tolist()
    (2, 0.25, [1, 0, 2], [-4.0, 3.0, 0.5], [25.25, 9.25, 0.25, 0.0])
    """
    flat = s.reshape(-1)
    n = flat.size
    if tau == 0:
        total = rest + _energy(flat)
        return 0, total, np.empty(0, np.int64), np.empty(0, np.float32), np.full(1, total)
    split = _split(flat, tau) if tau < n else None
    if split is not None:  # the tau largest among a few candidates, found in one pass
        cand, below, pool_sq = split
        total = rest + below + float(pool_sq.sum())
        rest += below + float(pool_sq[tau:].sum())  # the discarded squares, never total minus kept
        cand = cand[:tau]
    else:
        total = rest + _energy(flat)
        if tau >= n:
            cand = np.arange(n)
        else:
            cand = _largest(np.abs(flat), np.arange(n), tau)
            sq = np.square(flat, dtype=np.float64)
            sq[cand] = 0.0
            rest += float(sq.sum())
    mags = np.abs(flat[cand])
    nonzero = mags > 0  # exact zeros are never candidates (as on the device)
    cand, mags = cand[nonzero], mags[nonzero]
    where = cand if index is None else np.asarray(index, dtype=np.int64)[cand]
    order = np.lexsort((where, -mags))
    cand, where = cand[order], where[order]
    csq = flat[cand].astype(np.float64) ** 2
    # tails[c] = rest + sum(csq[c:]) for c = 0..tau: a suffix sum of the discarded part only.
    tails = rest + np.concatenate([np.cumsum(csq[::-1])[::-1], [0.0]])
    if total <= eps_sum:  # the whole tensor is within eps: nothing kept, the candidates still ranked
        return 0, total, where, flat[cand], np.full(cand.size + 1, total)
    ok = np.flatnonzero(tails <= eps_sum)
    count = int(ok[0]) if ok.size else cand.size
    return count, float(tails[count]), where, flat[cand], tails


CHUNK = 1 << 16  # elements per pass of the selection: its float64 squares stay in cache
STEP = 16  # the selection's cut is estimated from every STEP-th magnitude


def _energy(flat: np.ndarray) -> float:
    """Sum of squares in float64 (exact squares), a chunk at a time. Numpy's pairwise sums, not
    BLAS: a threaded ddot splits the sum by thread count, and the result must not depend on it
    (a Dask worker runs BLAS on one thread)."""
    return float(sum(np.square(flat[i : i + CHUNK], dtype=np.float64).sum() for i in range(0, flat.size, CHUNK)))


def _largest(mag: np.ndarray, pool: np.ndarray, tau: int) -> np.ndarray:
    """The tau largest of ``mag`` (the magnitudes at ascending positions ``pool``), ties at the
    cut taken in position order."""
    kth = np.partition(mag, mag.size - tau)[mag.size - tau]
    above = pool[mag > kth]
    return np.concatenate([above, pool[mag == kth][: tau - above.size]])


def _split(flat: np.ndarray, tau: int) -> tuple[np.ndarray, float, np.ndarray] | None:
    """One pass over a large tensor: a cut from a sample of the magnitudes leaves a few times tau
    candidates at or above it. Returns the candidates (the tau largest first, ties in position
    order), the float64 energy of everything below the cut and the candidates' squares; None
    where the tensor is small or the cut left fewer than tau (the caller's full path runs)."""
    n = flat.size
    if n < 64 * STEP or 4 * STEP * tau >= n:
        return None
    sample = np.abs(flat[::STEP])
    m = min(sample.size - 1, 4 * tau // STEP)  # aim at about 4 tau magnitudes at or above the cut
    cut = np.partition(sample, sample.size - 1 - m)[sample.size - 1 - m]
    below, found = 0.0, []
    for i in range(0, n, CHUNK):
        part = flat[i : i + CHUNK]
        hit = np.abs(part) >= cut
        sq = np.square(part, dtype=np.float64)
        sq[hit] = 0.0
        below += float(sq.sum())
        found.append(np.flatnonzero(hit) + i)
    pool = np.concatenate(found)
    if pool.size < tau:
        return None
    top = _largest(np.abs(flat[pool]), pool, tau)
    cand = np.concatenate([top, pool[np.isin(pool, top, invert=True)]])
    return cand, below, np.square(flat[cand], dtype=np.float64)


def sparsity_curves(curves: list[np.ndarray], tau: int) -> np.ndarray:
    """(B, tau + 1) discarded energy for every count; a curve that stopped early (its whole
    energy under eps, or fewer candidates) stays flat at its last value.

    >>> sparsity_curves([np.array([5.0, 1.0]), np.array([2.0, 1.0, 0.0])], tau=2)
    array([[5., 1., 1.],
           [2., 1., 0.]])
    """
    out = np.empty((len(curves), tau + 1))
    for i, c in enumerate(curves):
        out[i, : c.size] = c
        out[i, c.size :] = c[-1]
    return out


def _fibers(s: np.ndarray, loc: np.ndarray, j: int) -> np.ndarray:
    """(len(loc), n_j): the mode-j fibre of tensor s through each flat location."""
    idx = np.unravel_index(loc, s.shape)
    moved = np.moveaxis(s, j, -1)
    other = tuple(ix for m, ix in enumerate(idx) if m != j)
    return moved[other]


def _add_rows(dst: np.ndarray, rows: np.ndarray, x: np.ndarray) -> None:
    """``dst[rows[t]] += x[t]`` for every t, repeated rows adding up (what ``np.add.at`` does, a
    few times faster): the rows grouped, each group summed in t order, so the result does not
    depend on who runs it.

    >>> d = np.zeros((3, 2)); _add_rows(d, np.array([2, 0, 2]), np.ones((3, 2))); d.tolist()
    [[1.0, 1.0], [0.0, 0.0], [2.0, 2.0]]
    """
    order = np.argsort(rows, kind="stable")
    r = rows[order]
    starts = np.flatnonzero(np.r_[True, r[1:] != r[:-1]])
    dst[r[starts]] += np.add.reduceat(x[order], starts, axis=0)


class NumpyBackend:
    """The reference backend: every operation of the contract (:class:`.base.Backend`), exactly.

    >>> from sparsebtf.ensemble import random_orthonormal
    >>> be, ens = NumpyBackend(), random_orthonormal(np.random.default_rng(0), 2, (2, 2, 3, 3))
    >>> x = np.random.default_rng(1).standard_normal((4, 2, 2, 3, 3)).astype(np.float32)
    >>> enc = be.encode(x, ens, tau=36, eps=0.0)   # every coefficient kept: the orthonormal basis is exact
    >>> float(np.abs(be.reconstruct(enc.dictionary, enc.counts, enc.locations, enc.values, ens) - x).max()) < 1e-5
    True
    """

    name = "numpy"

    def __init__(self) -> None:
        self._flat: weakref.WeakKeyDictionary[PatchCoefficients, tuple] = weakref.WeakKeyDictionary()
        self._s: np.ndarray | None = None  # projection buffer, reused across calls

    def project(self, x: np.ndarray, ens: Ensemble) -> np.ndarray:
        """(B, K, ...) coefficients. Mode 4 runs for all K dictionaries at once, one GEMM with
        the K U4^T stacked (each point read once, a K times wider product: 23 % faster than K
        products on the development machine); modes 3, 2, 1 then run per dictionary in place.
        The buffer (and two one-point intermediates) is kept for the next call: fresh pages cost ~20 %."""
        x = np.ascontiguousarray(x, dtype=np.float32)
        k, (b, m), n4 = ens.k, (len(x), x[0].size), ens.dims[3]
        if self._s is None or self._s.size < (k * b + 2) * m:
            self._s = np.empty((k * b + 2) * m, np.float32)
        out = self._s[: k * b * m].reshape((b, k) + x.shape[1:])
        w1, w2 = self._s[k * b * m : (k * b + 1) * m], self._s[(k * b + 1) * m : (k * b + 2) * m]
        u4t = ens.factors[3].transpose(0, 2, 1).reshape(k * n4, n4).astype(np.float32)
        for i in range(b):
            np.matmul(u4t, x[i].reshape(-1, n4).T, out=out[i].reshape(k * n4, -1))
            for kk in range(k):
                _rotations(out[i, kk], tuple(f[kk] for f in reversed(ens.factors[:3])), (w1, w2, out[i, kk]))
        return out

    def select(self, s: np.ndarray, tau: int, eps: float) -> Selection:
        b, k = s.shape[:2]
        eps_sum = eps * int(np.prod(s.shape[2:]))
        out = Selection.empty(b, k, tau)
        for i in range(b):
            for j in range(k):
                c, t, loc, val, curve = threshold(s[i, j], tau, eps_sum)
                out.counts[i, j], out.tails[i, j] = c, t
                out.locations[i, j, : loc.size], out.values[i, j, : val.size] = loc, val
                out.curves[i, j] = sparsity_curves([curve], tau)[0]
        return out

    def select_mixed(
        self, s: np.ndarray, ens: Ensemble, mix: np.ndarray, spatial: tuple[int, int], tau: int, eps: float
    ) -> Selection:
        return self.select(mixed_tensors(self.project(s, ens), mix, spatial), tau, eps)

    def candidates(self, x: np.ndarray, ens: Ensemble, cap: int) -> Selection:
        return self.select(self.project(x, ens), cap, 0.0)

    def train_sums(
        self, x: np.ndarray, ens: Ensemble, tau: int, weights: Callable[[np.ndarray], np.ndarray]
    ) -> tuple[np.ndarray, list[list[np.ndarray]]]:
        s = self.project(x, ens)
        sel = self.select(s, tau, 0.0)
        w_all = weights(sel.tails)
        g = [[np.zeros((n, n)) for n in ens.dims] for _ in range(ens.k)]
        for k in range(ens.k):
            for i in np.flatnonzero(w_all[:, k] > 1e-12):
                loc, val = sel.locations[i, k], sel.values[i, k]  # zero-padded: adds nothing
                cols = np.unravel_index(loc, ens.dims)
                wv = (w_all[i, k] * val.astype(np.float64))[:, None]
                for j in range(4):
                    _add_rows(g[k][j].T, cols[j], wv * _fibers(s[i, k], loc, j))  # (tau, n_j) fibres
        return sel.tails, g

    def encode(self, x: np.ndarray, ens: Ensemble, tau: int, eps: float) -> Encoded:
        return self.select(self.project(x, ens), tau, eps).encoded()

    def reconstruct(
        self, dictionary: np.ndarray, counts: np.ndarray, locations: np.ndarray, values: np.ndarray, ens: Ensemble
    ) -> np.ndarray:
        b = len(counts)
        dims = ens.dims
        n = int(np.prod(dims))
        s = np.zeros((b, n), np.float32)
        rows = np.repeat(np.arange(b), counts)
        s[rows, locations] = values
        s = s.reshape((b,) + dims)
        out = np.empty_like(s)
        for k in np.unique(dictionary):
            sel = np.flatnonzero(dictionary == k)
            out[sel] = mode_products(s[sel], tuple(f[k] for f in ens.factors), transpose=False)
        return out

    def images(self, req: ImageRequest) -> np.ndarray:
        planes = [self._angular(pc, ens, req.mixes) for pc, ens in zip(req.channels, req.ensembles)]
        d, n, p1, p2 = planes[0].shape
        rows, (y, x, h, w) = n // req.cols, req.window
        block = np.stack(planes).reshape(len(planes), d, rows, req.cols, p1, p2).transpose(1, 2, 4, 3, 5, 0)
        block = block.reshape(d, rows * p1, req.cols * p2, len(planes))[:, y : y + h, x : x + w]
        if req.finish is not None:
            block = finished(block, req.finish)
        out = np.ascontiguousarray(np.tensordot(block, np.asarray(req.matrix, np.float32), axes=([3], [1])))
        if req.floor is not None:
            np.maximum(out, np.float32(req.floor), out=out)
        return out

    def _angular(self, pc: PatchCoefficients, ens: Ensemble, mixes: Mixes) -> np.ndarray:
        """(D, n, P1, P2): one channel's images of the patches, mixed in coefficient space."""
        u1, u2, u3, u4 = ens.factors
        n, (p1, p2, n3, n4) = len(pc.dictionary), ens.dims
        flat = self._flat.get(pc)
        if flat is None:  # per coefficient: flat offsets of row 0 of its U3 / U4 column, its output cell
            counts = np.diff(pc.starts)
            kz = np.repeat(pc.dictionary, counts)
            flat = (kz * n3 * n3 + pc.l3, kz * n4 * n4 + pc.l4, np.repeat(np.arange(n), counts) * (p1 * p2) + pc.cell)
            self._flat[pc] = flat
        base3, base4, cell = flat
        f3, f4 = u3.reshape(-1), u4.reshape(-1)
        out = np.empty((len(mixes.light), n, p1, p2), np.float32)
        for d in range(len(mixes.light)):
            a = sum(np.float32(w) * f3[base3 + int(i) * n3] for i, w in zip(mixes.light[d], mixes.light_w[d]) if w)
            b = sum(np.float32(w) * f4[base4 + int(j) * n4] for j, w in zip(mixes.view[d], mixes.view_w[d]) if w)
            core = (
                np.bincount(cell, weights=pc.values * a * b, minlength=n * p1 * p2)
                .reshape(n, p1, p2)
                .astype(np.float32)
            )
            out[d] = np.einsum("nia,nab,njb->nij", u1[pc.dictionary], core, u2[pc.dictionary], optimize=True)
        return out
