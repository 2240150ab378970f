"""One pipeline behind every door: ingest -> train -> encode -> archive (-> report).

The CLI, the service's workers, :mod:`sparsebtf.sweep` and the benchmarks build a
:class:`~sparsebtf.spec.Job` and call :func:`run`; none of them assembles the stages itself.
``checkpoint`` is a directory that makes a run resumable: the working store (reused once
complete), the trained ensemble (written atomically) and one file per encoded batch live there,
so a run killed at any point and started again with the same job and directory finishes with a
byte-identical archive.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import tempfile
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from . import defaults
from .angular_base import Base, ResidualStore, attach, fit_base, gathered
from .archive import normalisation_bytes
from .backends import Dispatch, get_backend
from .compress import EncodeResult, check_ensembles, compress, normalisation_stats
from .domain import DOMAINS, Domain, domain_for
from .ensemble import Ensemble, ensemble_settings, load_ensembles, save_ensembles
from .errors import BackendUnavailableError, ParameterError
from .pca import PCAResult, compress_pca, smallest_budget
from .spec import Job
from .store import BTFStore

#: Stages of each kind of job and the share of the job's progress each one takes.
STAGES: dict[str, tuple[tuple[str, float], ...]] = {
    "compress": (("ingest", 0.1), ("train", 0.1), ("encode", 0.7), ("report", 0.1)),
    "train": (("ingest", 0.2), ("train", 0.8)),
}


@dataclass
class Step:
    """What :func:`run` reports to its ``progress`` callback: the stage, its own progress
    (``done`` of ``total``), the whole job's fraction, an ETA of the stage, and the seconds each
    finished stage took."""

    stage: str
    done: float
    total: float
    fraction: float
    eta: float | None
    timings: dict[str, float]


@dataclass
class RunResult:
    """What a run produced: the archive or ensemble file, seconds per stage, per channel the
    training summary (None when an ensemble was given), the encode result and the report."""

    output: Path
    timings: dict[str, float]
    training: dict | None = None
    encode: EncodeResult | None = None
    report: dict | None = None
    fallbacks: dict[str, int] = field(default_factory=dict)
    pca: PCAResult | None = None  # the PCA codec's result, when the output is its .btf
    settings: dict | None = None  # auto normalise / domain: what the trial measured and chose
    codecs: dict | None = None  # codec auto: both codecs' measured figures and the choice
    executor: dict | None = None  # a Dask run: the scheduler, its workers and what the tasks moved


class _Tracker:
    """Turns stage progress into :class:`Step` calls and times each stage."""

    def __init__(self, kind: str, progress: Callable[[Step], None] | None, cancelled: Callable[[], bool] | None):
        self.stages, self.progress, self.cancelled = dict(STAGES[kind]), progress, cancelled
        self.timings: dict[str, float] = {}
        self.stage, self.t0 = "", 0.0

    def begin(self, stage: str) -> None:
        self.stage, self.t0 = stage, time.perf_counter()
        self(0, 1)

    def spent(self) -> float:
        """Seconds in the current stage so far."""
        return time.perf_counter() - self.t0

    def end(self) -> None:
        self.timings[self.stage] = self.timings.get(self.stage, 0.0) + self.spent()
        self(1, 1)

    def check(self) -> None:
        if self.cancelled is not None and self.cancelled():
            raise InterruptedError(f"job cancelled{f' during {self.stage}' if self.stage else ''}")

    def __call__(self, done: float, total: float) -> None:
        """Report progress; every report is also a cancel check."""
        self.check()
        if self.progress is None:
            return
        frac = done / total if total else 1.0
        names = list(self.stages)
        start = sum(self.stages[s] for s in names[: names.index(self.stage)])
        spent = time.perf_counter() - self.t0
        eta = spent * (1 - frac) / frac if 0 < frac < 1 else None
        self.progress(Step(self.stage, done, total, start + self.stages[self.stage] * frac, eta, dict(self.timings)))


@contextlib.contextmanager
def _workspace(checkpoint: str | Path | None, workdir: str | None) -> Iterator[Path]:
    """The checkpoint directory, or a temporary one removed afterwards."""
    if checkpoint is not None:
        path = Path(checkpoint)
        path.mkdir(parents=True, exist_ok=True)
        yield path
        return
    tmp = tempfile.mkdtemp(prefix="sbtf-run-", dir=workdir)
    try:
        yield Path(tmp)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def open_executor(scheduler: str | None):
    """The executor of a job's ``scheduler``: None (this process) or a
    :class:`~sparsebtf.cluster.DaskExecutor`, as a context manager.

    >>> with open_executor(None) as ex:
    ...     ex is None
    True
    """
    if scheduler is None:
        return contextlib.nullcontext(None)
    try:
        from .cluster import DaskExecutor
    except ImportError as err:
        raise BackendUnavailableError(
            f"scheduler = {scheduler}: Dask is not installed ({err.name}); pip install 'sparsebtf[dask]'"
        ) from None
    return DaskExecutor(scheduler)


def source_meta(path: str | Path):
    """The :class:`~sparsebtf.btf.BTFMeta` of a BTF file or working store, from its header alone.

    >>> source_meta(write(tiny, tmp / "m.npy")).n_light
    4
    """
    from .formats import open_source

    src = open_source(path)
    try:
        return src.meta
    finally:
        src.close()


def data_point(path: str | Path, patch: int) -> tuple[int, int, int, int]:
    """(P, P, L, V): a data point of a BTF file or working store, from its header alone.

    >>> data_point(write(tiny, tmp / "m.npy"), 3)
    (3, 3, 4, 4)
    """
    m = source_meta(path)
    return patch, patch, m.n_light, m.n_view


def working_store(
    path: str | Path, patch: int, where: Path, progress: Callable[[int, int], None] | None = None
) -> BTFStore:
    """The working store of ``path``: the store itself when ``path`` is one, else the complete
    store already at ``where``, else a fresh ingest to ``where``.

    >>> st = working_store(write(tiny, tmp / "m.npy"), 3, tmp / "store")   # tiny: 6 x 6 texels
    >>> st.n_patches, st.patch
    (4, 3)
    """
    from .formats import detect, open_source
    from .store import ingest

    if detect(path).name == "store":
        st = BTFStore(path)
        if st.patch != patch:
            st.close()
            raise ParameterError(f"patch = {patch}: the store {Path(path).name} uses {st.patch} x {st.patch} patches")
        return st
    if (where / "meta.json").exists():
        st = BTFStore(where)
        if st.complete and st.patch == patch:
            return st
        st.close()
    shutil.rmtree(where, ignore_errors=True)
    src = open_source(path)
    try:
        return ingest(src, where, patch, progress)
    finally:
        src.close()


def train_ensembles(
    job: Job,
    stores: list[BTFStore],
    backend: Dispatch,
    progress: Callable[[int, int], None] | None = None,
    norms: list[np.ndarray] | None = None,
    domains: list[Domain] | None = None,
    check: Callable[[], None] | None = None,
    workdir: Path | None = None,
    executor=None,
) -> tuple[dict[str, Ensemble], dict]:
    """Algorithm 1 per channel on a seeded sample of the stores' patches, in the job's domain and
    normalised as they will be encoded; returns the ensembles and a summary per channel.

    With ``workdir`` the sampled points go to one training set per channel there, read back a
    batch at a time by every update (memory set by the batch, not the sample), and each
    channel's training checkpoints after every update: a killed run resumes where it stopped.
    ``check`` runs after every training batch (a cancel raises from it). ``job.time_budget``
    covers sampling and all three channels: each channel gets an even share of what is left.
    An ``executor`` computes each update's batch sums on a cluster (:mod:`sparsebtf.cluster`).

    >>> job = Job.from_json({"kind": "train", "inputs": ["-"], "dictionaries": 2, "samples": 2, "max_outer": 1,
    ...                      "train_sparsity": [8], "domain": "linear"})
    >>> with tiny_store() as st:
    ...     ens, info = train_ensembles(job, [st], get_backend("numpy"))
    >>> ens["Y"].k, info["Y"]["iterations"]
    (2, 2)
    """
    from .train import point_reader, sample_indices, train
    from .trainset import PointArray, PointFile, write_points

    t0 = time.perf_counter()
    domains = domains or [domain_for(job.domain, st) for st in stores]
    normalise = job.normalise == "on"
    if normalise and norms is None:
        norms = [normalisation_stats(st, job.batch, d) for st, d in zip(stores, domains)]
    picks = sample_indices(stores, job.samples, job.seed, job.samples_per_material)
    point = point_reader(stores, picks, norms if normalise else None, domains)
    dims = (stores[0].patch, stores[0].patch, stores[0].meta.n_light, stores[0].meta.n_view)
    if workdir is not None:
        files = write_points([workdir / f"points-{c}.npy" for c in "YUV"], len(picks), dims, point)
        sets = [PointFile(f) for f in files]
    else:
        x = np.stack([point(i) for i in range(len(picks))], axis=1)
        sets = [PointArray(xc) for xc in x]
    ens, info, spent = {}, {}, time.perf_counter() - t0
    for ci, (c, pts) in enumerate(zip("YUV", sets)):
        cfg = job.train_config(c, int(np.prod(dims)))
        if job.time_budget is not None:
            cfg.time_budget = max(0.0, job.time_budget - spent) / (3 - ci)
        steps = cfg.max_outer

        def step(rec: dict, ci: int = ci, steps: int = steps) -> None:
            if progress is not None:
                progress(ci * steps + min(rec["outer"] + 1, steps), 3 * steps)

        ckpt = workdir / f"train-{c}.npz" if workdir is not None else None
        res = train(pts, cfg, backend, progress=step, check=check, checkpoint=ckpt, executor=executor)
        spent += res.seconds
        ens[c] = res.ensemble
        info[c] = {
            "stopped": res.stopped,
            "iterations": len(res.trace),
            "points": pts.n,
            "seconds": res.seconds,
            "sparsity": cfg.sparsity,
            "objective": res.trace[-1]["objective"] if res.trace else None,
            "cluster_sizes": np.bincount(res.memberships.argmax(1), minlength=cfg.k).tolist(),
            "trace": res.trace,
        }
    for st in sets:
        if isinstance(st, PointFile):
            st.close()
    return ens, info


def _save_atomic(path: Path, ens: dict[str, Ensemble], dtype: str = "float32", settings: dict | None = None) -> None:
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as f:
        save_ensembles(f, ens, dtype, settings)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def run(
    job: Job,
    progress: Callable[[Step], None] | None = None,
    checkpoint: str | Path | None = None,
    cancelled: Callable[[], bool] | None = None,
    backend: Dispatch | None = None,
    executor=None,
) -> RunResult:
    """Run a compress or a train job end to end.

    ``progress`` gets a :class:`Step` at each stage boundary and batch; ``checkpoint`` (a
    directory) makes the run resumable; ``cancelled`` is polled between stages and batches, and a
    True ends the run with :class:`InterruptedError`. ``backend`` overrides ``job.backend``, and
    ``executor`` (an open :class:`~sparsebtf.cluster.DaskExecutor`, kept open) ``job.scheduler``.

    >>> path = write(tiny, tmp / "m.npy")   # tiny: a 6 x 6 synthetic fabric
    >>> job = Job.from_json({"inputs": [str(path)], "output": str(tmp / "m.sbtf"), "tau": [20, 4, 4], "patch": 3,
    ...                      "dictionaries": 2, "samples": 2, "max_outer": 1, "max_inner": 1, "backend": "numpy"})
    >>> res = run(job)
    >>> res.output.name, sorted(res.timings)
    ('m.sbtf', ['encode', 'ingest', 'train'])
    """
    tracker = _Tracker(job.kind, progress, cancelled)
    metas = [source_meta(p) for p in job.inputs]
    dims = [(job.patch, job.patch, m.n_light, m.n_view) for m in metas]
    for d in dims:
        job.check_data(int(np.prod(d)))
    if metas:  # before ingest: a budget that cannot hold a normalisation table
        job.check_table(metas[0].n_light, metas[0].n_view, metas[0].height, metas[0].width)
    if len(set(dims)) > 1:
        raise ParameterError(f"inputs = {list(job.inputs)}: their data points differ ({', '.join(map(str, dims))})")
    given = load_ensembles(job.ensemble) if job.kind == "compress" and job.ensemble is not None else None
    if given is not None:
        check_ensembles(given, dims[0])
    backend = backend or get_backend(job.backend)
    before = dict(backend.fallbacks)
    with _workspace(checkpoint, job.workdir) as ws, contextlib.ExitStack() as stack:
        if executor is None:
            executor = stack.enter_context(open_executor(job.scheduler))
        tracker.begin("ingest")
        stores = []
        for i, path in enumerate(job.inputs):
            st = working_store(
                path,
                job.patch,
                ws / ("store" if len(job.inputs) == 1 else f"store-{i}"),
                lambda a, b, i=i: tracker(i * b + a, len(job.inputs) * b),
            )
            stack.callback(st.close)
            st.before_batch = tracker.check
            stores.append(st)
        tracker.end()
        if job.kind == "compress" and job.codec == "pca":
            tracker.begin("train")  # nothing to train: the factors are the data's own
            tracker.end()
            tracker.begin("encode")
            budget, target = pca_budget(job, stores[0])
            pca = compress_pca(stores[0], job.output, budget, target, job.seed, tracker)
            tracker.end()
            return _finish(job, stores[0], RunResult(Path(job.output), tracker.timings, pca=pca), tracker, backend)
        tracker.begin("train")
        job, settings = choose_settings(job, stores, backend, ws, cancelled)
        domains = [domain_for(job.domain, st) for st in stores]
        norms = (
            [normalisation_stats(st, job.batch, d) for st, d in zip(stores, domains)] if job.normalise == "on" else None
        )
        bases = shared_bases(job, stores, domains[0], ws)
        base = bases[0]
        coded = [st if b is None else ResidualStore(st.path, b) for st, b in zip(stores, bases)]
        for st, b in zip(coded, bases):
            if b is not None:
                stack.callback(st.close)
                st.before_batch = tracker.check
        ens, training = (
            (given, None)
            if given is not None
            else _ensembles(job, coded, backend, ws, tracker, norms, domains, executor)
        )
        tracker.end()
        if job.kind == "train":
            out = Path(job.output)
            # The base each input was trained less (none: the ensemble codes whole patches and a
            # compress with it may still compare bases).
            recorded = {"normalise": job.normalise, "domain": job.domain, **({"base": job.base} if base else {})}
            _save_atomic(out, ens, "float16" if job.float16 else "float32", recorded)
            res = RunResult(out, tracker.timings, training, fallbacks=_delta(backend, before), settings=settings)
            res.executor = executor.info() if executor is not None else None
            return res
        tracker.begin("encode")
        auto = job.codec == "auto"
        out, result = compress(
            stores[0],
            Path(job.output).with_name(Path(job.output).name + ".sbtf-trial") if auto else job.output,
            ens,
            replace(job.params(), table_in_preset=settings is not None and settings.get("compared_normalise", False)),
            backend,
            (lambda a, b: tracker(0.8 * a / b, 1)) if auto else tracker,
            ws / "batches",
            cancelled,
            norm=norms[0] if norms else None,
            domain=domains[0],
            settings=settings,
            executor=executor,
            base=base,
        )
        res = RunResult(Path(out), tracker.timings, training, result, fallbacks=_delta(backend, before))
        res.settings = settings
        res.executor = executor.info() if executor is not None else None
        if auto:
            _choose_codec(job, stores[0], res, backend, lambda a, b: tracker(0.8 + 0.2 * a / b, 1))
        tracker.end()
        res = _finish(job, stores[0], res, tracker, backend)
        shutil.rmtree(ws / "batches", ignore_errors=True)
        return res


def fitted_base(store: BTFStore, components: int, seed: int, ws: Path, name: str = "base") -> Base:
    """The store's base of ``components`` (or its first of more, fitted for the trial of auto
    settings), kept in the run's workspace ``ws`` as ``name``.npz: one fit serves the trial and
    the encode, and a resumed run the same base.

    >>> with tiny_store() as st:
    ...     three, one = fitted_base(st, 3, 0, tmp), fitted_base(st, 1, 0, tmp)   # the second: read back
    >>> bool(np.array_equal(one.angular, three.angular[:, :1])), (tmp / "base.npz").exists()
    (True, True)
    """
    saved = ws / f"{name}.npz"
    if saved.exists():
        have = Base.load(saved)
        if have.n >= components:
            return have.top(components)  # type: ignore[return-value]
    base = fit_base(store, components, seed)
    base.save(saved)  # type: ignore[union-attr]
    return base  # type: ignore[return-value]


def shared_bases(job: Job, stores: list[BTFStore], domain: Domain, ws: Path) -> list[Base | None]:
    """Per input, the shared angular base its residual is coded or trained against
    (:mod:`sparsebtf.angular_base`): ``job.base`` components of its own where the settings allow
    one (linear domain, no normalisation), else None.

    >>> job = Job.from_json({"inputs": ["-"], "output": "o.sbtf", "base": 2, "normalise": "off", "domain": "linear"})
    >>> with tiny_store() as st:
    ...     [b.n for b in shared_bases(job, [st], Domain(), tmp)]
    [2]
    """
    usable = isinstance(job.base, int) and job.base > 0 and job.normalise != "on" and domain.linear
    if not usable:
        return [None] * len(stores)
    return fitted_bases(stores, job.base, job.seed, ws)  # type: ignore[arg-type,return-value]


def fitted_bases(stores: list[BTFStore], components: int, seed: int, ws: Path) -> list[Base]:
    """Per input, its :func:`fitted_base` (one file each in ``ws``: the trial's fit is the encode's
    or the training's).

    >>> with tiny_store() as st:
    ...     bases = fitted_bases([st, st], 2, 0, tmp)
    >>> [b.n for b in bases], sorted(p.name for p in tmp.glob("base*.npz"))
    ([2, 2], ['base-1.npz', 'base.npz'])
    """
    return [fitted_base(st, components, seed, ws, "base" if i == 0 else f"base-{i}") for i, st in enumerate(stores)]


def choose_settings(
    job: Job, stores: list[BTFStore], backend: Dispatch, ws: Path, cancelled: Callable[[], bool] | None = None
) -> tuple[Job, dict | None]:
    """The job with ``normalise`` and ``domain`` resolved: an ``auto`` one is chosen by a trial -
    :data:`~sparsebtf.defaults.TRIAL_PATCHES` seeded patches encoded (after one training step
    of :data:`~sparsebtf.defaults.TRIAL_DICTIONARIES` dictionaries on them, or with the job's
    ensemble) in every candidate setting at the same storage (the job's budget or the first
    candidate's payload; a normalised candidate's share of the normalisation table included, and
    the candidate not run when that share leaves no room), the one with the lowest linear MSE kept (the highest PU2-PSNR when the job targets it).
    ``base`` = auto is chosen alike: without normalisation in the linear domain each of
    :data:`~sparsebtf.defaults.BASE_CANDIDATES` is a candidate: the sampled patches less their
    input's base (:func:`fitted_bases`, once on each whole input, and reused by the encode or the
    training), charged their share of its bytes, measured with the base added back. A compress
    job with a given ensemble so measures whether its whole-patch dictionaries gain from a base;
    a train job (and a compress job that trains), whose trial trains on the residual, whether
    residual dictionaries gain. The
    measurements are returned (and kept in ``ws``, so a resumed run chooses the same). An
    ensemble trained by sparsebtf records its settings; a job using it takes those instead.

    >>> job = Job.from_json({"inputs": ["-"], "tau": [20, 4, 4], "patch": 3, "dictionaries": 2, "backend": "numpy"})
    >>> with tiny_store() as st:
    ...     job2, info = choose_settings(job, [st], get_backend("numpy"), tmp)
    >>> (job2.normalise, job2.domain, job2.base) == tuple(info["chosen"].values()), len(info["trial"])
    (True, 8)
    """

    from .decode import Decoder
    from .metrics import evaluate

    if job.codec == "pca":  # the PCA codec has no dictionaries to normalise for
        return replace(job, normalise="off", domain="linear"), None
    trained = ensemble_settings(job.ensemble) if job.ensemble is not None else None
    if trained is not None:  # dictionaries trained for given settings: encode as they were trained
        job = replace(job, **{k: v for k, v in trained.items() if getattr(job, k) == "auto"})
    m = stores[0].meta
    job.check_table(m.n_light, m.n_view, m.height, m.width)  # an ensemble's settings may have set normalise on
    norms = ("off", "on") if job.normalise == "auto" else (job.normalise,)
    linear_only = job.target_mse is not None or job.target_psnr is not None  # absolute targets: linear
    doms = (("linear",) if linear_only else DOMAINS) if job.domain == "auto" else (job.domain,)
    # base = auto: measured for a compress job (with a given ensemble too: the trial codes with
    # it, so whether whole-patch dictionaries gain from a base is measured) and for a train job
    # (whose trial trains on the residual, so whether residual dictionaries gain is measured).
    bases = (job.base,) if isinstance(job.base, int) else defaults.BASE_CANDIDATES
    # A shared base only in the linear domain without normalisation (sparsebtf.angular_base).
    cands = [(n, d, b) for n in norms for d in doms for b in (bases if (n, d) == ("off", "linear") else (0,))]
    if len(cands) == 1:
        return replace(job, normalise=cands[0][0], domain=cands[0][1], base=cands[0][2]), None
    saved = ws / "settings.json"
    if saved.exists():
        info = json.loads(saved.read_text())
        return replace(job, **info["chosen"]), info
    trial, picks = _trial_store(stores, ws / "trial", job.patch, job.seed)
    most = max(b for *_, b in cands)  # one base per input for every candidate: its components are nested
    fulls = fitted_bases(stores, most, job.seed, ws) if most else []
    share = trial.n_patches / sum(st.n_patches for st in stores)
    objective = "pu2_psnr" if job.target_pu2_psnr is not None else "mse"
    table = normalisation_bytes(trial.meta.n_light, trial.meta.n_view)
    tau = tuple(job.training_tau(c, trial.patch_values) for c in "YUV")
    # Every candidate at the same storage: the job's budget scaled to the trial, or the first
    # candidate's payload. A normalised candidate's share of its table is part of that storage
    # wherever the real archive's is (a budget, or normalisation chosen here); the archive then
    # charges the trial store's whole table, so that is added back.
    given = None if job.budget_bytes is None else job.budget_bytes * share
    if job.bits_per_texel is not None:
        given = job.bits_per_texel * trial.meta.height * trial.meta.width / 8
    charged = given is not None or len(norms) > 1
    room, rows = given, []
    for n, d, b in cands:
        budget = {}
        # A base candidate: the sampled patches less their input's base (fitted on the whole
        # input), a share of the bases' bytes charged; the bases are added to the trial's archive after.
        parts = [f.top(b) for f in fulls] if b else []
        if parts:
            residuals = [ResidualStore(st.path, p) for st, p in zip(stores, parts)]
            coded = _trial_store(residuals, ws / "trial" / "base", job.patch, job.seed)[0]  # the same picks
            for r in residuals:
                r.close()
        else:
            coded = trial
        charge = share * table if n == "on" and charged else share * sum(p.nbytes for p in parts)
        if room is not None and job.params().allocate == "global":
            if room < charge:
                rows.append({"normalise": n, "domain": d, "base": b, "mse": None, "pu2_psnr": None, "bytes": None})
                continue
            payload = max(1, int(room - charge))
            budget = {"budget_bytes": payload + (table if n == "on" else 0), "bits_per_texel": None}
        trial_job = replace(
            job,
            kind="compress",
            preset=None,
            tau=tau,
            inputs=(str(coded.path),),
            output=str(ws / "trial" / f"{n}-{d}-{b}.sbtf"),
            report=None,
            normalise=n,
            domain=d,
            base=0,
            deblock="off",  # its patches are not neighbours
            codec="sparsebtf",
            scheduler=None,  # a trial of a few patches: not worth a cluster
            samples=min(job.samples, trial.n_patches),
            dictionaries=min(job.dictionaries, defaults.TRIAL_DICTIONARIES),
            max_outer=1,
            max_inner=1,
            time_budget=None,
            target_mse=None,
            target_psnr=None,
            target_pu2_psnr=None,
            **budget,
        )
        try:
            out = run(trial_job, cancelled=cancelled, backend=backend).output
        except ParameterError:  # a base that leaves the trial's budget no room for its tables
            if not b:
                raise
            rows.append({"normalise": n, "domain": d, "base": b, "mse": None, "pu2_psnr": None, "bytes": None})
            continue
        finally:
            if coded is not trial:
                coded.close()
        dec = Decoder(out, backend)
        payload = dec.archive.storage()["allocated_bytes"]
        if parts:
            dec.close()
            dec = Decoder(attach(out, gathered(parts, picks, job.patch, [st.cols for st in stores])), backend)
        ev = evaluate(dec, trial, pca=False)
        room = payload if room is None else room
        spent = payload + (charge if n == "on" and charged or parts else 0)
        rows.append(
            {"normalise": n, "domain": d, "base": b, "mse": ev["mse"], "pu2_psnr": ev["pu2_psnr"], "bytes": spent}
        )
    rows_run = [r for r in rows if r["mse"] is not None]
    best = min(rows_run, key=lambda r: r["mse"]) if objective == "mse" else max(rows_run, key=lambda r: r["pu2_psnr"])
    info = {
        "chosen": {k: best[k] for k in ("normalise", "domain", "base")},
        "objective": objective,
        "compared_normalise": len(norms) > 1,  # so the preset's storage holds the table (see Params)
        "patches": trial.n_patches,
        "trial": rows,
    }
    trial.close()
    shutil.rmtree(ws / "trial", ignore_errors=True)
    saved.write_text(json.dumps(info))
    return replace(job, **info["chosen"]), info


def _trial_store(stores: list[BTFStore], where: Path, patch: int, seed: int) -> tuple[BTFStore, list[tuple[int, int]]]:
    """A store of seeded sampled patches of ``stores``, side by side in one patch row, and which
    (store, patch) each one is."""
    from .btf import BTFMeta

    rng = np.random.default_rng(seed)
    pool = [(si, p) for si, st in enumerate(stores) for p in range(st.n_patches)]
    n = min(defaults.TRIAL_PATCHES, len(pool))
    picks = sorted(rng.choice(len(pool), size=n, replace=False).tolist())
    m = stores[0].meta
    shutil.rmtree(where, ignore_errors=True)
    trial = BTFStore.create(where, BTFMeta(patch, n * patch, m.light, m.view), patch)
    for i, k in enumerate(picks):
        si, p = pool[k]
        trial.write_patches(i, stores[si].read_patches(p, 1))
    trial._mark_complete()
    return trial, [pool[k] for k in picks]


def pca_budget(job: Job, store: BTFStore) -> tuple[int | None, float | None]:
    """The PCA codec's (factor bytes, target MSE): the job's budget or target, else what the
    preset's SparseBTF archive spends on coefficients (its dictionaries' used columns come on top,
    known only after encoding; ``codec auto`` compares at the archive's measured size), and at
    least the smallest file the codec writes: a preset is not a budget the user set.

    >>> with tiny_store() as st:
    ...     pca_budget(Job.from_json({"inputs": ["-"], "codec": "pca", "bits_per_texel": 8}), st)
    (36, None)
    """
    from .archive import coefficient_bytes
    from .compress import target_mse_of

    target = target_mse_of(job.params(), store)
    if target is not None:
        return None, target
    m = store.meta
    if job.budget_bytes is not None:
        return job.budget_bytes, None
    if job.bits_per_texel is not None:
        return int(job.bits_per_texel * m.height * m.width / 8), None
    dims = (store.patch, store.patch, m.n_light, m.n_view)
    return max(coefficient_bytes(store.n_patches, dims, job.tau_resolved), smallest_budget(store)), None


def _choose_codec(job: Job, store: BTFStore, res: RunResult, backend: Dispatch, progress) -> None:
    """Codec auto: the PCA codec at the SparseBTF archive's storage (or at the job's target);
    the lower measured MSE wins (with a target: the smaller file that meets it). The winner is
    moved to the job's output, the other removed; ``res`` describes the winner."""
    from .compress import target_mse_of
    from .decode import Decoder, FactorDecoder
    from .metrics import linear_mse

    trial, out = res.output, Path(job.output)
    dec = Decoder(trial, backend)
    storage = dec.storage()
    sparse = {"mse": linear_mse(dec, store), "total_bytes": storage["total_bytes"]}
    dec.close()
    spent = storage["payload_bytes"] + storage["scales_bytes"] + storage["normalisation_bytes"]
    target = target_mse_of(job.params(), store)
    pca_out = out.with_name(out.name + ".btf-trial")
    pca, figures = None, {"sparsebtf": sparse}
    try:
        pca = compress_pca(store, pca_out, None if target else spent, target, job.seed, progress)
        figures["pca"] = {"mse": pca.measured_mse, "total_bytes": FactorDecoder(pca_out).storage()["total_bytes"]}
    except ParameterError as err:  # too small a budget for one component per channel
        figures["pca"] = {"error": str(err)}
    if target is None:
        rule = f"lower measured MSE at {spent} bytes of payload"
        wins = pca is not None and pca.measured_mse < sparse["mse"]
    else:
        rule = f"smaller file meeting MSE {target:.4g} (else lower MSE)"
        met = {k: v["mse"] <= target for k, v in figures.items() if "mse" in v}
        if pca is not None and met["pca"] and met["sparsebtf"]:
            wins = figures["pca"]["total_bytes"] < sparse["total_bytes"]
        else:
            wins = pca is not None and (met["pca"] or (not met["sparsebtf"] and pca.measured_mse < sparse["mse"]))
    os.replace(pca_out if wins else trial, out)
    (trial if wins else pca_out).unlink(missing_ok=True)
    res.output, res.codecs = out, {"chosen": "pca" if wins else "sparsebtf", "rule": rule, **figures}
    if wins:
        res.pca, res.encode = pca, None


