"""Algorithm 2 over a whole BTF: stream patches, encode every channel, write the archive."""

from __future__ import annotations

import contextlib
import os
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np

from . import defaults
from .allocation import (
    Allocation,
    allocate,
    budget_of,
    candidate_cap,
    channel_weights,
    check_room,
    discarded_energy,
    keep_only,
    preset_bytes,
)
from .angular_base import Base, ResidualStore
from .archive import (
    CHANNELS,
    PATCH_TABLE_BYTES,
    ChannelData,
    coded_size,
    coefficient_cost,
    normalisation_bytes,
    rewrite_header,
    rounding,
    shipped_columns,
    write_archive,
)
from .backends import Backend, Encoded, dispatch
from .btf import BTFMeta
from .color import RGB_TO_YUV
from .deblock import fit
from .domain import Domain, domain_for
from .ensemble import Ensemble
from .errors import ParameterError
from .screen import screened_selection
from .store import BTFStore

PRESETS = defaults.PRESETS
CALIBRATION_STEPS = 3  # target-MSE mode: measure the archive and re-allocate at most this often
CODING_STEPS = 8  # allocations per budget, each charging a coefficient the coded bytes the last took
CODING_SLACK = 0.002  # a budget is filled when at most this share of it is left
CALIBRATION_TOLERANCE = 0.01  # ... until the measured MSE is within 1 % of the target
PU2_STEPS = 8  # target-PU2-PSNR mode: bisections of the MSE target, each measured


@dataclass(frozen=True)
class Params:
    """Per-channel tau (coefficient cap) and eps (per-element MSE target) for Y, U, V."""

    tau: tuple[int, int, int]
    eps: tuple[float, float, float] = (defaults.EPS,) * 3
    normalise: bool = False
    batch: int = defaults.BATCH
    allocate: str = defaults.ALLOCATE  # "patch": Algorithm 2 per patch; "global": see sparsebtf.allocation
    budget_bytes: int | None = None  # global: bytes of coefficients (locations, values), their columns, the table
    bits_per_texel: float | None = None  # global: the same budget per texel, in bits
    target_mse: float | None = None  # global: the smallest archive whose linear-RGB MSE meets it
    target_psnr: float | None = None  # global: the same as a PSNR in dB (peak: the input's largest sample)
    target_pu2_psnr: float | None = None  # global: the smallest archive whose measured PU2-PSNR meets it
    domain: str = "linear"  # what the dictionaries see: linear YUV or log (see sparsebtf.domain)
    deblock: bool = defaults.DEBLOCK == "on"  # fit the border filter of sparsebtf.deblock to the input
    screen: int = defaults.SCREEN  # project each patch exactly on its best-ranked few dictionaries (sparsebtf.screen)
    #: The preset's storage holds the normalisation table too (a trial chose to normalise at equal
    #: storage); an explicit budget always does, and otherwise the table comes on top of the preset.
    table_in_preset: bool = False
    #: Bytes of the budget other sections hold (the shared angular base, :mod:`sparsebtf.angular_base`).
    reserved_bytes: int = 0

    @classmethod
    def make(
        cls,
        preset: int | None = None,
        tau: tuple[int, ...] | None = None,
        eps: float = defaults.EPS,
        normalise: bool = False,
        batch: int = defaults.BATCH,
        allocate: str | None = None,
    ) -> Params:
        """Parameters validated by the job specification's rules (:mod:`sparsebtf.spec`);
        ``allocate`` defaults to the job default (:data:`sparsebtf.defaults.ALLOCATE`).

        >>> Params.make(preset=16).tau, Params.make(tau=(100,), allocate="patch").allocate
        ((308, 32, 32), 'patch')
        """
        from .spec import Job

        given = {
            "preset": preset,
            "tau": None if tau is None else list(tau),
            "eps": eps,
            "normalise": normalise,
            "batch": batch,
            "allocate": allocate,
        }
        return Job.from_json({"kind": "compress", "inputs": ["-"], **given}).params()

    def check(self, data_point_elements: int) -> None:
        big = [t for t in self.tau if t > data_point_elements]
        if big:
            raise ParameterError(
                f"tau = {list(self.tau)}: {big[0]} is larger than the data point ({data_point_elements} coefficients)"
            )


