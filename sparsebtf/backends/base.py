"""The backend contract: the few hot operations of Algorithms 1 and 2, nothing else.

numpy (:mod:`.numpy_backend`) is complete and defines the results; OpenCL is the fast path and may
decline a case by raising :class:`Declined`, in which case the caller runs numpy and says so.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, fields
from typing import Protocol

import numpy as np

from ..ensemble import Ensemble


class Declined(Exception):
    """A fast backend cannot handle this call (shape, device limit); numpy takes it."""


@dataclass
class Encoded:
    """Algorithm 2's result for a batch of B data points of one channel.

    ``dictionary`` (B,) chosen index; ``counts`` (B,) kept coefficients; ``tail`` (B,) discarded
    energy (sum of squares, float64) of the chosen dictionary; ``locations`` (sum counts,) flat
    C-order indices into the data point and ``values`` (sum counts,) float32, patch after patch,
    each patch's coefficients in descending magnitude (ties: lower index first);
    ``all_counts``/``all_tails`` (B, K) per dictionary; ``curve`` (B, tau + 1) the chosen
    dictionary's discarded energy for every count 0..tau (the error-vs-sparsity curve).
    """

    dictionary: np.ndarray
    counts: np.ndarray
    tail: np.ndarray
    locations: np.ndarray
    values: np.ndarray
    all_counts: np.ndarray
    all_tails: np.ndarray
    curve: np.ndarray

    @classmethod
    def concat(cls, parts: list[Encoded]) -> Encoded:
        """The result of consecutive sub-batches as one batch.

        >>> sel = Selection.empty(2, 1, 1)
        >>> Encoded.concat([sel.encoded(), sel.encoded()]).counts.tolist()
        [0, 0, 0, 0]
        """
        return cls(*(np.concatenate([getattr(p, f.name) for p in parts]) for f in fields(cls)))


@dataclass
class Selection:
    """Thresholding of B x K coefficient tensors (Algorithm 2's inner step), per tensor: ``counts``
    (B, K) the smallest count within eps (at most tau), ``tails`` (B, K) its discarded energy
    (float64), ``curves`` (B, K, tau + 1) the discarded energy for every count, and ``locations``
    / ``values`` (B, K, tau) its tau largest coefficients in descending magnitude (ties: lower index
    first), zero-padded where a tensor has fewer non-zero coefficients.

    Algorithm 1 reads the kept coefficients of every dictionary; Algorithm 2 keeps one per point
    (:meth:`encoded`).

    >>> sel = Selection.empty(1, 2, 3)
    >>> sel.counts[:] = [[2, 1]]
    >>> sel.encoded().dictionary.tolist()   # fewest coefficients wins
    [1]
    """

    counts: np.ndarray
    tails: np.ndarray
    curves: np.ndarray
    locations: np.ndarray
    values: np.ndarray

    @classmethod
    def empty(cls, b: int, k: int, tau: int) -> Selection:
        return cls(
            np.zeros((b, k), np.int64),
            np.zeros((b, k)),
            np.zeros((b, k, tau + 1)),
            np.zeros((b, k, tau), np.int64),
            np.zeros((b, k, tau), np.float32),
        )

    def choice_at(self, tau: int, eps_sum: float) -> np.ndarray:
        """Algorithm 2's dictionary per point as if thresholded at ``tau`` and ``eps_sum`` (the
        curves hold every count up to this selection's own tau, which may be larger).

        >>> sel = Selection.empty(1, 2, 4)
        >>> sel.curves[:] = [[[9.0, 5.0, 2.0, 1.0, 0.0], [9.0, 4.0, 3.0, 0.5, 0.0]]]
        >>> sel.choice_at(2, 2.5).tolist(), sel.choice_at(3, 0.7).tolist()
        ([0], [1])
        """
        c = self.curves[:, :, : tau + 1]
        ok = c <= eps_sum
        counts = np.where(ok.any(axis=2), ok.argmax(axis=2), tau)
        tails = np.take_along_axis(c, counts[:, :, None], axis=2)[:, :, 0]
        return choose_dictionary(counts, tails, tau)

    def encoded(self) -> Encoded:
        """The membership rule applied: per point the chosen dictionary's coefficients, compacted."""
        b, _, tau = self.locations.shape
        choice = choose_dictionary(self.counts, self.tails, tau)
        rows = np.arange(b)
        chosen = self.counts[rows, choice]
        keep = np.arange(tau)[None, :] < chosen[:, None]
        return Encoded(
            dictionary=choice,
            counts=chosen,
            tail=self.tails[rows, choice],
            locations=self.locations[rows, choice][keep].astype(np.int64),
            values=self.values[rows, choice][keep].astype(np.float32),
            all_counts=self.counts,
            all_tails=self.tails,
            curve=self.curves[rows, choice],
        )


@dataclass(eq=False)
class PatchCoefficients:
    """One channel's coefficients of n patches as decoding wants them, built once per patch set
    and reused for every image: per patch its dictionary and the run [start, start + count) of its
    coefficients; per coefficient the spatial cell l1 * P2 + l2, the angular indices and the value."""

    dictionary: np.ndarray
    starts: np.ndarray
    cell: np.ndarray
    l3: np.ndarray
    l4: np.ndarray
    values: np.ndarray


@dataclass
class Mixes:
    """D angular images as weighted light and view rows: image d mixes U3 rows ``light[d]`` with
    weights ``light_w[d]`` and U4 rows ``view[d]`` with ``view_w[d]`` ((D, m) arrays, weight 0 pads)."""

    light: np.ndarray
    light_w: np.ndarray
    view: np.ndarray
    view_w: np.ndarray


@dataclass
class Finish:
    """The decoded channels' last steps before ``matrix``, run where the images are: the border
    filter (:mod:`sparsebtf.deblock`, ``weights`` (2, C, depth) or None) at the window's border
    rows and columns ``borders`` (local positions), then the ``crop`` (y, x, h, w) of the window,
    then a shared angular base (:mod:`sparsebtf.angular_base`) unless ``channel`` is None:
    channel ``channel[k]`` of image d gains ``spatial[y, x, k] * angular[d, k]`` (``spatial``
    (h, w, n), ``angular`` (D, n))."""

    crop: tuple[int, int, int, int]
    weights: np.ndarray | None
    borders: tuple[np.ndarray, np.ndarray]
    channel: np.ndarray | None = None
    angular: np.ndarray | None = None
    spatial: np.ndarray | None = None


def finished(block: np.ndarray, f: Finish) -> np.ndarray:
    """The numpy reference of :class:`Finish` on ``block`` (D, H, W, C): (D, h, w, C).

    >>> block = np.zeros((1, 2, 2, 3), np.float32)
    >>> f = Finish((0, 1, 2, 1), None, (np.empty(0), np.empty(0)), np.array([2]), np.ones((1, 1)), np.full((2, 1, 1), 3.0))
    >>> finished(block, f)[0, :, 0].tolist()
    [[0.0, 0.0, 3.0], [0.0, 0.0, 3.0]]
    """
    from ..deblock import apply

    if f.weights is not None:
        block = np.moveaxis(apply(np.moveaxis(block, 0, 3), f.weights, f.borders), 3, 0)
    y, x, h, w = f.crop
    out = np.array(block[:, y : y + h, x : x + w], np.float32)
    for c in range(out.shape[3] if f.channel is not None else 0):
        sel = np.flatnonzero(f.channel == c)
        if sel.size:
            out[..., c] += np.einsum("hwn,dn->dhw", f.spatial[..., sel], f.angular[:, sel]).astype(np.float32)
    return out


@dataclass(eq=False)
class ImageRequest:
    """What a decoder asks a backend for: D angular images (``mixes``) of a rows x cols block of
    patches, every channel (``channels[c]`` holds the block's patches in row-major order, decoded
    with ``ensembles[c]``), cut to ``window`` = (y, x, h, w) in the block's texels, each texel's
    channel vector multiplied by ``matrix`` (C_out, C) (YUV -> RGB, or the identity) and clamped
    below at ``floor`` unless it is None; with ``finish``, filtered, cropped and given the base
    first (:class:`Finish`). One call for everything, so a backend can convert and lay out the
    images where it computed them."""

    channels: tuple[PatchCoefficients, ...]
    ensembles: tuple[Ensemble, ...]
    mixes: Mixes
    cols: int
    window: tuple[int, int, int, int]
    matrix: np.ndarray
    floor: float | None = None
    finish: Finish | None = None


class Backend(Protocol):
    name: str

    def project(self, x: np.ndarray, ens: Ensemble) -> np.ndarray:
        """S[b, k] = X[b] x1 U1k^T x2 U2k^T x3 U3k^T x4 U4k^T; x (B, n1..n4) -> (B, K, n1..n4),
        possibly a view of a buffer the backend reuses: valid until its next call."""
        ...

    def select(self, s: np.ndarray, tau: int, eps: float) -> Selection:
        """Threshold every (b, k) tensor of a projection ``s`` (B, K, n1..n4) at tau and eps."""
        ...

    def select_mixed(
        self, s: np.ndarray, ens: Ensemble, mix: np.ndarray, spatial: tuple[int, int], tau: int, eps: float
    ) -> Selection:
        """The screening's estimate (:mod:`sparsebtf.screen`): ``select`` of the tensors
        ``mixed_tensors(project(s, ens), mix, spatial)``, r angular slices s (B, 1, r, n3, n4)
        projected and then mixed into P = n1 n2 spatial rows by mix (B, K, P, r)."""
        ...

    def candidates(self, x: np.ndarray, ens: Ensemble, cap: int) -> Selection:
        """``select(project(x, ens), cap, 0.0)``, the projections kept where they were computed:
        up to ``cap`` candidates per (point, dictionary) for the global allocation."""
        ...

    def train_sums(
        self, x: np.ndarray, ens: Ensemble, tau: int, weights: Callable[[np.ndarray], np.ndarray]
    ) -> tuple[np.ndarray, list[list[np.ndarray]]]:
        """Algorithm 1's share of a batch: the tails (B, K) of ``select(project(x), tau, 0)`` and,
        with ``w = weights(tails)`` (B, K), per dictionary k and mode j the float64 sum
        G_j = sum_i w[i, k] S_[j] S~_[j]^T, S~ the kept coefficients: each adds its value times
        the mode-j fibre of S through it to the column of its mode-j index (points with
        w <= 1e-12 skipped)."""
        ...

    def encode(self, x: np.ndarray, ens: Ensemble, tau: int, eps: float) -> Encoded:
        """Algorithm 2 for a batch: project, select, choose, compact (``select(project(x)).encoded()``)."""
        ...

    def reconstruct(
        self, dictionary: np.ndarray, counts: np.ndarray, locations: np.ndarray, values: np.ndarray, ens: Ensemble
    ) -> np.ndarray:
        """Dense data points (B, n1..n4) from sparse coefficients (the inverse mode products)."""
        ...

    def images(self, req: ImageRequest) -> np.ndarray:
        """(D, h, w, C_out) float32: the angular images of :class:`ImageRequest`."""
        ...


#: energies within this relative distance of the lowest count as equal in the membership rule
MEMBERSHIP_RTOL = 1e-6


def choose_dictionary(counts: np.ndarray, tails: np.ndarray, tau: int, rtol: float = MEMBERSHIP_RTOL) -> np.ndarray:
    """The membership rule of Algorithm 2, shared by every backend so the choice is identical.

    Fewest coefficients wins; among equal counts (and when every dictionary hits tau) the lowest
    discarded energy wins, energies within ``rtol`` of each other counting as equal so that
    float32 summation order cannot flip a choice; remaining ties go to the lowest index.

    >>> choose_dictionary(np.array([[5, 3, 3]]), np.array([[0.1, 0.2, 0.1]]), tau=10)
    array([2])
    """
    counts = np.asarray(counts)
    tails = np.asarray(tails, dtype=np.float64)
    best_count = counts.min(axis=1, keepdims=True)
    cand = counts == best_count
    t = np.where(cand, tails, np.inf)
    tmin = t.min(axis=1, keepdims=True)
    near = cand & (t <= tmin + rtol * np.abs(tmin))
    return np.argmax(near, axis=1).astype(np.int64)


def mixed_tensors(t: np.ndarray, mix: np.ndarray, spatial: tuple[int, int]) -> np.ndarray:
    """(B, K, n1, n2, n3, n4): tensor [b, k] as mix[b, k] (P x r, P = n1 n2) times its r angular
    slices t[b, k, 0] (r x n3 x n4), a projection of (B, 1, r, n3, n4) slices.

    >>> t = np.ones((1, 1, 1, 2, 1, 3), np.float32)
    >>> mixed_tensors(t, np.array([[[[1.0, 2.0]] * 4]]), (2, 2))[0, 0, 1, 1].tolist()
    [[3.0, 3.0, 3.0]]
    """
    b, k, _, r, n3, n4 = t.shape
    return np.matmul(mix.astype(np.float32), t.reshape(b, k, r, n3 * n4)).reshape(b, k, *spatial, n3, n4)


def mixed_rows(u: np.ndarray, idx: np.ndarray, w: np.ndarray, width: int) -> np.ndarray:
    """(K, n, width) float32: ``[k, l, d] = sum_i w[d, i] u[k, idx[d, i], l]``, the rows of one
    angular factor mixed for each of D images (:class:`Mixes`), zero past D. A decoder reads
    one such small table per coefficient instead of gathering m rows of the factor.

    >>> u = np.arange(8.0).reshape(1, 2, 4)
    >>> mixed_rows(u, np.array([[0, 1]]), np.array([[0.5, 0.5]]), 2)[0].tolist()
    [[2.0, 0.0], [3.0, 0.0], [4.0, 0.0], [5.0, 0.0]]
    """
    idx, w = np.asarray(idx), np.asarray(w, np.float32)
    out = np.zeros((u.shape[0], u.shape[2], width), np.float32)
    out[:, :, : len(idx)] = np.einsum("kdil,di->kld", np.asarray(u, np.float32)[:, idx], w)
    return out