def _finish(job: Job, store: BTFStore, res: RunResult, tracker: _Tracker, backend: Dispatch) -> RunResult:
    """The report, when the job asks for one."""
    if job.report is not None:
        from .report import build_report, write_report

        tracker.begin("report")
        res.report = build_report(job, res, store, tracker.timings, backend)
        # The measurement's own time (its passes over the input), which a large BTF with the PCA
        # baseline spends more on than on its encode, in the report it measured.
        res.report["timings"]["report"] = tracker.spent()
        write_report(res.report, job.report)
        tracker.end()
    return res


def _delta(backend: Dispatch, before: dict[str, int]) -> dict[str, int]:
    return {op: n - before.get(op, 0) for op, n in backend.fallbacks.items() if n - before.get(op, 0)}


def _ensembles(
    job: Job,
    stores: list[BTFStore],
    backend: Dispatch,
    ws: Path,
    tracker: _Tracker,
    norms: list[np.ndarray] | None,
    domains: list[Domain],
    executor=None,
) -> tuple[dict[str, Ensemble], dict | None]:
    """The ensemble a killed run already trained, or a new one."""
    saved, summary = ws / "ensemble.sbens", ws / "training.json"
    if saved.exists() and summary.exists():
        return load_ensembles(saved), json.loads(summary.read_text())

    ens, info = train_ensembles(job, stores, backend, tracker, norms, domains, tracker.check, ws, executor)
    summary.write_text(json.dumps(info, default=float))
    _save_atomic(saved, ens)
    return ens, info