def to_yuv(block: np.ndarray) -> np.ndarray:
    """(n, 3, ...) RGB patches -> (3, n, ...) YUV float32.

    >>> to_yuv(np.ones((2, 3, 4), np.float32)).shape
    (3, 2, 4)
    """
    return np.tensordot(RGB_TO_YUV.astype(np.float32), block, axes=([1], [1]))


def channels_of(block: np.ndarray, norm: np.ndarray | None = None, domain: Domain | None = None) -> np.ndarray:
    """(n, 3, ...) RGB patches -> (3, n, ...) float32 channels as encoded: YUV, in ``domain``,
    then normalised per angular image by ``norm`` (mean, std).

    >>> x = np.ones((2, 3, 4), np.float32)
    >>> channels_of(x).shape, float(channels_of(x, domain=Domain("log", 0.0))[0, 0, 0])
    ((3, 2, 4), 0.0)
    """
    ch = to_yuv(block)
    if domain is not None and not domain.linear:
        ch = domain.forward(ch)
    if norm is not None:
        ch = (ch - norm[0][:, None, None, None]) / norm[1][:, None, None, None]
    return ch


def normalisation_stats(store: BTFStore, batch: int = 4, domain: Domain | None = None) -> np.ndarray:
    """(2, 3, L, V): per-channel, per-angular-image mean and std of the channels (YUV, in
    ``domain``) over all texels.

    One float64 pass: each batch's mean and sum of squared deviations from it, merged into the
    running ones by the pairwise update of Chan, Golub and LeVeque (1979), so nothing subtracts
    E[x]^2 from E[x^2] and the variance does not cancel; a 44 GB store is read once, where a
    mean pass and a deviation pass read it twice. Padded texels are excluded. A zero std is
    stored as 1 (that image is constant).

    >>> with tiny_store() as st:
    ...     normalisation_stats(st).shape
    (2, 3, 4, 4)
    """
    meta = store.meta
    valid = _valid_mask(store)
    count, mean, m2 = 0.0, np.zeros((3, meta.n_light, meta.n_view)), np.zeros((3, meta.n_light, meta.n_view))
    for first, blk in store.iter_batches(batch):
        w = valid[first : first + len(blk)]
        nb = float(w.sum())  # every patch holds a real texel
        x = channels_of(blk, None, domain).astype(np.float64)
        mb = np.einsum("cnijlv,nij->clv", x, w) / nb
        x -= mb[:, None, None, None]
        delta, total = mb - mean, count + nb
        mean += delta * (nb / total)
        m2 += np.einsum("cnijlv,nij->clv", x * x, w) + delta * delta * (count * nb / total)
        count = total
    std = np.sqrt(m2 / count)
    std[std == 0] = 1.0
    return np.stack([mean, std]).astype(np.float32)


def _valid_mask(store: BTFStore) -> np.ndarray:
    """(n_patches, P, P): 1 for real texels, 0 for edge-replicated padding."""
    P, m = store.patch, store.meta
    yy = np.arange(store.rows * P).reshape(store.rows, P) < m.height
    xx = np.arange(store.cols * P).reshape(store.cols, P) < m.width
    return (yy[:, None, :, None] & xx[None, :, None, :]).reshape(-1, P, P).astype(np.float64)


FIELDS = ("dictionary", "counts", "locations", "values", "tail", "curve")


@dataclass
class EncodeResult:
    channels: dict[str, ChannelData]
    tails: dict[str, np.ndarray]  # discarded energy per patch (float64)
    curves: dict[str, np.ndarray]  # discarded energy of the whole BTF for every count 0..tau
    seconds: float
    backend: str
    fallbacks: int
    write_seconds: float = 0.0  # writing the archive (set by :func:`compress`)
    allocation: Allocation | None = None  # global allocation: what it chose
    candidates: tuple | None = None  # global allocation: every candidate (channels, rests) it chose from
    shipped: dict[str, Ensemble] | None = None  # global allocation: the dictionaries the archive codes


