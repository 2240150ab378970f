"""Screening: Algorithm 2 run exactly on the few dictionaries a cheap estimate ranks best.

Algorithm 2 projects every data point on all K dictionaries and keeps the one that needs the
fewest coefficients; those K projections are nearly all of an encode's time. A patch's texels
are alike, so its P x (n3 n4) matrix (P texels, one row of angular values each) is close to a
rank-r matrix a S (a: P x r orthonormal, S: its r angular coordinates). The projection of that
approximation on dictionary k is (U1k x U2k)^T a times the projection of S on U3k, U4k: r angular
slices instead of P, so ranking all K dictionaries by it costs about r / P of one projection per
dictionary (plus thresholding the estimate). With ``screen = m`` each point is then projected
exactly on its m best-ranked dictionaries only, and Algorithm 2's rule picks among those; with
m >= K nothing is screened. The ranking and the choice use the same thresholding (tau, eps) and
the same order (fewest coefficients, then least discarded energy, then lowest index).

>>> from sparsebtf.backends import NumpyBackend
>>> from sparsebtf.ensemble import random_orthonormal
>>> rng = np.random.default_rng(0)
>>> ens = random_orthonormal(rng, 4, (3, 3, 5, 5))
>>> x = rng.standard_normal((2, 3, 3, 5, 5)).astype(np.float32)
>>> be = NumpyBackend()
>>> full = be.select(be.project(x, ens), 40, 1e-3)
>>> same = screened_selection(be, x, ens, 40, 1e-3, keep=4, rank=9)
>>> bool(np.array_equal(same.counts, full.counts))
True
"""

from __future__ import annotations

import numpy as np

from .backends.base import Backend, Selection
from .ensemble import Ensemble


def spatial_basis(x: np.ndarray, rank: int) -> tuple[np.ndarray, np.ndarray]:
    """Per point the ``rank`` leading left singular vectors a (B, P, r) of its P x (n3 n4)
    matrix and the angular coordinates a^T X (B, r, n3, n4), P = n1 n2 (r at most P).

    >>> x = np.ones((1, 2, 2, 3, 3), np.float32)
    >>> a, s = spatial_basis(x, 1)
    >>> a.shape, s.shape, round(float(np.abs(s).max()), 4)
    ((1, 4, 1), (1, 1, 3, 3), 2.0)
    """
    b, n1, n2, n3, n4 = x.shape
    r = min(rank, n1 * n2)
    m = x.reshape(b, n1 * n2, n3 * n4)
    _, v = np.linalg.eigh(np.matmul(m, m.transpose(0, 2, 1)).astype(np.float64))  # ascending
    a = np.ascontiguousarray(v[:, :, ::-1][:, :, :r], dtype=np.float32)
    return a, np.matmul(a.transpose(0, 2, 1), m).reshape(b, r, n3, n4)


_DERIVED: dict[tuple, tuple[Ensemble, object]] = {}


def _derived(ens: Ensemble, tag: tuple, build):
    """Ensembles derived from ``ens``, built once: a backend keeps its device copies by ensemble."""
    key = (id(ens), *tag)
    have = _DERIVED.get(key)
    if have is None or have[0] is not ens:
        if len(_DERIVED) >= 16:
            _DERIVED.pop(next(iter(_DERIVED)))
        have = _DERIVED[key] = (ens, build())
    return have[1]


def _angular_ensemble(ens: Ensemble, rank: int) -> Ensemble:
    """``ens`` with its spatial factors replaced by identities on a 1 x r grid: projecting the r
    angular coordinates on it applies each dictionary's U3 and U4 only."""
    k = ens.k

    def build() -> Ensemble:
        return Ensemble((np.ones((k, 1, 1)), np.broadcast_to(np.eye(rank), (k, rank, rank)), *ens.factors[2:]))

    return _derived(ens, ("angular", rank), build)


def _singles(ens: Ensemble) -> list[Ensemble]:
    """Each dictionary of ``ens`` as an ensemble of one."""
    return _derived(ens, ("singles",), lambda: [ens.select([k]) for k in range(ens.k)])


