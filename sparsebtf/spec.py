"""The job specification: every option of a compress or a train job, with its default, its help
text and its validation, written once.

The CLI builds its flags from :data:`OPTIONS` (:func:`add_arguments`), the HTTP API its request
schema (:func:`json_schema`); both parse through :meth:`Job.from_json`, so they accept and refuse
the same things with the same messages. :func:`sparsebtf.pipeline.run` takes the result.

>>> job = Job.from_json({"kind": "compress", "inputs": ["m.btf"], "output": "m.sbtf", "preset": 16})
>>> job.tau_resolved, job.eps
((308, 32, 32), 1e-05)
>>> Job.from_json({"kind": "compress", "inputs": ["m.btf"], "output": "m.sbtf", "eps": "abc"})
Traceback (most recent call last):
...
sparsebtf.errors.ParameterError: eps = abc: expected a number
"""

from __future__ import annotations

import math
import os
import re
from collections.abc import Iterable
from dataclasses import dataclass, field, fields, replace
from typing import Any

from . import defaults
from .allocation import budget_of, check_room
from .archive import CHANNELS, PATCH_TABLE_BYTES, normalisation_bytes
from .compress import Params
from .domain import DOMAINS, LOG_OFFSETS
from .errors import ParameterError
from .train import TrainConfig

KINDS = ("compress", "train")
BACKENDS = ("numpy", "opencl", "auto")
_INT = re.compile(r"[+-]?\d{1,19}")


@dataclass(frozen=True)
class Option:
    """One job option: how it is parsed (``type``: int, float, bool, str, choice, ints), its
    bounds, which job kinds take it, and whether the HTTP body may set it (``http``)."""

    type: str
    help: str
    lo: float | None = None
    hi: float | None = None
    choices: tuple = ()
    lengths: tuple[int, ...] = ()  # ints: allowed counts of values (1 = the same for Y, U, V)
    kinds: tuple[str, ...] = KINDS
    http: bool = True
    flags: tuple[str, ...] = ()  # extra CLI spellings
    bools: tuple[str, ...] = ()  # choice: the values false and true stand for (and a bare CLI flag means true)
    words: tuple[str, ...] = ()  # int: words it takes besides integers (``auto``)


def _opt(default: Any, type: str, help: str, **kw: Any) -> Any:
    return field(default=default, metadata={"option": Option(type, help, **kw)})


COMPRESS = ("compress",)
TRAIN = ("train",)


