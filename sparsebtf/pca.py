"""The PCA codec: per RGB channel a truncated SVD of the texel x (light, view) matrix, written as
a UBO2014 DFMF ``.btf`` (the format Bonn's measured materials ship in, read by btflib and
btf-extractor).

Why it is here: it is the baseline sigma is measured against, and on materials unlike the
ensemble's training set, or at texture sizes where an archive's dictionaries outweigh its
coefficients, it is the better codec per byte. ``--codec pca`` ships it; ``--codec auto`` keeps
whichever of the two measures the lower error (:mod:`sparsebtf.pipeline`).

The right singular vectors come from seeded randomized subspace iteration with a Rayleigh-Ritz
step (Halko, Martinsson and Tropp 2011), streamed patch by patch: memory is bounded by a patch
and by A x rank, never by the BTF. Components are shared out between channels by energy per
stored byte (all components of a channel cost the same, so this is the optimal split), and the
predicted error is the sum of the discarded tail - the energy outside the subspace, measured
directly, plus the discarded components' energies - never total minus kept.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .compress import _valid_mask
from .errors import ParameterError
from .store import BTFStore

#: float16 factors when every coefficient's bound (a texel row's norm) lies in this range, else float32.
FLOAT16_RANGE = (2.0**-6, 6.0e4)
#: Target-MSE mode: re-measure and add components at most this often (float16 rounding).
CALIBRATION_STEPS = 3


def texel_rows(store: BTFStore, valid: np.ndarray, batch: int = 1) -> Iterator[tuple[np.ndarray, np.ndarray]]:
    """Stream the texel x angle matrix: (texel index y * W + x, (3, t, A) float64 RGB rows) of
    the real texels, ``batch`` patches at a time; A runs over (light, view), light-major.
    Channel-first, so every product reads contiguous rows; one buffer serves every batch, so a
    yielded array is valid until the next. One patch (the default) keeps every temporary of the
    products below the allocator's mapping threshold: fresh pages cost more than the products.

    >>> with tiny_store() as st:
    ...     idx, rows = next(texel_rows(st, _valid_mask(st), 4))
    >>> idx.shape, rows.shape
    ((36,), (3, 36, 16))
    """
    m, P = store.meta, store.patch
    A = m.n_light * m.n_view
    iy, ix = np.meshgrid(np.arange(P), np.arange(P), indexing="ij")
    buf = np.empty((3, min(batch, store.n_patches) * P * P, A))
    for first, ref in store.iter_batches(batch):
        ids = np.arange(first, first + len(ref))
        keep = valid[first : first + len(ref)].astype(bool)  # (n, P, P)
        y = (ids // store.cols)[:, None, None] * P + iy
        x = (ids % store.cols)[:, None, None] * P + ix
        t = int(keep.sum())
        rows = buf[:, :t]
        for c in range(3):
            rows[c] = ref[:, c][keep].reshape(t, A)
        yield (y * m.width + x)[keep], rows


@dataclass
class Subspace:
    """Per channel: orthonormal Ritz vectors (A, r) in descending energy, the energy of each
    (the squared singular value estimates), the energy outside their span, and the largest
    texel row norm (a bound on every coefficient)."""

    basis: list[np.ndarray]
    energy: list[np.ndarray]
    outside: np.ndarray
    max_norm: np.ndarray

    def tail(self, counts: tuple[int, ...]) -> float:
        """Squared error of keeping the first ``counts[c]`` components of each channel.

        >>> with tiny_store() as st:
        ...     sub = subspace(st, 2)
        >>> sub.tail((0, 0, 0)) >= sub.tail((1, 1, 1)) >= sub.tail((12, 12, 12)) >= 0
        True
        """
        return float(sum(self.outside[c] + self.energy[c][k:].sum() for c, k in enumerate(counts)))


def subspace(
    store: BTFStore,
    rank: int,
    power_iterations: int = 3,
    seed: int = 0,
    transform: np.ndarray | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> Subspace:
    """The top-``rank`` right singular subspace of each channel (RGB, or ``transform`` @ RGB), by
    randomized subspace iteration; it reads the store ``power_iterations + 1`` times and is exact
    whenever the subspace is at least as wide as the matrix's rank.

    >>> with tiny_store() as st:
    ...     sub = subspace(st, 2)
    >>> sub.basis[0].shape, bool(np.all(np.diff(sub.energy[0]) <= 0))
    ((16, 12), True)
    """
    m = store.meta
    valid = _valid_mask(store)
    T, A = int(valid.sum()), m.n_light * m.n_view
    r = min(A, T, rank + max(10, rank // 2))
    rng = np.random.default_rng(seed)
    q = [np.linalg.qr(rng.standard_normal((A, r)))[0] for _ in range(3)]
    outside, max_norm = np.zeros(3), np.zeros(3)
    for it in range(power_iterations + 1):
        last = it == power_iterations
        z = [np.zeros((A, r)) for _ in range(3)]
        gram = [np.zeros((r, r)) for _ in range(3)]
        for _, rows in texel_rows(store, valid):
            x = rows if transform is None else np.tensordot(transform, rows, axes=([1], [0]))
            for c in range(3):
                xc = x[c]
                y = xc @ q[c]
                gram[c] += y.T @ y
                if last:  # the residual outside span(q), summed directly: the exact tail beyond r
                    outside[c] += float(((xc - y @ q[c].T) ** 2).sum())
                    max_norm[c] = max(max_norm[c], float(np.sqrt((xc * xc).sum(1)).max(initial=0.0)))
                else:
                    z[c] += xc.T @ y
        if not last:
            q = [np.linalg.qr(zc)[0] for zc in z]
        if progress:
            progress(it + 1, power_iterations + 1)
    basis, energy = [], []
    for c in range(3):
        w, vec = np.linalg.eigh(gram[c])  # Rayleigh-Ritz: X^T X restricted to span(q)
        basis.append(q[c] @ vec[:, ::-1])
        energy.append(np.maximum(w[::-1], 0.0))
    return Subspace(basis, energy, outside, max_norm)


def scalar_sizes(sub: Subspace) -> tuple[int, int, int]:
    """Bytes per stored factor value of each channel: float16 as UBO2014 when it holds every
    coefficient (:data:`FLOAT16_RANGE`), else float32 (HDR peaks, very dark materials).

    >>> with tiny_store() as st:
    ...     scalar_sizes(subspace(st, 2))
    (2, 2, 2)
    """
    lo, hi = FLOAT16_RANGE
    return tuple(2 if lo <= n <= hi else 4 for n in sub.max_norm)  # type: ignore[return-value]


def choose_counts(
    sub: Subspace, cost: tuple[int, int, int], budget_bytes: int | None = None, target_sq: float | None = None
) -> tuple[int, int, int]:
    """Components per channel by the largest energy per byte: within ``budget_bytes`` (``cost``
    bytes per component of each channel), or the fewest whose squared error meets ``target_sq``;
    at least one per channel (a DFMF channel has at least one).

    >>> with tiny_store() as st:
    ...     sub = subspace(st, 4)
    >>> per = (2 * 52,) * 3
    >>> choose_counts(sub, per, budget_bytes=5 * 2 * 52)
    (3, 1, 1)
    """
    order = sorted(
        ((float(e) / cost[c], c) for c in range(3) for e in sub.energy[c][1:] if e > 0), key=lambda t: (-t[0], t[1])
    )
    counts, spent = [1, 1, 1], sum(cost)
    for _, c in order:
        if target_sq is not None and sub.tail(tuple(counts)) <= target_sq:
            break
        if budget_bytes is not None and spent + cost[c] > budget_bytes:
            continue
        counts[c] += 1
        spent += cost[c]
    return tuple(counts)  # type: ignore[return-value]


@dataclass
class PCAResult:
    """What :func:`compress_pca` wrote: components and scalar bytes per RGB channel, the factor
    bytes (the file's payload; its header holds the direction lists), the predicted and the
    measured MSE (of the clamped, decoded file), and whether a target was met."""

    counts: tuple[int, int, int]
    scalar: tuple[int, int, int]
    factor_bytes: int
    predicted_mse: float
    measured_mse: float
    target_met: bool | None
    seconds: float

    def summary(self) -> dict:
        """The figures a report and a job's record keep.

        >>> PCAResult((2, 1, 1), (2, 2, 2), 400, 1e-3, 1e-3, None, 0.5).summary()["components"]
        {'R': 2, 'G': 1, 'B': 1}
        """
        return {
            "codec": "pca",
            "components": {c: int(k) for c, k in zip("RGB", self.counts)},
            "scalar_bytes": {c: int(s) for c, s in zip("RGB", self.scalar)},
            "factor_bytes": self.factor_bytes,
            "predicted_mse": self.predicted_mse,
            "measured_mse": self.measured_mse,
            "target_met": self.target_met,
            "seconds": self.seconds,
        }


def smallest_budget(store: BTFStore) -> int:
    """Factor bytes of the smallest file the PCA codec writes: one float16 component per channel.

    >>> with tiny_store() as st:   # 36 texels, 16 directions
    ...     smallest_budget(st)
    318
    """
    m = store.meta
    return 3 * 2 * (m.height * m.width + m.n_light * m.n_view + 1)


def compress_pca(
    store: BTFStore,
    out: str | Path,
    budget_bytes: int | None = None,
    target_mse: float | None = None,
    seed: int = 0,
    progress: Callable[[int, int], None] | None = None,
) -> PCAResult:
    """Store -> DFMF ``.btf``: the truncated SVD within ``budget_bytes`` of factors, or the
    smallest one whose measured linear-RGB MSE meets ``target_mse`` (one of the two).

    >>> with tiny_store() as st:
    ...     res = compress_pca(st, tmp / "p.btf", budget_bytes=3 * 2 * (36 + 16 + 1))   # 3 components
    >>> res.counts, res.factor_bytes, res.measured_mse <= 1.01 * res.predicted_mse
    ((1, 1, 1), 318, True)
    """
    from .decode import FactorDecoder
    from .metrics import linear_mse

    if (budget_bytes is None) == (target_mse is None):
        raise ValueError("give one of budget_bytes and target_mse")
    t0 = time.perf_counter()
    m = store.meta
    T, A = m.height * m.width, m.n_light * m.n_view
    samples = T * A * 3
    full = min(T, A)
    step = (lambda a, b: progress(a, b + 2)) if progress else None
    if budget_bytes is not None:
        rank = min(full, budget_bytes // (2 * (T + A + 1)))
        if budget_bytes < smallest_budget(store):
            raise ParameterError(
                f"budget = {budget_bytes} bytes: the PCA codec needs one component per RGB channel, "
                f"{2 * (T + A + 1)} bytes each for this BTF"
            )
        sub = subspace(store, rank, seed=seed, progress=step)
    else:
        rank = min(full, 8)
        while True:  # widen until the whole subspace meets the target (or spans the matrix)
            sub = subspace(store, rank, seed=seed, progress=step)
            if sub.tail((sub.basis[0].shape[1],) * 3) <= target_mse * samples or sub.basis[0].shape[1] >= full:
                break
            rank = min(full, 4 * rank)
    scalar = scalar_sizes(sub)
    cost = tuple(s * (T + A + 1) for s in scalar)
    target = None if target_mse is None else target_mse * samples
    for attempt in range(CALIBRATION_STEPS + 1):
        counts = choose_counts(sub, cost, budget_bytes, target)  # type: ignore[arg-type]
        _write(store, out, sub, counts, scalar)
        measured = linear_mse(FactorDecoder(out), store)
        if target_mse is None or measured <= target_mse or attempt == CALIBRATION_STEPS:
            break
        target *= target_mse / measured  # float16 rounding: ask the prediction for a little more
    if progress:
        progress(1, 1)
    return PCAResult(
        counts,
        scalar,
        int(sum(k * cst for k, cst in zip(counts, cost))),
        sub.tail(counts) / samples,
        measured,
        None if target_mse is None else measured <= target_mse,
        time.perf_counter() - t0,
    )


def _write(store: BTFStore, out: str | Path, sub: Subspace, counts: tuple[int, ...], scalar: tuple[int, ...]) -> None:
    """Project every texel on the kept (stored-precision) components and write the DFMF file."""
    from .formats.dfmf import SCALAR, write_factors

    m = store.meta
    L, V = m.n_light, m.n_view
    kept = [sub.basis[c][:, : counts[c]].astype(SCALAR[scalar[c]]).astype(np.float64) for c in range(3)]
    sxv = [np.zeros((m.height * m.width, counts[c]), np.float32) for c in range(3)]
    for idx, rows in texel_rows(store, _valid_mask(store)):
        for c in range(3):
            sxv[c][idx] = rows[c] @ kept[c]
    # Store order runs over (light, view); DFMF rows are view-major (v * L + l).
    factors = [(kept[c].reshape(L, V, -1).transpose(1, 0, 2).reshape(V * L, -1), sxv[c], scalar[c]) for c in range(3)]
    write_factors(out, m, factors)