def estimate(backend: Backend, x: np.ndarray, ens: Ensemble, tau: int, eps: float, rank: int) -> Selection:
    """The thresholding of every point's rank-``rank`` approximation on every dictionary (the
    ranking's input): as ``backend.select(backend.project(x_r, ens), tau, eps)`` for the
    approximation x_r, at r / P of the projection's cost.

    >>> from sparsebtf.backends import NumpyBackend
    >>> from sparsebtf.ensemble import random_orthonormal
    >>> ens = random_orthonormal(np.random.default_rng(0), 3, (2, 2, 4, 4))
    >>> x = np.ones((1, 2, 2, 4, 4), np.float32)   # rank 1: the estimate is exact
    >>> est, full = estimate(NumpyBackend(), x, ens, 64, 0.0, 1), NumpyBackend().project(x, ens)
    >>> bool(np.allclose(est.tails[0, 0], (full[0, 0] ** 2).sum() - (est.values[0, 0] ** 2).sum(), atol=1e-4))
    True
    """
    b, n1, n2, n3, n4 = x.shape
    a, s = spatial_basis(x, rank)
    r = a.shape[2]
    u1, u2 = ens.factors[0], ens.factors[1]
    mix = np.einsum("kil,kjm,bijr->bklmr", u1, u2, a.reshape(b, n1, n2, r)).reshape(b, ens.k, n1 * n2, r)
    return backend.select_mixed(s.reshape(b, 1, r, n3, n4), _angular_ensemble(ens, r), mix, (n1, n2), tau, eps)


def ranking(sel: Selection) -> np.ndarray:
    """(B, K) dictionary indices per point, best first: fewest coefficients, then least discarded
    energy, then lowest index (Algorithm 2's membership rule as an order).

    >>> from sparsebtf.backends.base import Selection
    >>> sel = Selection.empty(1, 3, 2)
    >>> sel.counts[:], sel.tails[:] = [[2, 1, 1]], [[0.0, 0.5, 0.2]]
    >>> ranking(sel).tolist()
    [[2, 1, 0]]
    """
    b, k = sel.counts.shape
    idx = np.broadcast_to(np.arange(k), (b, k))
    return np.stack([np.lexsort((idx[i], sel.tails[i], sel.counts[i])) for i in range(b)])


def screened_selection(
    backend: Backend, x: np.ndarray, ens: Ensemble, tau: int, eps: float, keep: int, rank: int, cap: int | None = None
) -> Selection:
    """``backend.select(backend.project(x, ens), tau, eps)`` on each point's ``keep`` best-ranked
    dictionaries at (tau, eps) (:func:`estimate`, :func:`ranking`), or ``backend.candidates(x,
    ens, cap)`` there when ``cap`` is given (the global allocation); the others get a count past
    the cap and infinite energies, so no rule picks them. ``keep >= K`` screens nothing.

    >>> from sparsebtf.backends import NumpyBackend
    >>> from sparsebtf.ensemble import random_orthonormal
    >>> ens = random_orthonormal(np.random.default_rng(0), 3, (2, 2, 4, 4))
    >>> sel = screened_selection(NumpyBackend(), np.ones((1, 2, 2, 4, 4), np.float32), ens, 8, 0.0, 1, 1)
    >>> int((sel.counts[0] == 9).sum())   # two dictionaries screened out, marked past tau
    2
    """
    if keep >= ens.k:
        return backend.candidates(x, ens, cap) if cap else backend.select(backend.project(x, ens), tau, eps)
    top = ranking(estimate(backend, x, ens, tau, eps, rank))[:, :keep]
    b, width = len(x), cap or tau
    out = Selection(
        np.full((b, ens.k), width + 1, np.int64),
        np.full((b, ens.k), np.inf),
        np.full((b, ens.k, width + 1), np.inf),
        np.zeros((b, ens.k, width), np.int64),
        np.zeros((b, ens.k, width), np.float32),
    )
    for k, one in enumerate(_singles(ens)):
        rows = np.flatnonzero((top == k).any(axis=1))
        if len(rows):
            xs = np.ascontiguousarray(x[rows])
            part = backend.candidates(xs, one, cap) if cap else backend.select(backend.project(xs, one), tau, eps)
            for name in ("counts", "tails", "curves", "locations", "values"):
                getattr(out, name)[rows, k] = getattr(part, name)[:, 0]
    return out
