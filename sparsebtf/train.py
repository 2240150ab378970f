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

import json
import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from . import defaults
from .backends import Backend, dispatch
from .ensemble import Ensemble, random_orthonormal
from .errors import ParameterError
from .trainset import Points, as_points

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
    time_budget: float | None = None  # seconds; an update running past it is dropped, the last finished kept
    seed: int = defaults.SEED
    init: str = defaults.START  # "random" (the seed) or "hosvd" (see the module docstring)
    batch: int | None = None  # points projected at once; None: as many as TRAIN_MEMORY allows


@dataclass
class TrainResult:
    ensemble: Ensemble
    memberships: np.ndarray
    trace: list[dict] = field(default_factory=list)
    stopped: str = ""
    seconds: float = 0.0  # of training, over every run that resumed it


#: Bytes of projections (points x K x elements x 4) one training batch may hold.
TRAIN_MEMORY = 256 * 2**20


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


def hosvd_start(points: np.ndarray | Points, k: int, rng: np.random.Generator, batch: int = 16) -> Ensemble:
    """K dictionaries, each the HOSVD of one part of a seeded random split of ``points``.

    Columns are in decreasing order of the energy they capture, signs fixed so each column's
    largest-magnitude entry is positive (deterministic across LAPACK builds). A dictionary left
    without points (fewer points than K) starts random orthonormal. The Gram matrices are summed
    over ``batch`` points at a time: one pass, memory bounded by the batch.

    >>> pts = np.random.default_rng(0).standard_normal((4, 3, 3, 4, 4)).astype(np.float32)
    >>> hosvd_start(pts, 2, np.random.default_rng(0)).orthonormality_error() < 1e-6
    True
    """
    points = as_points(points)
    dims = points.dims
    part = np.empty(points.n, np.intp)
    for kk, idx in enumerate(np.array_split(rng.permutation(points.n), k)):
        part[idx] = kk
    fallback = random_orthonormal(rng, k, dims)
    grams = [[np.zeros((n, n)) for n in dims] for _ in range(k)]
    for first in range(0, points.n, batch):
        for i, x in enumerate(points.read(first, batch).astype(np.float64)):
            for j, n in enumerate(dims):
                xm = np.moveaxis(x, j, 0).reshape(n, -1)
                grams[part[first + i]][j] += xm @ xm.T
    mats = [f.astype(np.float64) for f in fallback.factors]
    for kk in range(min(k, points.n)):
        for j, n in enumerate(dims):
            _, vec = np.linalg.eigh(grams[kk][j])
            vec = vec[:, ::-1]
            lead = vec[np.abs(vec).argmax(axis=0), np.arange(n)]
            mats[j][kk] = vec * np.where(lead < 0, -1.0, 1.0)
    return Ensemble(tuple(mats))  # type: ignore[arg-type]


class _OutOfTime(Exception):
    """The time budget ran out inside an update: it is dropped, the last finished one kept."""


@dataclass
class _State:
    """Where training stands after a finished update: what a checkpoint holds."""

    ens: Ensemble
    m: np.ndarray
    beta: float
    outer: int = 0  # the annealing step the next update belongs to
    inner: int = 0  # its index in that step's inner loop
    trace: list[dict] = field(default_factory=list)
    stopped: str = ""
    elapsed: float = 0.0  # seconds of training before this run (a resumed run adds its own)

    def save(self, path: Path) -> None:
        meta = {k: getattr(self, k) for k in ("beta", "outer", "inner", "trace", "stopped", "elapsed")}
        tmp = path.with_name(path.name + ".tmp.npz")
        np.savez(tmp, m=self.m, meta=np.array(json.dumps(meta)), **{f"u{j}": f for j, f in enumerate(self.ens.factors)})
        os.replace(tmp, path)

    @classmethod
    def load(cls, path: Path) -> _State:
        with np.load(path) as z:
            meta = json.loads(str(z["meta"]))
            return cls(Ensemble(tuple(z[f"u{j}"] for j in range(4))), z["m"], **meta)  # type: ignore[arg-type]


