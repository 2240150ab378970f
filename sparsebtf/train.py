"""Algorithm 1: learning an ensemble of K orthonormal 4-D dictionaries by deterministic annealing.

Numerically careful where the seed's literal text is not:

* memberships M_ik = exp(-beta e_ik) / sum_b exp(-beta e_ib) by log-sum-exp (the literal
  exp(beta (e_k - e_b)) overflows once beta grows past ~1e3 / e);
* errors are per element (sum of discarded squares / elements), so beta's scale does not depend
  on the data's;
* U = Z (Z^T Z)^(-1/2) is computed as the polar factor W V^T of the SVD Z = W S V^T, which is
  defined and stable when Z^T Z is singular or ill-conditioned; since U is orthonormal,
  Z_j = U_j G_j with G_j = sum_i M_ik S_[j] S~_[j]^T, built from the kept coefficients' fibres of
  the projection already computed (no second pass over the data), and polar(Z_j) = U_j polar(G_j);
* a dictionary whose cluster empties (sum_i M_ik = 0) keeps its previous factors;
* explicit tolerances and caps on both loops; every random draw comes from one seeded generator.

The seed starts from random orthonormal dictionaries (``init="random"``, the default). With
``init="hosvd"`` dictionary k starts from the HOSVD of a seeded random K-th of the training points
(per mode, the eigenvectors of the unfolding's Gram matrix): the data's own principal axes, so a
short time budget ends at lower error (BENCHMARKS.md, training start).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from . import defaults
from .backends import Backend, dispatch
from .ensemble import Ensemble, random_orthonormal
from .errors import ParameterError

STARTS = defaults.STARTS  # TrainConfig.init: the seed's random start, or HOSVD of the data


@dataclass
class TrainConfig:
    """Algorithm 1's settings; defaults from :mod:`sparsebtf.defaults` (the job options'),
    ``sparsity`` the default preset's tau_Y."""

    k: int = defaults.DICTIONARIES
    sparsity: int = defaults.PRESETS[defaults.PRESET][0]  # tau_l: coefficients kept per training point
    beta0: float = 0.01  # doubled before the first inner loop, as the seed
    inner_tol: float = 1e-4  # max |U_new - U_old| ending the inner loop
    max_inner: int = defaults.MAX_INNER
    max_outer: int = defaults.MAX_OUTER
    binary_tol: float = 1e-3  # ||M - round(M)||_F^2 / N_l ending the outer loop
    time_budget: float | None = None  # seconds; training stops at the next iteration boundary
    seed: int = defaults.SEED
    init: str = defaults.START  # "random" (the seed) or "hosvd" (see the module docstring)
    snapshot_at: tuple[int, ...] = ()  # iteration counts at which to keep a copy of the ensemble


@dataclass
class TrainResult:
    ensemble: Ensemble
    memberships: np.ndarray
    trace: list[dict] = field(default_factory=list)
    stopped: str = ""
    snapshots: dict[int, tuple[Ensemble, float]] = field(default_factory=dict)  # iteration -> (ensemble, seconds)


def polar(z: np.ndarray) -> np.ndarray:
    """Nearest orthonormal matrix to z (the polar factor), by SVD.

    >>> q = polar(np.array([[2.0, 0.0], [0.0, 0.5]]))
    >>> q.round(6)
    array([[1., 0.],
           [0., 1.]])
    """
    w, _, vt = np.linalg.svd(z)
    return w @ vt


def memberships(err: np.ndarray, beta: float) -> np.ndarray:
    """Soft memberships (N, K) from per-element errors by a log-sum-exp softmax of -beta e.

    >>> memberships(np.array([[1.0, 2.0]]), beta=1e6).round(6)   # no overflow at large beta
    array([[1., 0.]])
    """
    a = -beta * np.asarray(err, dtype=np.float64)
    a -= a.max(axis=1, keepdims=True)
    e = np.exp(a)
    return e / e.sum(axis=1, keepdims=True)


def hosvd_start(points: np.ndarray, k: int, rng: np.random.Generator) -> Ensemble:
    """K dictionaries, each the HOSVD of one part of a seeded random split of ``points``.

    Columns are in decreasing order of the energy they capture, signs fixed so each column's
    largest-magnitude entry is positive (deterministic across LAPACK builds). A dictionary left
    without points (fewer points than K) starts random orthonormal.

    >>> pts = np.random.default_rng(0).standard_normal((4, 3, 3, 4, 4)).astype(np.float32)
    >>> hosvd_start(pts, 2, np.random.default_rng(0)).orthonormality_error() < 1e-6
    True
    """
    dims = points.shape[1:]
    parts = np.array_split(rng.permutation(len(points)), k)
    fallback = random_orthonormal(rng, k, dims)
    mats = [f.astype(np.float64) for f in fallback.factors]
    for kk, idx in enumerate(parts):
        if idx.size == 0:
            continue
        for j, n in enumerate(dims):
            gram = np.zeros((n, n))
            for i in idx:
                xm = np.moveaxis(points[i].astype(np.float64), j, 0).reshape(n, -1)
                gram += xm @ xm.T
            _, vec = np.linalg.eigh(gram)
            vec = vec[:, ::-1]
            lead = vec[np.abs(vec).argmax(axis=0), np.arange(n)]
            mats[j][kk] = vec * np.where(lead < 0, -1.0, 1.0)
    return Ensemble(tuple(mats))  # type: ignore[arg-type]


def _fibers(s: np.ndarray, loc: np.ndarray, j: int) -> np.ndarray:
    """(len(loc), n_j): the mode-j fibre of tensor s through each flat location."""
    idx = np.unravel_index(loc, s.shape)
    moved = np.moveaxis(s, j, -1)
    other = tuple(ix for m, ix in enumerate(idx) if m != j)
    return moved[other]