def encode_store(
    store: BTFStore,
    ensembles: dict[str, Ensemble],
    params: Params,
    backend: Backend,
    norm: np.ndarray | None = None,
    progress: Callable[[int, int], None] | None = None,
    checkpoint: Path | None = None,
    cancelled: Callable[[], bool] | None = None,
    domain: Domain | None = None,
    executor=None,
    shipped: dict[str, Ensemble] | None = None,
) -> EncodeResult:
    """Encode every patch of every channel (in ``domain``, normalised by ``norm``); batches
    already in ``checkpoint`` are reused. ``shipped``: the dictionaries the archive will code
    (whose coded bytes the global allocation counts), when not ``ensembles`` themselves.

    Each finished batch is written to ``checkpoint`` atomically (temp file + rename), so a run
    killed at any point resumes from the batches done and gives byte-identical results. An
    ``executor`` (:class:`sparsebtf.cluster.DaskExecutor`) encodes the batches on a cluster, in
    any order; the result is assembled in patch order, identical to a local run's.

    >>> from sparsebtf.ensemble import random_orthonormal
    >>> ens = {c: random_orthonormal(np.random.default_rng(0), 2, (3, 3, 4, 4)) for c in "YUV"}
    >>> with tiny_store() as st:
    ...     res = encode_store(st, ens, Params.make(tau=(10, 2, 2), allocate="patch"), None)
    >>> res.channels["Y"].counts.tolist()
    [10, 10, 10, 10]
    """
    params.check(store.patch_values)
    backend = dispatch(backend)
    fallbacks_before = sum(backend.fallbacks.values())
    t0 = time.perf_counter()
    if checkpoint is not None:
        checkpoint.mkdir(parents=True, exist_ok=True)

    def ckpt(first: int) -> Path | None:
        return checkpoint / f"batch-{first:08d}.npz" if checkpoint is not None else None

    todo = list(range(0, store.n_patches, params.batch))
    done: dict[int, dict[str, np.ndarray]] = {}
    for first in todo:
        ck = ckpt(first)
        if ck is not None and ck.exists():
            with np.load(ck) as z:
                done[first] = dict(z)
    pending = [f for f in todo if f not in done]
    if pending and cancelled is not None and cancelled():
        raise InterruptedError("encoding cancelled")
    if executor is None:
        parts = _local_parts(store, pending, ensembles, params, norm, domain, backend)
    else:
        parts = executor.encode(store, pending, params.batch, ensembles, params, norm, domain, backend)
    with contextlib.closing(parts):
        for first, saved in parts:
            if cancelled is not None and cancelled():
                raise InterruptedError("encoding cancelled")
            ck = ckpt(first)
            if ck is not None:
                tmp = ck.with_name(ck.name + ".tmp")
                with open(tmp, "wb") as fh:
                    np.savez(fh, **saved)
                    fh.flush()
                    os.fsync(fh.fileno())
                os.replace(tmp, ck)
            done[first] = saved
            if progress:
                progress(min(params.batch * len(done), store.n_patches), store.n_patches)
    parts = {c: [tuple(done[first][f"{c}.{f}"] for f in FIELDS) for first in todo] for c in CHANNELS}
    channels, tails, curves = {}, {}, {}
    for c in CHANNELS:
        cols = list(zip(*parts[c]))
        channels[c] = ChannelData(*(np.concatenate(col) for col in cols[:4]))
        tails[c] = np.concatenate(cols[4])
        curves[c] = np.sum(cols[5], axis=0)
    fallbacks = sum(backend.fallbacks.values()) - fallbacks_before
    result = EncodeResult(channels, tails, curves, time.perf_counter() - t0, backend.name, fallbacks)
    if params.allocate == "global":
        result.candidates, result.shipped = (channels, tails), shipped or ensembles
        reallocate(result, store, params, norm, params.target_mse)
    return result


def encode_part(yuv: np.ndarray, ensembles: dict[str, Ensemble], params: Params, backend) -> dict[str, np.ndarray]:
    """Every channel of one batch of (3, n, ...) channels, as the arrays a batch checkpoint holds
    (``"Y.counts"``, ...): what a local run and a cluster task each compute.

    >>> from sparsebtf.ensemble import random_orthonormal
    >>> ens = {c: random_orthonormal(np.random.default_rng(0), 2, (3, 3, 4, 4)) for c in "YUV"}
    >>> part = encode_part(np.ones((3, 2, 3, 3, 4, 4), np.float32), ens, Params.make(tau=(5,), allocate="patch"), dispatch(None))
    >>> part["Y.counts"].tolist(), len(part)
    ([5, 5], 18)
    """
    saved = {}
    for ci, c in enumerate(CHANNELS):
        part = _encode_batch(np.ascontiguousarray(yuv[ci]), ensembles[c], params, ci, backend)
        for f, a in zip(FIELDS, part):
            saved[f"{c}.{f}"] = a
    return saved