def train(
    points: np.ndarray | Points,
    config: TrainConfig,
    backend: Backend | None = None,
    progress: Callable[[dict], None] | None = None,
    check: Callable[[], None] | None = None,
    checkpoint: str | Path | None = None,
    executor=None,
) -> TrainResult:
    """Learn K dictionaries from ``points`` (N, n1, n2, n3, n4 in memory, or a
    :class:`~sparsebtf.trainset.PointFile`), one colour channel.

    Each update streams the points in batches: project, keep the tau largest, and add each
    point's share to the per-dictionary sums G_j; memberships are per point, so the result is
    the full-batch algorithm's whatever the batch. ``check`` runs after every batch (a cancel
    raises from it). With ``checkpoint`` (a ``.npz`` path) the state is saved after every
    finished update and a killed run resumes from it with the same result. An ``executor``
    (:class:`sparsebtf.cluster.DaskExecutor`) computes the batches' sums on a cluster.

    >>> pts = np.random.default_rng(0).standard_normal((6, 3, 3, 4, 4)).astype(np.float32)
    >>> res = train(pts, TrainConfig(k=2, sparsity=20, max_outer=2, max_inner=1))
    >>> res.ensemble.k, len(res.trace), res.trace[-1]["objective"] < res.trace[0]["objective"] * 1.5
    (2, 2, True)
    """
    backend = dispatch(backend)
    points = as_points(points)
    dims, n_elem = points.dims, int(np.prod(points.dims))
    tau = min(config.sparsity, n_elem)
    batch = config.batch or max(1, TRAIN_MEMORY // (config.k * n_elem * 4))
    if config.init not in STARTS:
        raise ParameterError(f"unknown training start {config.init!r}; choose {' or '.join(STARTS)}")
    path = Path(checkpoint) if checkpoint is not None else None
    t0 = time.perf_counter()
    if path is not None and path.exists():
        state = _State.load(path)
    else:
        rng = np.random.default_rng(config.seed)
        ens = (
            hosvd_start(points, config.k, rng, batch)
            if config.init == "hosvd"
            else random_orthonormal(rng, config.k, dims)
        )
        state = _State(ens, np.full((points.n, config.k), 1.0 / config.k), config.beta0 * 2.0)
        state.elapsed = time.perf_counter() - t0
        if path is not None:
            state.save(path)
    base, t0 = state.elapsed, time.perf_counter()

    def elapsed() -> float:
        return base + time.perf_counter() - t0

    while not state.stopped:
        try:
            new, m, err = _update(points, state, tau, batch, backend, check, config, elapsed, executor)
        except _OutOfTime:
            state.stopped = "time_budget"
            break
        change = max(float(np.abs(a - b).max()) for a, b in zip(new, state.ens.factors))
        rec = {
            "iteration": len(state.trace) + 1,
            "outer": state.outer,
            "inner": state.inner,
            "beta": state.beta,
            "objective": float((m * err).sum(axis=1).mean()),
            "change": change,
            "elapsed": elapsed(),
        }
        state.ens, state.m = Ensemble(tuple(new)), m  # type: ignore[arg-type]
        state.trace.append(rec)
        if change < config.inner_tol or state.inner + 1 >= config.max_inner:  # the annealing step ends
            rec["binary_gap"] = float(((m - np.round(m)) ** 2).sum() / points.n)
            if rec["binary_gap"] < config.binary_tol:
                state.stopped = "binary"
            elif state.outer + 1 >= config.max_outer:
                state.stopped = "max_outer"
            state.outer, state.inner, state.beta = state.outer + 1, 0, state.beta * 2.0
        else:
            state.inner += 1
        if config.time_budget is not None and rec["elapsed"] >= config.time_budget and not state.stopped:
            state.stopped = "time_budget"
        state.elapsed = elapsed()
        if path is not None:
            state.save(path)
        if progress:
            progress(rec)
    return TrainResult(state.ens, state.m, state.trace, state.stopped, elapsed())


def batch_sums(
    x: np.ndarray, ens: Ensemble, tau: int, beta: float, backend
) -> tuple[np.ndarray, list[list[np.ndarray]]]:
    """One batch's share of a dictionary update: the per-element errors (B, K) and, per
    dictionary and mode, the sum G_j its points add (float64). Memberships are per point, so an
    update is the sum of these over batches, whichever process computes each.

    >>> from sparsebtf.ensemble import random_orthonormal
    >>> x = np.random.default_rng(0).standard_normal((2, 2, 2, 3, 3)).astype(np.float32)
    >>> e, g = batch_sums(x, random_orthonormal(np.random.default_rng(1), 2, (2, 2, 3, 3)), 4, 1.0, dispatch(None))
    >>> e.shape, [m.shape for m in g[0]]
    ((2, 2), [(2, 2), (2, 2), (3, 3), (3, 3)])
    """
    n_elem = int(np.prod(ens.dims))
    # Z_j = sum_i w_i X_[j] (kron of the other U) S~_[j]^T = U_j G_j with G_j = sum_i w_i S_[j] S~_[j]^T,
    # and S~ is sparse: each kept coefficient adds its value times the mode-j fibre of S through
    # it. polar(U_j G_j) = U_j polar(G_j).
    tails, g = backend.train_sums(x, ens, tau, lambda t: memberships(t / n_elem, beta))
    return tails / n_elem, g


def _update(
    points: Points,
    state: _State,
    tau: int,
    batch: int,
    backend,
    check: Callable[[], None] | None,
    config: TrainConfig,
    elapsed: Callable[[], float],
    executor=None,
) -> tuple[list[np.ndarray], np.ndarray, np.ndarray]:
    """One dictionary update over all points, a batch at a time: the new factors, the
    memberships and the per-element errors (N, K) it used. The batches' sums are added in batch
    order, so an ``executor`` (:mod:`sparsebtf.cluster`) that computes them elsewhere gives the
    same update bit for bit."""
    ens, dims = state.ens, points.dims
    err = np.empty((points.n, config.k))
    g = [[np.zeros((n, n)) for n in dims] for _ in range(config.k)]
    firsts = range(0, points.n, batch)
    if executor is None:

        def local():
            buf = None  # one buffer for every batch
            for f in firsts:
                x = points.read(f, batch, buf)
                buf = x if buf is None else buf
                yield (f, *batch_sums(x, ens, tau, state.beta, backend))

        parts = local()
    else:
        parts = executor.train_sums(points, list(firsts), batch, ens, tau, state.beta, backend.name)
    for first, e, gb in parts:
        err[first : first + len(e)] = e
        for k in range(config.k):
            for j in range(4):
                g[k][j] += gb[k][j]
        if check is not None:
            check()
        if config.time_budget is not None and elapsed() >= config.time_budget:
            raise _OutOfTime
    m = memberships(err, state.beta)
    new = [f.astype(np.float64).copy() for f in ens.factors]
    for k in range(config.k):
        if m[:, k].sum() <= 1e-12:
            continue  # empty cluster: keep its factors
        for j in range(4):
            if np.linalg.norm(g[k][j]) > 0:
                new[j][k] = ens.factors[j][k].astype(np.float64) @ polar(g[k][j])
    return new, m, err


def sample_indices(stores: list, n: int, seed: int = 0, per_store: int | None = None) -> list[tuple[int, int]]:
    """The (store, patch) pairs a training run draws: ``n`` over all stores, or ``per_store`` from
    each (all of a smaller one), seeded, in store then patch order.

    >>> with tiny_store() as st:
    ...     sample_indices([st, st], 3, per_store=1)
    [(0, 3), (1, 2)]
    """
    rng = np.random.default_rng(seed)
    if per_store is not None:
        return [
            (si, int(p))
            for si, st in enumerate(stores)
            for p in sorted(rng.choice(st.n_patches, size=min(per_store, st.n_patches), replace=False))
        ]
    pool = [(si, p) for si, st in enumerate(stores) for p in range(st.n_patches)]
    return [pool[i] for i in sorted(rng.choice(len(pool), size=min(n, len(pool)), replace=False).tolist())]


def point_reader(
    stores: list,
    picks: list[tuple[int, int]],
    normalisations: list[np.ndarray] | None = None,
    domains: list | None = None,
) -> Callable[[int], np.ndarray]:
    """``point(i)``: the (3, P, P, L, V) Y, U, V data points of the i-th picked patch, in its
    store's domain and normalised by its own store's angular images when given (dictionaries
    trained on raw patches fit normalised ones badly).

    >>> with tiny_store() as st:
    ...     point_reader([st], sample_indices([st], 2))(0).shape
    (3, 3, 3, 4, 4)
    """
    from .compress import channels_of

    if normalisations is not None and len(normalisations) != len(stores):
        raise ParameterError(f"{len(normalisations)} normalisations for {len(stores)} stores")

    def point(i: int) -> np.ndarray:
        si, p = picks[i]
        norm = normalisations[si] if normalisations is not None else None
        return channels_of(stores[si].read_patches(p, 1), norm, domains[si] if domains is not None else None)[:, 0]

    return point


def sample_points(
    stores: list, n: int, seed: int = 0, normalisations: list[np.ndarray] | None = None, domains: list | None = None
) -> dict[str, np.ndarray]:
    """A seeded random subsample of patches from one or many stores, in memory, as data points
    per channel (:func:`sample_indices`, :func:`point_reader`); training runs write them to
    disk instead (:func:`~sparsebtf.trainset.write_points`).

    >>> with tiny_store() as st:
    ...     pts = sample_points([st], 3, seed=0)
    >>> sorted(pts), pts["Y"].shape
    (['U', 'V', 'Y'], (3, 3, 3, 4, 4))
    """
    picks = sample_indices(stores, n, seed)
    point = point_reader(stores, picks, normalisations, domains)
    x = np.stack([point(i) for i in range(len(picks))], axis=1)
    return {c: x[ci] for ci, c in enumerate("YUV")}