def train(
    points: np.ndarray,
    config: TrainConfig,
    backend: Backend | None = None,
    progress: Callable[[dict], None] | None = None,
) -> TrainResult:
    """Learn K dictionaries from ``points`` (N, n1, n2, n3, n4), one colour channel.

    >>> pts = np.random.default_rng(0).standard_normal((6, 3, 3, 4, 4)).astype(np.float32)
    >>> res = train(pts, TrainConfig(k=2, sparsity=20, max_outer=2, max_inner=1))
    >>> res.ensemble.k, len(res.trace), res.trace[-1]["objective"] < res.trace[0]["objective"] * 1.5
    (2, 2, True)
    """
    backend = dispatch(backend)
    x = np.ascontiguousarray(points, dtype=np.float32)
    n_points, dims = x.shape[0], x.shape[1:]
    n_elem = int(np.prod(dims))
    tau = min(config.sparsity, n_elem)
    rng = np.random.default_rng(config.seed)
    if config.init not in STARTS:
        raise ParameterError(f"unknown training start {config.init!r}; choose {' or '.join(STARTS)}")
    ens = hosvd_start(x, config.k, rng) if config.init == "hosvd" else random_orthonormal(rng, config.k, dims)
    m = np.full((n_points, config.k), 1.0 / config.k)
    beta = config.beta0
    trace: list[dict] = []
    snapshots: dict[int, tuple[Ensemble, float]] = {}
    t0 = time.perf_counter()
    stopped = "max_outer"
    it = 0
    for outer in range(config.max_outer):
        beta *= 2.0
        for inner in range(config.max_inner):
            s = backend.project(x, ens)  # (N, K, ...)
            sel = backend.select(s, tau, 0.0)  # the tau largest per (point, dictionary), on the device too
            err = sel.tails / n_elem
            m = memberships(err, beta)
            new = [f.astype(np.float64).copy() for f in ens.factors]
            for k in range(config.k):
                w = m[:, k]
                if w.sum() <= 1e-12:
                    continue  # empty cluster: keep its factors
                for j in range(4):
                    # Z_j = sum_i w_i X_[j] (kron of the other U) S~_[j]^T = U_j G_j with
                    # G_j = sum_i w_i S_[j] S~_[j]^T, and S~ is sparse: each kept coefficient adds
                    # its value times the mode-j fibre of S through it. polar(U_j G_j) = U_j polar(G_j).
                    g = np.zeros((dims[j], dims[j]))
                    for i in np.flatnonzero(w > 1e-12):
                        loc, val = sel.locations[i, k], sel.values[i, k]  # zero-padded: adds nothing
                        fib = _fibers(s[i, k], loc, j).astype(np.float64)  # (tau, n_j)
                        col = np.unravel_index(loc, dims)[j]
                        np.add.at(g.T, col, w[i] * val[:, None].astype(np.float64) * fib)
                    if np.linalg.norm(g) > 0:
                        new[j][k] = ens.factors[j][k].astype(np.float64) @ polar(g)
            change = max(float(np.abs(a - b).max()) for a, b in zip(new, ens.factors))
            ens = Ensemble(tuple(new))  # type: ignore[arg-type]
            it += 1
            objective = float((m * err).sum(axis=1).mean())
            rec = {
                "iteration": it,
                "outer": outer,
                "inner": inner,
                "beta": beta,
                "objective": objective,
                "change": change,
                "elapsed": time.perf_counter() - t0,
            }
            trace.append(rec)
            if it in config.snapshot_at:
                snapshots[it] = (ens, rec["elapsed"])
            if progress:
                progress(rec)
            if config.time_budget is not None and rec["elapsed"] >= config.time_budget:
                return TrainResult(ens, m, trace, "time_budget", snapshots)
            if change < config.inner_tol:
                break
        binary = float(((m - np.round(m)) ** 2).sum() / n_points)
        trace[-1]["binary_gap"] = binary
        if binary < config.binary_tol:
            stopped = "binary"
            break
    return TrainResult(ens, m, trace, stopped, snapshots)


def sample_points(
    stores: list, n: int, seed: int = 0, normalisations: list[np.ndarray] | None = None, domains: list | None = None
) -> dict[str, np.ndarray]:
    """A seeded random subsample of patches from one or many stores, as data points per channel
    (YUV, in each store's ``domains`` entry when given).

    ``normalisations`` (one :func:`~sparsebtf.compress.normalisation_stats` array per store)
    normalises each store's patches by its own angular images' mean and std, as they will be
    encoded: dictionaries trained on raw patches fit normalised ones badly.

    >>> with tiny_store() as st:
    ...     pts = sample_points([st], 3, seed=0)
    >>> sorted(pts), pts["Y"].shape
    (['U', 'V', 'Y'], (3, 3, 3, 4, 4))
    """
    from .compress import channels_of

    if normalisations is not None and len(normalisations) != len(stores):
        raise ParameterError(f"{len(normalisations)} normalisations for {len(stores)} stores")
    rng = np.random.default_rng(seed)
    pool = [(si, p) for si, st in enumerate(stores) for p in range(st.n_patches)]
    pick = sorted(rng.choice(len(pool), size=min(n, len(pool)), replace=False).tolist())
    out: dict[str, list] = {c: [] for c in "YUV"}
    for idx in pick:
        si, p = pool[idx]
        norm = normalisations[si] if normalisations is not None else None
        yuv = channels_of(stores[si].read_patches(p, 1), norm, domains[si] if domains is not None else None)
        for ci, c in enumerate("YUV"):
            out[c].append(yuv[ci, 0])
    return {c: np.stack(v) for c, v in out.items()}