def _local_parts(store: BTFStore, pending: list[int], ensembles, params: Params, norm, domain, backend):
    """(first, part) of each pending batch, in order, encoded in this process. The next batch is
    read and converted in a helper thread while one encodes (pread and numpy release the GIL),
    so disk, host and device work overlap."""

    def load(first: int) -> np.ndarray:
        return channels_of(store.read_patches(first, min(params.batch, store.n_patches - first)), norm, domain)

    with ThreadPoolExecutor(max_workers=1) as pool:
        ahead = pool.submit(load, pending[0]) if pending else None
        try:
            for i, first in enumerate(pending):
                yuv = ahead.result()
                ahead = pool.submit(load, pending[i + 1]) if i + 1 < len(pending) else None
                yield first, encode_part(yuv, ensembles, params, backend)
        finally:
            if ahead is not None:
                ahead.cancel()


def _encode_batch(x: np.ndarray, ens: Ensemble, params: Params, ci: int, backend) -> tuple:
    """One channel of one batch: (dictionary, counts, locations, values, tails, summed curve).
    Global allocation keeps every candidate of the chosen dictionary (up to its cap) and, as the
    tail, the energy beyond them; the counts are then chosen over the whole BTF. With
    ``params.screen`` each point is projected on its best-ranked dictionaries only."""
    tau, eps = params.tau[ci], params.eps[ci]
    screening = 0 < params.screen < ens.k
    if params.allocate != "global":
        if screening:
            enc = screened_selection(backend, x, ens, tau, eps, params.screen, defaults.SCREEN_RANK).encoded()
        else:
            enc = backend.encode(x, ens, tau, eps)
        curve = enc.curve
    else:
        n = int(np.prod(x.shape[1:]))
        cap = candidate_cap(tau, n)
        if screening:
            sel = screened_selection(backend, x, ens, tau, eps, params.screen, defaults.SCREEN_RANK, cap)
        else:
            sel = backend.candidates(x, ens, cap)
        choice = sel.choice_at(tau, eps * n)
        rows = np.arange(len(x))
        curve = sel.curves[rows, choice]
        enc = Encoded(
            choice,
            np.full(len(x), cap),
            curve[:, cap],
            sel.locations[rows, choice].reshape(-1),
            sel.values[rows, choice].reshape(-1),
            sel.counts,
            sel.tails,
            curve,
        )
    return (
        enc.dictionary.astype(np.int64),
        enc.counts.astype(np.int64),
        enc.locations.astype(np.int64),
        enc.values.astype(np.float32),
        enc.tail.astype(np.float64),
        curve.sum(axis=0),
    )