@dataclass(frozen=True)
class Job:
    """A compress job (one input BTF -> one ``.sbtf``) or a train job (BTFs -> one ``.sbens``).

    ``inputs``, ``output``, ``report`` and ``workdir`` are paths the door supplies (the CLI from
    its arguments, the service from its data directory); every other field is an option of
    :data:`OPTIONS`. Build one with :meth:`from_json`, which validates; the constructor does not.
    """

    kind: str = "compress"
    inputs: tuple[str, ...] = ()
    output: str = ""
    report: str | None = None  # compress: write the error report (JSON and PNG) here
    workdir: str | None = None  # where a temporary working store goes
    codec: str = _opt(
        defaults.CODEC,
        "choice",
        "sparsebtf: the ensemble codec (.sbtf, random access per patch); pca: per RGB channel a truncated SVD "
        "of the (view, light) x texel matrix, written as a UBO2014 DFMF .btf (btflib, btf-extractor); "
        "auto: both at the same storage (or target), the one with the lower measured error (or the smaller "
        "file) kept, both errors in the report",
        choices=defaults.CODECS,
        kinds=COMPRESS,
    )
    preset: int | None = _opt(
        None,
        "int",
        f"SparseBTF(n) preset (default {defaults.PRESET} unless tau is given)",
        choices=tuple(defaults.PRESETS),
        kinds=COMPRESS,
    )
    tau: tuple[int, ...] | None = _opt(
        None,
        "ints",
        "coefficient caps: one value, or three (Y, U, V); instead of a preset",
        lo=1,
        lengths=(1, 3),
        kinds=COMPRESS,
    )
    eps: float = _opt(defaults.EPS, "float", "per-element MSE target", lo=0.0, kinds=COMPRESS)
    allocate: str | None = _opt(
        None,
        "choice",
        "global (default): each patch's dictionary chosen by Algorithm 2, every coefficient chosen over "
        "the whole BTF by error reduction per byte (its own bytes and those of the dictionary columns it "
        "needs), within a budget (default the preset's storage) or a target; patch: each patch keeps coefficients until eps or tau (the paper)",
        choices=("patch", "global"),
        kinds=COMPRESS,
    )
    budget_bytes: int | None = _opt(
        None,
        "int",
        "global allocation: the archive's bytes but its JSON header: the entropy-coded coefficients (about "
        "1.7 bytes each), the dictionary columns they use (entropy-coded too), 17 bytes a patch and channel and, when "
        "normalised, the normalisation table (24 bytes per angular image)",
        lo=1,
        hi=2**62,
        kinds=COMPRESS,
    )
    bits_per_texel: float | None = _opt(
        None, "float", "global allocation: payload bits per texel (as --budget-bytes)", lo=1e-6, hi=1e9, kinds=COMPRESS
    )
    target_mse: float | None = _opt(
        None,
        "float",
        "global allocation: the smallest archive whose linear-RGB MSE meets this (measured and calibrated)",
        lo=1e-30,
        hi=1e30,
        kinds=COMPRESS,
    )
    target_psnr: float | None = _opt(
        None,
        "float",
        "global allocation: the smallest archive whose PSNR (dB, peak: the input's largest sample) meets this",
        lo=1.0,
        hi=300.0,
        kinds=COMPRESS,
    )
    target_pu2_psnr: float | None = _opt(
        None,
        "float",
        "global allocation: the smallest archive whose PU2-PSNR (dB) meets this, found by a measured "
        "bisection (about 10 decodes of the whole BTF)",
        lo=1.0,
        hi=300.0,
        kinds=COMPRESS,
    )
    normalise: str = _opt(
        defaults.NORMALISE,
        "choice",
        "per-angular-image mean/std normalisation (training on normalised patches too): on, off, or auto "
        "(chosen by a trial on a few sampled patches; true/false and a bare --normalise mean on/off)",
        choices=("auto", "on", "off"),
        bools=("off", "on"),
    )
    domain: str = _opt(
        defaults.DOMAIN,
        "choice",
        "what the dictionaries encode: linear YUV (the paper; minimises absolute error), log: "
        "log-luminance with luminance-relative chroma (relative error down to 1e-7 of white, shadows as highlights; "
        "PU2-PSNR), log-display: the same down to 1e-2 of white (a display's black; absolute below), "
        "or auto (chosen by a trial on a few sampled patches)",
        choices=(*DOMAINS, "auto"),
    )
    deblock: str = _opt(
        defaults.DEBLOCK,
        "choice",
        "a decode-side filter of the patch borders with weights fitted to the input at encoding "
        "(least squares on sampled blocks; kept only where it lowers their error): on or off",
        choices=("on", "off"),
        bools=("off", "on"),
        kinds=COMPRESS,
    )
    screen: int = _opt(
        defaults.SCREEN,
        "int",
        "faster encoding: rank each patch's dictionaries by a cheap rank-"
        f"{defaults.SCREEN_RANK} estimate and project it exactly on the best N only; 0 (the default): "
        "on all of them, Algorithm 2 as written. 1 or 2 encode about 2.3x or 1.6x faster and may pick "
        "a slightly worse dictionary for a few patches (measured in BENCHMARKS.md)",
        lo=0,
        hi=256,
        kinds=COMPRESS,
    )
    base: int | str = _opt(
        defaults.BASE,
        "int",
        "components of a shared angular base, stored once (an angular image and a weight per texel each, "
        "chosen over Y, U and V by energy, out of the same budget); the dictionaries code what is left. "
        f"0: none (the paper); auto: {', '.join(map(str, defaults.BASE_CANDIDATES))} compared by the trial of "
        "auto settings at equal storage (a train job's trial trains on what is left, so it measures "
        "whether residual dictionaries gain). Training with N: "
        "the dictionaries learn what is left of each input less its own N-component base, and the "
        "ensemble records N, so a compress with it takes N too. Only in the linear domain without normalisation",
        lo=0,
        hi=defaults.MAX_BASE,
        words=("auto",),
    )
    ensemble: str | None = _opt(
        None,
        "str",
        "dictionaries to encode with (CLI: a .sbens file; HTTP: a registered name); without one the job trains first",
        kinds=COMPRESS,
    )
    backend: str | None = _opt(
        None, "choice", "compute backend (default: SPARSEBTF_BACKEND, else the best available)", choices=BACKENDS
    )
    scheduler: str | None = _opt(
        None,
        "str",
        "where the batches run: tcp://HOST:PORT (a Dask scheduler), local:N (N local Dask worker processes "
        "for this run); without it, this process (the default). Dask needs the extra sparsebtf[dask]",
        http=False,
    )
    patch: int = _opt(defaults.PATCH, "int", "texels per patch side", lo=1, hi=64)
    batch: int = _opt(
        defaults.BATCH, "int", "patches per encode batch and checkpoint", lo=1, hi=4096, kinds=COMPRESS, http=False
    )
    dictionaries: int = _opt(defaults.DICTIONARIES, "int", "dictionaries K per channel", lo=1, hi=256, flags=("-K",))
    train_sparsity: tuple[int, ...] | None = _opt(
        None,
        "ints",
        "coefficients kept per training patch: one value or "
        "three (Y, U, V); default the job's tau, or the default preset's",
        lo=1,
        lengths=(1, 3),
    )
    samples: int = _opt(defaults.SAMPLES, "int", "training patches drawn (over all inputs)", lo=1, hi=100_000)
    samples_per_material: int | None = _opt(
        None,
        "int",
        "training patches drawn from each input instead (all of a smaller one); --samples is then ignored",
        lo=1,
        hi=100_000,
    )
    time_budget: float | None = _opt(
        None,
        "float",
        "seconds of training in all (sampling and the three channels; an update running past it is "
        "dropped and the last finished one kept; the auto-settings trial is not counted; default: no limit)",
        lo=1e-3,
        hi=7 * 86400.0,
    )
    max_outer: int = _opt(defaults.MAX_OUTER, "int", "annealing steps (beta doublings)", lo=1, hi=200)
    max_inner: int = _opt(defaults.MAX_INNER, "int", "dictionary updates per annealing step", lo=1, hi=100)
    seed: int = _opt(defaults.SEED, "int", "seed of the training sample and start", lo=0, hi=2**32 - 1)
    init: str = _opt(
        defaults.START,
        "choice",
        "training start: random orthonormal (the paper) or the HOSVD of a random part of the training patches",
        choices=defaults.STARTS,
    )
    pca: str = _opt(
        "auto",
        "choice",
        "compare the report with the PCA baseline at equal storage: on, off, or auto (when the BTF "
        f"has at most {defaults.PCA_AUTO_SAMPLES:,} samples, e.g. 100 x 100 texels x 151 x 151: "
        "it reads the input five more times)",
        choices=("auto", "on", "off"),
        kinds=COMPRESS,
        http=False,
    )
    float16: bool = _opt(False, "bool", "store the dictionaries as float16", kinds=TRAIN, http=False)

    def training_samples(self, inputs: int) -> int:
        """The most training patches this job draws from ``inputs`` inputs."""
        return self.samples if self.samples_per_material is None else self.samples_per_material * inputs

    # -- parsing ----------------------------------------------------------------------------
    @classmethod
    def from_json(cls, obj: dict, http_kind: str | None = None) -> Job:
        """Validate a JSON-like mapping (numbers may also be strings, as the CLI gives them):
        unknown or misplaced fields, types, bounds and combinations. ``http_kind``: an HTTP body
        of a job of that kind, which may set only the options marked ``http`` (the service
        supplies the paths with :meth:`with_paths`)."""
        if not isinstance(obj, dict):
            raise ParameterError(f"a job is a JSON object, not {type(obj).__name__}")
        http = http_kind is not None
        kind = http_kind if http else obj.get("kind", "compress")
        if kind not in KINDS:
            raise ParameterError(f"kind = {kind!r}: must be one of {', '.join(KINDS)}")
        allowed = {n for n, o in OPTIONS.items() if kind in o.kinds and (o.http or not http)}
        if not http:
            allowed |= {"kind", "inputs", "output", "report", "workdir"}
        unknown = sorted(set(obj) - allowed)
        if unknown:
            raise ParameterError(f"{unknown[0]}: not an option of a {kind} job (options: {', '.join(sorted(allowed))})")
        values: dict[str, Any] = {"kind": kind}
        for name in sorted(allowed & set(obj) - {"kind"}):
            values[name] = parse(name, obj[name]) if name in OPTIONS else _path_field(name, obj[name])
        job = cls(**values)
        given = [
            n
            for n in ("budget_bytes", "bits_per_texel", "target_mse", "target_psnr", "target_pu2_psnr")
            if getattr(job, n) is not None
        ]
        if len(given) > 1:
            raise ParameterError(f"{given[0]} and {given[1]}: give at most one budget or target")
        if given and job.allocate == "patch":
            raise ParameterError(f"{given[0]} = {getattr(job, given[0])}: needs allocate = global")
        check_scheduler(job.scheduler)
        if job.codec != "sparsebtf":
            _check_codec(job)
        if job.domain in LOG_OFFSETS and (job.target_mse is not None or job.target_psnr is not None):
            name = "target_mse" if job.target_mse is not None else "target_psnr"
            raise ParameterError(
                f"{name} = {getattr(job, name)}: with domain {job.domain} the allocation weighs relative error; "
                "give a budget or target_pu2_psnr"
            )
        if (
            "base" in obj
            and job.base not in (0, "auto")
            and (job.normalise == "on" or job.domain in LOG_OFFSETS or job.codec == "pca")
        ):
            what = (
                "codec pca"
                if job.codec == "pca"
                else "normalise on"
                if job.normalise == "on"
                else f"domain {job.domain}"
            )
            raise ParameterError(
                f"base = {job.base}: a shared base is coded with the linear domain without normalisation, "
                f"not with {what}; give base 0"
            )
        if job.preset is not None and job.tau is not None:
            raise ParameterError(f"preset = {job.preset} and tau = {list(job.tau)}: give one of them, not both")
        if not http and (not job.inputs or (kind == "compress" and len(job.inputs) != 1)):
            raise ParameterError(f"a {kind} job takes {'one input' if kind == 'compress' else 'one or more inputs'}")
        if not http:
            check_outputs([*job.inputs, *([job.ensemble] if job.ensemble else [])], job.written())
        return job

    def written(self) -> list[tuple[str, str]]:
        """(what, path) of every file the job writes: its output (a compress output named .sbtf or
        .btf is renamed to its codec's suffix: ``auto`` may take either), and its report's JSON
        and PNG (:func:`report_files`).

        >>> Job.from_json({"inputs": ["m.btf"], "output": "c.sbtf", "codec": "auto"}).written()
        [('output c.sbtf', 'c.sbtf'), ('output c.sbtf (as c.btf if the PCA archive is kept)', 'c.btf')]
        """
        out = [(f"output {self.output}", self.output)] if self.output else []
        stem, suffix = os.path.splitext(self.output)
        if self.kind == "compress" and suffix in (".sbtf", ".btf"):
            names = {"sparsebtf": (".sbtf",), "pca": (".btf",)}.get(self.codec, (".sbtf", ".btf"))
            kept = {".sbtf": "SparseBTF", ".btf": "PCA"}
            out += [
                (f"output {self.output} (as {stem + s} if the {kept[s]} archive is kept)", stem + s)
                for s in names
                if s != suffix
            ]
        return out + (report_files(self.report) if self.report else [])

    def to_json(self) -> dict:
        """The job as JSON (what :meth:`from_json` reads back).

        >>> job = Job.from_json({"inputs": ["m.btf"], "output": "m.sbtf", "tau": 100})
        >>> Job.from_json(job.to_json()) == job, job.to_json()["tau"]
        (True, [100, 100, 100])
        """
        out = {
            f.name: getattr(self, f.name)
            for f in fields(self)
            if f.name not in OPTIONS or self.kind in OPTIONS[f.name].kinds
        }
        return {k: list(v) if isinstance(v, tuple) else v for k, v in out.items()}

    def options_json(self, http: bool = True) -> dict:
        """The job's options (no paths), only those an HTTP body may set when ``http``: what the
        service stores and its workers read back with ``from_json(..., http_kind=kind)``."""
        return {k: v for k, v in self.to_json().items() if k in OPTIONS and (OPTIONS[k].http or not http)}

    def with_paths(self, **paths: Any) -> Job:
        """This job with door-supplied paths (inputs, output, report, workdir, ensemble) set."""
        if "inputs" in paths:
            paths["inputs"] = tuple(str(p) for p in paths["inputs"])
        return replace(self, **{k: (str(v) if v is not None and k != "inputs" else v) for k, v in paths.items()})

    # -- what the options resolve to ----------------------------------------------------------
    @property
    def tau_resolved(self) -> tuple[int, int, int]:
        """(tau_Y, tau_U, tau_V): tau, else the preset's, else the default preset's."""
        if self.tau is not None:
            return self.tau  # type: ignore[return-value]
        return defaults.PRESETS[self.preset if self.preset is not None else defaults.PRESET]

    def training_tau(self, channel: str, elements: int) -> int:
        """Coefficients kept per training patch of ``channel``: train_sparsity, else the job's tau
        (a train job: the default preset's), at most the data point's size."""
        taus = self.train_sparsity or (
            self.tau_resolved if self.kind == "compress" else defaults.PRESETS[defaults.PRESET]
        )
        return min(taus["YUV".index(channel)], elements)

    def params(self) -> Params:
        """Algorithm 2's parameters of a compress job (``auto`` settings not yet resolved by
        :func:`sparsebtf.pipeline.choose_settings` read as the paper's: no normalisation, linear)."""
        targets = (self.budget_bytes, self.bits_per_texel, self.target_mse, self.target_psnr, self.target_pu2_psnr)
        allocate = self.allocate or defaults.ALLOCATE
        normalise, domain = self.normalise == "on", self.domain if self.domain != "auto" else "linear"
        return Params(
            self.tau_resolved,
            (self.eps,) * 3,
            normalise,
            self.batch,
            allocate,
            *targets,
            domain=domain,
            deblock=self.deblock == "on",
            screen=self.screen,
        )

    def train_config(self, channel: str, elements: int) -> TrainConfig:
        """Algorithm 1's configuration for one channel's training points of ``elements`` values."""
        return TrainConfig(
            k=self.dictionaries,
            sparsity=self.training_tau(channel, elements),
            seed=self.seed,
            time_budget=self.time_budget,
            max_outer=self.max_outer,
            max_inner=self.max_inner,
            init=self.init,
        )

    def check_data(self, patch_values: int) -> None:
        """The rules that need the data: tau and train_sparsity fit a data point of
        ``patch_values`` (P x P x L x V) coefficients."""
        if self.kind == "compress":
            self.params().check(patch_values)
        if self.train_sparsity and max(self.train_sparsity) > patch_values:
            raise ParameterError(
                f"train_sparsity = {list(self.train_sparsity)}: {max(self.train_sparsity)} is larger "
                f"than the data point ({patch_values} coefficients)"
            )

    def check_table(self, n_light: int, n_view: int, height: int, width: int) -> None:
        """A budget (bytes, or bits per texel over height x width texels) must hold the archive's
        per-patch tables and, with ``normalise`` on, the normalisation table of ``n_light`` x
        ``n_view`` angular images: refused before any work.

        >>> Job.from_json({"inputs": ["m"], "output": "o", "normalise": "on", "budget_bytes": 200}).check_table(2, 2, 3, 3)
        >>> Job.from_json({"inputs": ["m"], "output": "o", "normalise": "on", "budget_bytes": 95}).check_table(2, 2, 3, 3)
        Traceback (most recent call last):
        ...
        sparsebtf.errors.ParameterError: the budget (95 bytes) is smaller than the normalisation table (96 bytes) it must hold: give normalise off or a larger budget
        >>> Job.from_json({"inputs": ["m"], "output": "o", "budget_bytes": 50}).check_table(2, 2, 3, 3)
        Traceback (most recent call last):
        ...
        sparsebtf.errors.ParameterError: the budget (50 bytes) cannot hold the archive's per-patch tables (51 bytes: 17 a patch and channel, 1 patch): give a larger budget
        """
        budget = budget_of(self.budget_bytes, self.bits_per_texel, height * width)
        if self.kind != "compress" or budget is None:
            return
        table = normalisation_bytes(n_light, n_view) if self.normalise == "on" else 0
        check_room(budget, table)
        patches = -(-height // self.patch) * -(-width // self.patch)
        tables = PATCH_TABLE_BYTES * len(CHANNELS) * patches
        if budget < table + tables:
            raise ParameterError(
                f"the budget ({budget:,} bytes) cannot hold the archive's per-patch tables ({tables:,} bytes: "
                f"{PATCH_TABLE_BYTES} a patch and channel, {patches:,} patch{'es' if patches > 1 else ''})"
                + (f" and its normalisation table ({table:,} bytes)" if table else "")
                + ": give a larger budget"
            )


_LOCAL_CLUSTER = re.compile(r"local:(\d{1,3})")
_SCHEDULER = re.compile(r"(tcp|tls)://[^\s/]+")


def check_scheduler(value: str | None) -> int | None:
    """Refuses a malformed scheduler; for ``local:N``, N (the workers to start), else None.

    >>> check_scheduler("local:2"), check_scheduler("tcp://10.0.0.5:8786")
    (2, None)
    >>> check_scheduler("10.0.0.5")
    Traceback (most recent call last):
    ...
    sparsebtf.errors.ParameterError: scheduler = '10.0.0.5': expected tcp://HOST:PORT, tls://HOST:PORT or local:N (N workers, 1 to 256)
    """
    m = _LOCAL_CLUSTER.fullmatch(value or "")
    if value is None or (m and 1 <= int(m.group(1)) <= 256) or _SCHEDULER.fullmatch(value):
        return int(m.group(1)) if m else None
    raise ParameterError(
        f"scheduler = {value!r}: expected tcp://HOST:PORT, tls://HOST:PORT or local:N (N workers, 1 to 256)"
    )


def _check_codec(job: Job) -> None:
    """What the PCA codec cannot honour is refused, not ignored."""
    if job.target_pu2_psnr is not None:
        raise ParameterError(
            f"target_pu2_psnr = {job.target_pu2_psnr}: not available with codec {job.codec} "
            "(PU2-PSNR is not additive over PCA components); give target_mse or target_psnr"
        )
    if job.codec == "pca":
        for name in ("ensemble", "allocate"):
            if getattr(job, name) is not None:
                raise ParameterError(f"{name} = {getattr(job, name)}: applies to codec sparsebtf or auto, not pca")
        if job.normalise == "on":
            raise ParameterError("normalise = on: applies to codec sparsebtf or auto, not pca")
        if job.domain in LOG_OFFSETS:
            raise ParameterError(f"domain = {job.domain}: applies to codec sparsebtf or auto, not pca")


OPTIONS: dict[str, Option] = {f.name: f.metadata["option"] for f in fields(Job) if "option" in f.metadata}
DEFAULTS: dict[str, Any] = {f.name: f.default for f in fields(Job) if f.name in OPTIONS}


def _path_field(name: str, value: Any) -> Any:
    if name == "inputs":
        if isinstance(value, str) or not isinstance(value, (list, tuple)) or not all(isinstance(v, str) for v in value):
            raise ParameterError(f"inputs = {value!r}: expected a list of paths")
        return tuple(value)
    if value is not None and not isinstance(value, str):
        raise ParameterError(f"{name} = {value!r}: expected a path")
    return value


def parse(name: str, raw: Any) -> Any:
    """One option's value from JSON or from CLI text, checked against its type and bounds.

    >>> parse("tau", "885,64,64"), parse("tau", [300]), parse("eps", "1e-6")
    ((885, 64, 64), (300, 300, 300), 1e-06)
    >>> parse("dictionaries", 0)
    Traceback (most recent call last):
    ...
    sparsebtf.errors.ParameterError: dictionaries = 0: must be at least 1
    """
    o = OPTIONS[name]
    if raw is None:
        if DEFAULTS[name] is None:
            return None
        raise ParameterError(f"{name} = null: expected {_expected(o)}")
    if o.type == "bool":
        if not isinstance(raw, bool):
            raise ParameterError(f"{name} = {raw!r}: expected true or false")
        return raw
    if o.bools and isinstance(raw, bool):
        return o.bools[raw]
    if o.type in ("str", "choice"):
        if not isinstance(raw, str) or not raw or len(raw) > 4096:
            raise ParameterError(f"{name} = {raw!r}: expected {_expected(o)}")
        if o.choices and raw not in o.choices:
            raise ParameterError(f"{name} = {raw!r}: must be one of {', '.join(o.choices)}")
        return raw
    if o.type == "ints":
        items = raw.split(",") if isinstance(raw, str) else raw if isinstance(raw, (list, tuple)) else [raw]
        vals = tuple(_number(name, v, int, raw) for v in items)
        if o.lengths and len(vals) not in o.lengths:
            raise ParameterError(f"{name} = {list(vals)}: expected 1 or 3 values (Y, U, V)")
        for v in vals:
            _bounds(name, o, v, list(vals))
        return vals * 3 if len(vals) == 1 else vals
    if o.words and raw in o.words:
        return raw
    try:
        value = _number(name, raw, int if o.type == "int" else float, raw)
    except ParameterError as err:
        if o.words:
            raise ParameterError(f"{err} or {' or '.join(o.words)}") from None
        raise
    if o.choices and value not in o.choices:
        raise ParameterError(f"{name} = {value}: must be one of {', '.join(map(str, o.choices))}")
    _bounds(name, o, value, value)
    return value


def _show(raw: Any) -> str:
    """A value as a message shows it: text as typed (the CLI's '17' and JSON's 17 read alike)."""
    return raw if isinstance(raw, str) else repr(list(raw)) if isinstance(raw, tuple) else repr(raw)


def _expected(o: Option) -> str:
    return {
        "int": "an integer",
        "float": "a number",
        "ints": "integers",
        "bool": "true or false",
        "str": "a non-empty string",
        "choice": f"one of {', '.join(o.choices)}",
    }[o.type]


def _number(name: str, v: Any, typ: type, raw: Any) -> Any:
    """An int or a finite float from a JSON number or a CLI string (never a bool; at most 19 digits)."""
    what = (
        "an integer" if typ is int and not isinstance(raw, (list, tuple)) else "integers" if typ is int else "a number"
    )
    bad = ParameterError(f"{name} = {_show(raw)}: expected {what}")
    if isinstance(v, bool):
        raise bad
    if isinstance(v, str):
        v = v.strip()
        if typ is int and _INT.fullmatch(v):
            return int(v)
        if len(v) > 64:
            raise bad
        try:
            v = float(v)
        except ValueError:
            raise bad from None
    if typ is int:  # JSON Schema's integers include 77.0
        if isinstance(v, float) and v.is_integer() and abs(v) < 10**19:
            v = int(v)
        if not isinstance(v, int) or abs(v) >= 10**19:
            raise bad
        return v
    if not isinstance(v, (int, float)) or (isinstance(v, int) and abs(v) >= 10**19):
        raise bad
    v = float(v)
    if not math.isfinite(v):
        raise ParameterError(f"{name} = {_show(raw)}: expected a finite number")
    return v


def _bounds(name: str, o: Option, v: float, shown: Any) -> None:
    if o.lo is not None and v < o.lo:
        raise ParameterError(f"{name} = {shown}: must be at least {o.lo:g}")
    if o.hi is not None and v > o.hi:
        raise ParameterError(f"{name} = {shown}: must be at most {o.hi:g}")


# -- the doors --------------------------------------------------------------------------------
def add_arguments(parser: Any, kind: str) -> None:
    """Add the CLI flags of a ``kind`` job's options to an argparse parser. Values stay text (or
    True for switches) so that :meth:`Job.from_json` parses and refuses them as it does JSON.

    >>> import argparse
    >>> p = argparse.ArgumentParser()
    >>> add_arguments(p, "compress")
    >>> p.parse_args(["--tau", "100,10,10", "-K", "4"]).tau
    '100,10,10'
    """
    for name, o in OPTIONS.items():
        if kind not in o.kinds:
            continue
        flag = "--" + name.replace("_", "-")
        default = DEFAULTS[name]
        shown = (
            f" (default: {list(default) if isinstance(default, tuple) else default})"
            if default not in (None, False)
            else ""
        )
        if o.type == "bool":
            parser.add_argument(*o.flags, flag, dest=name, action="store_true", default=None, help=o.help)
        elif o.bools:
            parser.add_argument(
                *o.flags, flag, dest=name, nargs="?", const=o.bools[1], metavar="WHEN", help=o.help + shown
            )
        else:
            parser.add_argument(*o.flags, flag, dest=name, default=None, metavar=name.upper(), help=o.help + shown)


def report_files(report: str) -> list[tuple[str, str]]:
    """(what, path) of the files a report writes: its JSON at ``report``, its picture beside it
    as .png (so a report named .png would be overwritten by its own picture).

    >>> report_files("r.json")
    [('report r.json', 'r.json'), ('report r.json (its picture)', 'r.png')]
    """
    png = os.path.splitext(report)[0] + ".png"
    if png == report:
        raise ParameterError(f"report {report}: the report is JSON, its picture goes beside it as .png; name it .json")
    return [(f"report {report}", report), (f"report {report} (its picture)", png)]


def check_outputs(inputs: Iterable[str], outputs: Iterable[tuple[str, str]]) -> None:
    """Refuse an output that would overwrite a file an input is read from (paths come from the
    user, and an archive written over its BTF, or a report over a .npy's sidecar, loses their
    data), or whose folder does not exist.

    >>> check_outputs(["m.npy"], report_files("m.json"))
    Traceback (most recent call last):
    ...
    sparsebtf.errors.ParameterError: report m.json would overwrite m.json, which the input m.npy is read from; choose another name
    """
    from .formats import files_of

    taken = {os.path.realpath(f): (f, i) for i in inputs for f in files_of(i)}
    for what, out in outputs:
        folder = os.path.dirname(os.path.abspath(out))
        if not os.path.isdir(folder):  # found now, not after the hours of work that come first
            raise ParameterError(f"{what}: the folder {folder} does not exist")
        for f in files_of(out):
            hit = taken.get(os.path.realpath(f))
            if hit is not None:
                raise ParameterError(
                    f"{what} would overwrite {hit[0]}, which the input {hit[1]} is read from; choose another name"
                )


def from_arguments(ns: Any, kind: str, **paths: Any) -> Job:
    """The job of parsed CLI arguments (only the flags given, so defaults stay the spec's).

    >>> import argparse
    >>> p = argparse.ArgumentParser()
    >>> add_arguments(p, "train")
    >>> from_arguments(p.parse_args(["-K", "4"]), "train", inputs=["m.btf"], output="e.sbens").dictionaries
    4
    """
    given = {n: getattr(ns, n) for n, o in OPTIONS.items() if kind in o.kinds and getattr(ns, n, None) is not None}
    return Job.from_json({"kind": kind, **given, **paths})


def json_schema(kind: str, extra: dict | None = None) -> dict:
    """The JSON schema of a ``kind`` job's HTTP body (for the OpenAPI document); ``extra``
    properties the service adds (upload ids, names) are required.

    >>> s = json_schema("compress", {"upload_id": {"type": "string"}})
    >>> s["required"], s["properties"]["dictionaries"]["maximum"]
    (['upload_id'], 256)
    """
    props: dict[str, dict] = {}
    for name, o in OPTIONS.items():
        if kind not in o.kinds or not o.http:
            continue
        p: dict[str, Any] = {"description": o.help}
        if o.type == "ints":
            item: dict[str, Any] = {"type": "integer", "minimum": int(o.lo or 0)}
            p.update(type="array", items=item, minItems=1, maxItems=3)
        elif o.type in ("int", "float"):
            p["type"] = "integer" if o.type == "int" else "number"
            if o.choices:
                p["enum"] = list(o.choices)
            for key, bound in (("minimum", o.lo), ("maximum", o.hi)):
                if bound is not None:
                    p[key] = int(bound) if o.type == "int" else bound
            if o.words:
                p = {"anyOf": [p, {"type": "string", "enum": list(o.words)}], "description": o.help}
        elif o.type == "bool":
            p["type"] = "boolean"
        else:
            p.update(type="string", minLength=1, maxLength=4096)
            if o.choices:
                p["enum"] = list(o.choices)
        default = DEFAULTS[name]
        if default is None:
            p = {"anyOf": [p, {"type": "null"}], "description": o.help}
        else:
            p["default"] = default
        props[name] = p
    extra = extra or {}
    return {
        "type": "object",
        "properties": {**extra, **props},
        "required": sorted(extra),
        "additionalProperties": False,
    }