def reallocate(
    result: EncodeResult, store: BTFStore, params: Params, norm: np.ndarray | None, target_mse: float | None
) -> None:
    """Choose the stored coefficients of a global-allocation result from its candidates, for the
    params' budget or for ``target_mse`` (which :func:`compress` may have recalibrated).

    >>> from sparsebtf.ensemble import random_orthonormal
    >>> ens = {c: random_orthonormal(np.random.default_rng(0), 2, (3, 3, 4, 4)) for c in "YUV"}
    >>> p = Params((10, 2, 2), allocate="global", budget_bytes=600)
    >>> with tiny_store() as st:
    ...     res = encode_store(st, ens, p, None)
    ...     reallocate(res, st, p, None, target_mse=None)
    >>> res.allocation.payload_bytes <= 600, res.allocation.coefficients == sum(int(res.channels[c].counts.sum()) for c in "YUV")
    (True, True)
    """
    budget = count = None
    if target_mse is None:
        budget = given_budget(params, store)
        if budget is None:  # the preset's storage: what every patch at its tau takes
            count = store.n_patches * sum(params.tau)
    full, rests = result.candidates
    charged = norm is not None and (budget is not None or (count is not None and params.table_in_preset))
    table = normalisation_bytes(store.meta.n_light, store.meta.n_view) if charged else 0
    shape, weights = _allocation_shape(store, result), channel_weights(norm)
    tables = PATCH_TABLE_BYTES * len(CHANNELS) * store.n_patches
    if count is not None:  # the preset's bytes in the seed's layout, 3 a patch and channel with them
        budget = preset_bytes(full, weights, *shape[1:], count) + 3 * len(CHANNELS) * store.n_patches
    if budget is not None and budget < tables + table + params.reserved_bytes:
        raise ParameterError(
            f"the budget ({budget:,} bytes) cannot hold the archive's per-patch tables ({tables:,} bytes, "
            f"{PATCH_TABLE_BYTES} a patch and channel)"
            + (f" and normalisation table ({table:,} bytes)" if table else "")
            + (f" and shared base ({params.reserved_bytes:,} bytes)" if params.reserved_bytes else "")
        )
    budget = None if budget is None else budget - params.reserved_bytes
    best, per, room, kept = None, None, None if budget is None else budget - tables, -1
    row = None
    for _ in range(CODING_STEPS):
        alloc = allocate(full, rests, weights, *shape, room, target_mse, table_bytes=table, per=per, row=row)
        chans, tails, rows = _kept(full, rests, alloc, tables, result.shipped)
        coded = alloc.payload_bytes - alloc.column_bytes - tables
        fits = budget is None or alloc.payload_bytes + table <= budget
        if fits and (budget is None or best is None or alloc.coefficients >= best[0].coefficients):
            best = (alloc, chans, tails)
        if budget is None and per is not None:  # a target: the second pass charges the measured mean
            break
        filled = alloc.payload_bytes + table >= budget * (1 - CODING_SLACK) if budget is not None else False
        if fits and (filled or alloc.coefficients == kept):
            break  # the budget is filled, or no more is kept than last time (every candidate, say)
        kept = alloc.coefficients
        per = max(coded, 1) / max(alloc.coefficients, 1)  # the coded bytes a coefficient took here
        row = max(alloc.column_bytes, 1) / max(rows, 1)  # and a shipped column's row
        if not fits:  # the mean moved the wrong way: give the coefficients only what the excess leaves (at worst none)
            room = max(room - (alloc.payload_bytes + table - budget), table)
    if best is None:  # no allocation fitted: keep none (which fits, or the budget was refused above)
        alloc = allocate(full, rests, weights, *shape, table, table_bytes=table)
        best = (alloc, *_kept(full, rests, alloc, tables, result.shipped)[:2])
    result.allocation, result.channels, result.tails = best
    result.allocation.payload_bytes += params.reserved_bytes  # what the budget holds: the base too


def _kept(
    full: dict[str, ChannelData], rests: dict[str, np.ndarray], alloc: Allocation, tables: int, shipped: dict
) -> tuple[dict, dict, int]:
    """The channels and per-patch tails of what ``alloc`` keeps, and the rows of the dictionary
    columns they use; its payload set to what the archive will store for them: their coded
    bytes, their coded columns (of the ``shipped`` dictionaries) and the per-patch ``tables``."""
    chans = {c: keep_only(full[c], alloc.keep[c]) for c in CHANNELS}
    tails = {c: discarded_energy(full[c], rests[c], alloc.keep[c]) for c in CHANNELS}
    columns = [shipped_columns(shipped[c], chans[c], tails[c]) for c in CHANNELS]
    alloc.column_bytes = sum(nbytes for *_, nbytes in columns)
    rows = sum(f.size for _, cols, *_ in columns for f in cols)
    coded = sum(coded_size(chans[c], tails[c], shipped[c].dims, shipped[c].k) for c in CHANNELS)
    alloc.payload_bytes = coded + alloc.column_bytes + tables
    return chans, tails, rows


def given_budget(params: Params, store: BTFStore) -> int | None:
    """The byte budget ``params`` give for ``store`` (:func:`~sparsebtf.allocation.budget_of`).

    >>> with tiny_store() as st:
    ...     given_budget(Params((5, 5, 5), bits_per_texel=8.0), st) == st.meta.height * st.meta.width
    True
    """
    return budget_of(params.budget_bytes, params.bits_per_texel, store.meta.height * store.meta.width)


def _allocation_shape(store: BTFStore, result: EncodeResult) -> tuple[int, tuple[int, ...], int]:
    """What :func:`allocate` needs besides the candidates: RGB samples, dictionary shape and K."""
    dims = (store.patch, store.patch, store.meta.n_light, store.meta.n_view)
    k = 1 + max((int(ch.dictionary.max()) if ch.dictionary.size else 0) for ch in result.candidates[0].values())
    return store.n_patches * store.patch_values * 3, dims, k


def sparsity_report(result: EncodeResult, store: BTFStore, params: Params, points: int = 48) -> dict:
    """What every tau would have given (MSE per element, each channel) and cost (in the seed's
    layout, what presets are counted in), on log-spaced counts up to the chosen tau, from the
    sorted coefficients of this run.

    >>> from sparsebtf.ensemble import random_orthonormal
    >>> ens = {c: random_orthonormal(np.random.default_rng(0), 2, (3, 3, 4, 4)) for c in "YUV"}
    >>> with tiny_store() as st:
    ...     rep = sparsity_report(encode_store(st, ens, Params.make(tau=(10, 2, 2)), None), st, Params.make(tau=(10, 2, 2)))
    >>> rep["Y"]["tau"][:3], rep["Y"]["chosen_tau"]
    ([0, 1, 2], 10)
    """
    n = store.patch_values * store.n_patches
    out = {}
    for ci, c in enumerate(CHANNELS):
        curve = result.curves[c]
        z = np.unique(np.round(np.geomspace(1, max(1, curve.size - 1), points)).astype(int))
        z = np.concatenate([[0], z])
        out[c] = {
            "tau": z.tolist(),
            "mse": (curve[z] / n).tolist(),
            "paper_bytes": (coefficient_cost(store.patch_values) * z * store.n_patches + 3 * store.n_patches).tolist(),
            "chosen_tau": params.tau[ci],
        }
    return out


def archive_header(
    meta: BTFMeta,
    patch: int,
    params: Params,
    ensembles: dict[str, Ensemble],
    encode: dict,
    domain: Domain | None = None,
) -> dict:
    """The archive's header: everything needed to decode, and nothing run-dependent (no timings),
    so the same input and parameters always give byte-identical archives.

    >>> from sparsebtf.ensemble import random_orthonormal
    >>> ens = {c: random_orthonormal(np.random.default_rng(0), 2, (3, 3, 4, 4)) for c in "YUV"}
    >>> archive_header(tiny.meta, 3, Params.make(tau=(10, 2, 2)), ens, {})["data_point"]
    [3, 3, 4, 4]
    """
    rows, cols = -(-meta.height // patch), -(-meta.width // patch)
    return {
        "meta": meta.to_dict(),
        "patch": patch,
        "rows": rows,
        "cols": cols,
        "padding": [rows * patch - meta.height, cols * patch - meta.width],
        "data_point": [patch, patch, meta.n_light, meta.n_view],
        "color": {"space": "YUV (BT.601 analog)", "rgb_to_yuv": RGB_TO_YUV.tolist()},
        "normalised": params.normalise,
        "domain": (domain or Domain()).to_json(),
        "params": asdict(params),
        "encode": encode,
    }


def encode_summary(store: BTFStore, result: EncodeResult) -> dict:
    """The encode figures an archive's header keeps: backend, fallback batches and the per-element
    coefficient MSE of each channel (the energy discarded plus the rounding of what is stored).

    >>> from sparsebtf.ensemble import random_orthonormal
    >>> ens = {c: random_orthonormal(np.random.default_rng(0), 2, (3, 3, 4, 4)) for c in "YUV"}
    >>> with tiny_store() as st:
    ...     summary = encode_summary(st, encode_store(st, ens, Params.make(tau=(10, 2, 2)), None))
    >>> summary["backend"], sorted(summary["coefficient_mse"])
    ('numpy', ['U', 'V', 'Y'])
    """
    n = store.patch_values * store.n_patches
    out = {
        "backend": result.backend,
        "fallback_batches": result.fallbacks,
        "coefficient_mse": {
            c: float((result.tails[c].sum() + rounding(result.channels[c], result.tails[c]).sum()) / n)
            for c in CHANNELS
        },
    }
    if result.allocation is not None:
        a = result.allocation
        out["allocation"] = {
            "coefficients": a.coefficients,
            "payload_bytes": a.payload_bytes,
            "predicted_mse": a.predicted_mse,
            "target_met": a.target_met,
        }
    return out


def check_ensembles(ensembles: dict[str, Ensemble], dims: tuple[int, int, int, int]) -> None:
    """Dictionaries for every channel, of the data point's shape, at most 256 per channel.

    >>> from sparsebtf.ensemble import random_orthonormal
    >>> ens = {c: random_orthonormal(np.random.default_rng(0), 2, (3, 3, 4, 4)) for c in "YUV"}
    >>> check_ensembles(ens, (3, 3, 5, 5))
    Traceback (most recent call last):
    ...
    sparsebtf.errors.ParameterError: ensemble: channel Y dictionaries are (3, 3, 4, 4) but the data points are (3, 3, 5, 5)
    """
    for c in CHANNELS:
        if c not in ensembles:
            raise ParameterError(f"the ensemble has no dictionaries for channel {c}")
        if ensembles[c].dims != tuple(dims):
            raise ParameterError(
                f"ensemble: channel {c} dictionaries are {ensembles[c].dims} but the data points are {tuple(dims)}"
            )
        if ensembles[c].k > 256:
            raise ParameterError(
                f"channel {c} has {ensembles[c].k} dictionaries; the archive's 1-byte index allows 256"
            )


def target_mse_of(params: Params, store: BTFStore) -> float | None:
    """The linear-RGB MSE a target asks for: ``target_mse``, or ``target_psnr`` as an MSE
    (PSNR = 10 log10(peak^2 / MSE), peak the input's largest sample: the report's definition).

    >>> with tiny_store() as st:
    ...     peak = max(float(b.max()) for _, b in st.iter_batches(4))
    ...     bool(np.isclose(target_mse_of(Params((5, 5, 5), target_psnr=20.0), st), peak**2 / 100))
    True
    """
    if params.target_psnr is None:
        return params.target_mse
    peak = max(float(blk.max()) for _, blk in store.iter_batches(params.batch))
    return peak**2 / 10 ** (params.target_psnr / 10)


def compress(
    store: BTFStore,
    out: str | Path,
    ensembles: dict[str, Ensemble],
    params: Params,
    backend: Backend,
    progress: Callable[[int, int], None] | None = None,
    checkpoint: Path | None = None,
    cancelled: Callable[[], bool] | None = None,
    norm: np.ndarray | None = None,
    domain: Domain | None = None,
    settings: dict | None = None,
    executor=None,
    base: Base | None = None,
) -> tuple[Path, EncodeResult]:
    """Store -> ``.sbtf`` (and the encode result, with the error-vs-sparsity curves). Encoding
    inverts the float16-rounded dictionaries (:meth:`Ensemble.analysis`), which the archive
    stores as they are or, where that is smaller, coded at steps whose rounding adds at most 2 %
    of the discarded energy (:func:`sparsebtf.coding.column_steps`); the report measures what
    decodes. With a shared angular ``base`` (:mod:`sparsebtf.angular_base`) the coefficients
    code ``store`` less the base, within the budget less its bytes; errors are measured on the
    archive with the base against ``store``.

    >>> from sparsebtf.archive import Archive
    >>> arc = Archive(tiny_archive(tau=(20, 4, 4)))   # global allocation, in the bytes of 4 x (20 + 4 + 4) coefficients
    >>> sum(int(arc.counts[c].sum()) for c in "YUV") >= 4 * (20 + 4 + 4)
    True
    """
    check_ensembles(ensembles, (store.patch, store.patch, store.meta.n_light, store.meta.n_view))
    ens16 = {c: ensembles[c].rounded_float16() for c in CHANNELS}
    if domain is None or domain.name != params.domain:
        domain = domain_for(params.domain, store)
    if params.normalise and norm is None:
        norm = normalisation_stats(store, params.batch, domain)
    norm = norm if params.normalise else None
    if norm is not None and params.allocate == "global" and given_budget(params, store) is not None:
        check_room(given_budget(params, store), normalisation_bytes(store.meta.n_light, store.meta.n_view))
    analysis = {c: ens16[c].analysis() for c in CHANNELS}
    if params.target_psnr is not None:
        params = replace(params, target_mse=target_mse_of(params, store), target_psnr=None)
    coded = store
    if base is not None:
        if norm is not None or not domain.linear:
            raise ParameterError("a shared base needs the linear domain without normalisation")
        coded, params = ResidualStore(store.path, base), replace(params, reserved_bytes=base.nbytes)
        coded.before_batch = store.before_batch
    result = encode_store(
        coded, analysis, params, backend, norm, progress, checkpoint, cancelled, domain, executor, shipped=ens16
    )
    t0 = time.perf_counter()

    def write() -> Path:
        header = archive_header(store.meta, store.patch, params, ens16, encode_summary(store, result), domain)
        if settings is not None:  # what a trial of auto settings measured (sparsebtf.pipeline.choose_settings)
            header["settings"] = settings
        path = write_archive(out, header, ens16, result.channels, norm, tails=result.tails, base=base)
        return fit_deblock(path, coded, backend) if params.deblock else path

    path = write()
    target = params.target_mse
    for _ in range(CALIBRATION_STEPS if target is not None and result.allocation.target_met else 0):
        # The prediction leaves out the cross terms between channels, the rounding of the
        # coefficients and dictionary columns, padding and clamping: measure, and rescale the target by what the measurement says.
        from .decode import Decoder
        from .metrics import linear_mse

        actual = linear_mse(Decoder(path, backend), store)
        result.allocation.measured_mse = actual
        if abs(actual / params.target_mse - 1) <= CALIBRATION_TOLERANCE or actual <= 0:
            break
        target *= params.target_mse / actual
        reallocate(result, coded, params, norm, target)
        path = write()
    if params.target_pu2_psnr is not None:
        path = _search_pu2(params.target_pu2_psnr, result, store, params, norm, write, backend)
    if coded is not store:
        coded.close()
    result.write_seconds = time.perf_counter() - t0
    return path, result


def fit_deblock(path: Path, store: BTFStore, backend: Backend) -> Path:
    """Fit the archive's border filter to the original in the archive's coded channels
    (:func:`sparsebtf.deblock.fit`) and keep it in the header where it gains; the error figures
    measured after this include it.

    >>> from sparsebtf.archive import Archive
    >>> sorted(Archive(tiny_archive()).header.get("deblock", {"depth": 1}))[:1]
    ['depth']
    """
    from .decode import Decoder

    dec = Decoder(path, backend, clamp=False, deblock=False, base=False)
    domain = Domain.from_json(dec.archive.header.get("domain"))
    try:
        entry = fit(
            lambda ids: dec.channels(ids).swapaxes(0, 1),
            lambda ids: np.concatenate([store.read_patches(int(i), 1) for i in ids]),
            (store.rows, store.cols),
            store.patch,
            (store.meta.height, store.meta.width),
            to_channels=lambda rgb: channels_of(rgb, None, domain).swapaxes(0, 1),
        )
    finally:
        dec.close()
    return path if entry is None else rewrite_header(path, deblock=entry)


def _search_pu2(goal: float, result: EncodeResult, store: BTFStore, params: Params, norm, write, backend) -> Path:
    """PU2-PSNR is not additive over coefficients: bisect the allocation's MSE target (in log scale)
    on the measured PU2-PSNR of the written archive, keeping the largest target that meets
    ``goal`` (the smallest such archive); :data:`PU2_STEPS` bisections, each a full decode."""
    from .decode import Decoder
    from .metrics import evaluate

    full, rests = result.candidates
    weights, shape = channel_weights(norm), _allocation_shape(store, result)
    empty = allocate(full, rests, weights, *shape, budget=0).predicted_mse

    def measure(target: float | None) -> tuple[Path, float]:
        reallocate(result, store, params, norm, target)
        if target is None:  # every candidate
            result.channels, result.tails = full, rests
        path = write()
        return path, evaluate(Decoder(path, backend), store, pca=False)["pu2_psnr"]

    path, pu2 = measure(None)
    result.allocation = allocate(full, rests, weights, *shape, target_mse=0.0)  # every candidate
    if pu2 < goal or empty <= 0:
        result.allocation.target_met, result.allocation.measured_pu2_psnr = pu2 >= goal, pu2
        return path
    lo, hi = np.log(max(result.allocation.predicted_mse, empty * 1e-15)), np.log(empty)
    best = lo
    for _ in range(PU2_STEPS):
        mid = (lo + hi) / 2
        if measure(float(np.exp(mid)))[1] >= goal:
            lo = best = mid
        else:
            hi = mid
    path, pu2 = measure(float(np.exp(best)))
    result.allocation.target_met, result.allocation.measured_pu2_psnr = pu2 >= goal, pu2
    return path
