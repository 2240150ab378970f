"""The OpenCL backend: pyopencl host side of ``kernels/*.cl`` (projection, selection, decode).

Device layout of a batch: the input as the caller holds it (patch texel, light, view), read with
its own row pitch; the coefficients per data point (light, patch texel, view), the view axis padded
from V to a multiple of 32 so every row is 64-byte aligned. The four mode products run as

1. modes 4 and 3: on CPUs (``SPARSEBTF_OPENCL_GEMM=register``) one ``modes43`` kernel per
   dictionary computes ``U3^T (X[b, p] U4)`` slice by slice, the intermediate kept in local memory
   (register tiles sized per device: ``SPARSEBTF_OPENCL_TILE``, default 8x32 where the device's
   native float vector is 16 wide, else 6x16); on GPUs (``local``) two ``gemm_local`` products
   (16 x 16 local-memory tiles) through an intermediate buffer;
2. modes 1 and 2: the ``spatial`` kernel, two P x P products per (b, l) in registers,

all written in the layout (b, l, p, v).

Selection stays on the device: a histogram of the top 11 bits of the magnitudes of every 31st
row of each tensor (:func:`sample_stride`) gives a cut aimed at about 2 tau candidates, and one
compaction pass gathers the candidates at or above it and sums the squares of all the others
directly (double where the device has fp64). Too few candidates (checked), or a sampled cut
bucket far fuller than 2 tau + 4096, fall back to exact cuts from full histograms, where a cut
bucket holding too many is split by a second level (the next 11 bits) and a third (the last 9:
exact). The ``finish`` kernel then applies the reference rule (:func:`.numpy_backend.threshold`)
to those few candidates - merge sort by magnitude then index, tails summed from the discarded
end, smallest count within eps - and ``choose`` the membership rule
(:func:`.base.choose_dictionary`), so counts, locations and membership follow numpy's
definition; only energy summation order differs. The screening's estimates (:meth:`select_mixed`)
go through the same selection on tensors that are never written out (:class:`_Tensors`).
The host reads back the counts, tails, curves and the chosen patches' coefficients. Decoding
(:meth:`OpenCLBackend.images`) runs ``kernels/decode.cl``: one launch decodes all three channels
(patches in the vector lanes for one or two mixes, else 8 mixes per lane group), converts YUV to RGB,
clamps and crops straight into the caller's array (shared with the CPU device, so nothing is
copied back). Encoding runs in passes whose input
is double-buffered and uploaded on a second queue, so a pass's upload overlaps the previous
pass's kernels. Training (:meth:`OpenCLBackend.train_sums`) keeps the projection on the device
too: ``gram`` (``kernels/train.cl``) sums each tensor's kept coefficients times their fibres, and
only those small sums come back. The dictionaries go to the device once per ensemble. One backend object is not
thread-safe (it reuses its buffers): use one per thread.

Device: ``SPARSEBTF_OPENCL_DEVICE`` (``platform:device`` indices or a name substring), default a
GPU if present, else the first device. A batch too large for the device is declined (numpy runs it).
Compiled programs are cached on disk by pyopencl (and PoCL), keyed by source and options.
"""

from __future__ import annotations

import functools
import math
import os
import time
import weakref
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from importlib import resources
from typing import TYPE_CHECKING

import numpy as np

try:
    import pyopencl as cl
except ImportError as err:  # re-raised as BackendUnavailableError by get_backend
    raise ImportError(f"pyopencl is not importable: {err}") from err

from ..ensemble import Ensemble
from ..errors import BackendUnavailableError, DeviceMemoryError
from .base import MEMBERSHIP_RTOL, Declined, Encoded, ImageRequest, Mixes, PatchCoefficients, Selection, mixed_rows

if TYPE_CHECKING:  # annotations only
    from .base import Finish

NB, SHIFT, CHUNK_ROWS = 2048, 20, 1024
LEVEL_SHIFTS = (SHIFT, SHIFT - 11, 0)  # the histogram levels' 11-bit key fields: bits 20-30, 9-19, 0-8
#: A tensor whose cut, estimated from sampled rows, caught more candidates than its room gets a
#: second compaction with the room it turned out to need, up to this many times its allowance;
#: beyond that the exact cuts take over for the whole batch. On real training patches (fabric and
#: leather, 151 x 151) one tensor in most batches caught 5-10x its allowance: at a bound of 4,
#: every batch fell back, and an update took 15-20 % longer than at 64 (the merge sort of the
#: finish is m log m in its candidates).
RECOMPACT_LIMIT = 64
FEW_MIXES = 3  # below this many mixes decode puts patches in the vector lanes (measured side by side
# against mixes in the lanes then finish_lanes, ms per image: 1 mix 3.8-6.2 against 6.6-8.7, 2 mixes
# 2.8-3.4 against 3.4-4.9; from 3 the mixes win, 2.5-3.4 against 3.1-3.7)
FINISH_DEPTH = 8  # the deepest border filter finish_images holds (kernels/decode.cl); deblock.DEPTH is 2
LOCAL_TILE = 16  # gemm_local's work-group tile (TS in kernels/projection.cl)
RMAX = 16  # the largest rank compact_mixed takes (RMAX in kernels/selection.cl)
KERNEL_FILES = ("projection.cl", "selection.cl", "train.cl", "decode.cl")
i32, i64 = np.int32, np.int64
MEMORY_CODES = (
    cl.status_code.MEM_OBJECT_ALLOCATION_FAILURE,
    cl.status_code.OUT_OF_RESOURCES,
    cl.status_code.OUT_OF_HOST_MEMORY,
)


def sample_stride(p: int, target: int = 32) -> int:
    """The row stride of the selection's sampled histogram for P texel rows per light row: the
    largest at most ``target`` that is coprime with P. Device rows are (light, texel), so a stride
    sharing a factor with P samples some texels only: at 32 and P = 100 a quarter of them, all in
    even columns, which on the screening's estimates of leather counted 0 to 2.2 times the true
    number of large coefficients (stride 31: 0.58 to 1.05 times).

    >>> sample_stride(100), sample_stride(31 * 4), sample_stride(81)
    (31, 29, 32)
    """
    return next(s for s in range(target, 0, -1) if math.gcd(s, p) == 1)


@dataclass(frozen=True)
class _Tensors:
    """The coefficient tensors a selection reads (``kernels/selection.cl``): ``buf`` in the device
    layout, or with ``rank`` > 0 tensors never written out, mixed where they are read from
    ``rank`` angular rows of ``buf`` per light row by ``mix`` (P x rank per tensor; the
    screening's estimate), with per tensor ``gram`` (rank x rank, mix^T mix) and ``bound`` (the
    largest row norm of mix), with which ``compact_mixed`` skips blocks that hold no candidate."""

    buf: cl.Buffer
    rank: int = 0
    mix: cl.Buffer | None = None
    gram: cl.Buffer | None = None
    bound: cl.Buffer | None = None

    def chunks(self, rows: int, p: int) -> int:
        """Energy parts per tensor the compaction writes: one per chunk of rows, or per light row."""
        return rows // p if self.rank else -(-rows // CHUNK_ROWS)


def pick_device(spec: str = "") -> cl.Device:
    """The device named by ``spec`` (``platform:device`` or a name substring), else a GPU, else the first.

    >>> pick_device().name != ""
    True
    """
    try:
        platforms = cl.get_platforms()
    except cl.Error as err:
        raise BackendUnavailableError(f"no OpenCL platform ({err})") from err
    devices = [(pi, di, d) for pi, p in enumerate(platforms) for di, d in enumerate(p.get_devices())]
    if not devices:
        raise BackendUnavailableError("no OpenCL device found")
    if spec:
        if ":" in spec and all(s.isdigit() for s in spec.split(":")):
            pi, di = (int(s) for s in spec.split(":"))
            match = [d for p, i, d in devices if (p, i) == (pi, di)]
        else:
            match = [d for _, _, d in devices if spec.lower() in d.name.lower()]
        if not match:
            names = ", ".join(f"{p}:{i} {d.name}" for p, i, d in devices)
            raise BackendUnavailableError(f"SPARSEBTF_OPENCL_DEVICE={spec!r} matches no device (have: {names})")
        return match[0]
    gpus = [d for _, _, d in devices if d.type & cl.device_type.GPU]
    return (gpus or [d for _, _, d in devices])[0]


@dataclass(frozen=True)
class OpenCLConfig:
    """The OpenCL backend's settings, read once from ``SPARSEBTF_OPENCL_*`` (:meth:`from_env`).
    ``None`` means the device's default (CPU and GPU defaults differ); README: Configuration."""

    device: str = ""  # platform:device indices or a name substring
    tile: str | None = None  # register tile ROWSxCOLS (CPUs: 8x32 with 16-wide vectors, else 6x16)
    gemm: str | None = None  # "register" (fused modes43, CPU default) or "local" (GPU default)
    pass_points: int | None = None  # points per encode pass, 0 = no limit (CPU default; GPUs 2)
    memory: int | None = None  # device bytes one encode pass may use (half the device's)
    max_alloc: int | None = None  # largest single buffer (the device's limit); a call needing more is declined
    pitch_pad: int = 16  # floats added to each intermediate row (see OpenCLBackend)
    options: tuple[str, ...] = ()  # extra build options

    @classmethod
    def from_env(cls, env: Mapping[str, str] | None = None) -> OpenCLConfig:
        """The settings in ``env`` (default ``os.environ``); a malformed number is a clear error.

        >>> OpenCLConfig.from_env({"SPARSEBTF_OPENCL_GEMM": "local", "SPARSEBTF_OPENCL_PASS_POINTS": "2"}).pass_points
        2
        """
        env = os.environ if env is None else env

        def num(key: str) -> int | None:
            raw = env.get(f"SPARSEBTF_OPENCL_{key}")
            if raw in (None, ""):
                return None
            try:
                return int(raw)
            except ValueError as err:
                raise BackendUnavailableError(f"SPARSEBTF_OPENCL_{key}={raw!r}: expected an integer") from err

        pad = num("PITCH_PAD")
        return cls(
            device=env.get("SPARSEBTF_OPENCL_DEVICE", ""),
            tile=env.get("SPARSEBTF_OPENCL_TILE") or None,
            gemm=env.get("SPARSEBTF_OPENCL_GEMM") or None,
            pass_points=num("PASS_POINTS"),
            memory=num("MEMORY"),
            max_alloc=num("MAX_ALLOC"),
            pitch_pad=16 if pad is None else pad,
            options=tuple(env.get("SPARSEBTF_OPENCL_OPTIONS", "").split()),
        )


def device_errors(fn: Callable) -> Callable:
    """pyopencl's out-of-memory errors as :class:`DeviceMemoryError` (the dispatcher then runs numpy).

    >>> @device_errors
    ... def allocate():
    ...     raise cl.MemoryError(cl._cl._ErrorRecord(msg="", code=-4, routine="clCreateBuffer"))
    >>> allocate()
    Traceback (most recent call last):
    ...
    sparsebtf.errors.DeviceMemoryError: OpenCL device out of memory in clCreateBuffer (clCreateBuffer failed: MEM_OBJECT_ALLOCATION_FAILURE)
    """

    @functools.wraps(fn)
    def wrapped(*args, **kwargs):
        try:
            return fn(*args, **kwargs)
        except cl.Error as err:
            if isinstance(err, cl.MemoryError) or getattr(err, "code", None) in MEMORY_CODES:
                raise DeviceMemoryError(
                    f"OpenCL device out of memory in {getattr(err, 'routine', '?')} ({err})"
                ) from err
            raise

    return wrapped


class OpenCLBackend:
    """The fast path (see the module docstring): the contract's operations on an OpenCL device.

    >>> from sparsebtf.backends import NumpyBackend
    >>> from sparsebtf.ensemble import random_orthonormal
    >>> be, ens = OpenCLBackend(), random_orthonormal(np.random.default_rng(0), 2, (2, 2, 3, 3))
    >>> x = np.random.default_rng(1).standard_normal((4, 2, 2, 3, 3)).astype(np.float32)
    >>> bool(np.allclose(be.project(x, ens), NumpyBackend().project(x, ens), atol=1e-5))
    True
    >>> be.close()
    """

    name = "opencl"

    def __init__(self, device: cl.Device | None = None, config: OpenCLConfig | None = None):
        config = config or OpenCLConfig.from_env()
        self.config = config
        self.device = device or pick_device(config.device)
        self.ctx = cl.Context([self.device])
        self.queue = cl.CommandQueue(self.ctx)
        self.transfer_queue = cl.CommandQueue(self.ctx)  # uploads, overlapping the kernels of `queue`
        self.fp64 = "cl_khr_fp64" in self.device.extensions
        self.cpu = bool(self.device.type & cl.device_type.CPU)
        self._programs: dict[tuple[int, int], cl.Program] = {}
        self._kernels: dict[tuple, cl.Kernel] = {}
        self._bufs: dict[str, tuple[int, cl.Buffer]] = {}
        # decode inputs kept on the device while their host objects live (one upload per patch set)
        self._coeff_bufs: weakref.WeakKeyDictionary[PatchCoefficients, tuple] = weakref.WeakKeyDictionary()
        self._ens_bufs: dict[tuple, tuple] = {}  # (id(ensemble), tag) -> (ensemble, device copies)
        self._host: np.ndarray | None = None  # host buffer project() reads coefficients into
        self._scatter: np.ndarray | None = None  # host buffer reconstruct() scatters coefficients into
        self._projected: tuple | None = None  # (last project() result, its device buffer, tensor size)
        tile = config.tile or ("8x32" if self.device.native_vector_width_float >= 16 else "6x16")
        try:
            self.tile_rows, cols = (int(v) for v in tile.lower().split("x"))
        except ValueError as err:
            raise BackendUnavailableError(f"SPARSEBTF_OPENCL_TILE={tile!r}: expected ROWSxCOLS, e.g. 6x16") from err
        if self.tile_rows < 1 or cols < 16 or cols % 16:
            raise BackendUnavailableError(f"SPARSEBTF_OPENCL_TILE={tile!r}: rows >= 1 and columns a multiple of 16")
        self.tile_vecs = cols // 16
        # GEMM kernel: register tiles (CPUs) or local-memory tiles (GPUs); SPARSEBTF_OPENCL_GEMM overrides.
        self.gemm_variant = config.gemm or ("register" if self.cpu else "local")
        if self.gemm_variant not in ("register", "local"):
            raise BackendUnavailableError(f"SPARSEBTF_OPENCL_GEMM={self.gemm_variant!r}: expected register or local")
        self.pass_points = config.pass_points if config.pass_points is not None else (0 if self.cpu else 2)
        # Selection estimates its cut from every sample_stride-th row (None: sample_stride(P)); a
        # miss falls back to the full histogram (counted in selection_fallbacks).
        self.sample_stride: int | None = None
        self.selection_fallbacks = 0
        # Candidates per tensor the exact finish should sort: about 2 tau + candidate_slack; a cut
        # bucket holding more is split by the next histogram level (selection_levels counts the
        # full-histogram passes per level).
        self.candidate_slack, self.selection_levels = 4096, [0] * len(LEVEL_SHIFTS)
        self.selection_recompactions = 0  # sampled cuts whose room was too small, caught by a second pass
        self.selection_recuts = 0  # sampled cuts too high for some tensor, lowered before a second pass
        self.last_timings: dict = {}  # the last encode call's seconds of projection and selection, points, passes
        self.memory_budget = config.memory if config.memory is not None else self.device.global_mem_size // 2
        self.max_alloc = min(config.max_alloc or self.device.max_mem_alloc_size, self.device.max_mem_alloc_size)
        # Rows of the intermediates are P * VP floats apart (64,000 bytes for 10 x 10 x 160): a
        # multiple of 8 cache lines, so a column panel falls into a few L1 sets and thrashes.
        # One extra cache line per row spreads it over all sets.
        self.pitch_pad = config.pitch_pad

    # -- plumbing -------------------------------------------------------------------------------
    def _kernel(self, name: str, p1: int, p2: int) -> cl.Kernel:
        key = (name, p1, p2)
        if key not in self._kernels:
            if (p1, p2) not in self._programs:
                src = "\n".join(resources.files("kernels").joinpath(f).read_text() for f in KERNEL_FILES)
                ab = max(d for d in (5, 4, 3, 2, 1) if p1 % d == 0 and p2 % d == 0)  # spatial register block
                opts = (
                    [
                        f"-DP1={p1}",
                        f"-DP2={p2}",
                        f"-DAB={ab}",
                        f"-DNB={NB}",
                        f"-DRMAX={RMAX}",
                        f"-DFINISH_DEPTH={FINISH_DEPTH}",
                        f"-DTM={self.tile_rows}",
                        f"-DTN={self.tile_vecs}",
                        f"-DTS={LOCAL_TILE}",
                    ]
                    + list(self.config.options)
                    + (["-DUSE_DOUBLE"] if self.fp64 else [])
                )
                self._programs[p1, p2] = cl.Program(self.ctx, src).build(
                    options=opts
                )  # pyopencl caches binaries on disk
            self._kernels[key] = cl.Kernel(self._programs[p1, p2], name)
        return self._kernels[key]

    def _buf(self, name: str, nbytes: int) -> cl.Buffer:
        """A device buffer reused across batches, grown when needed."""
        have = self._bufs.get(name)
        if have is None or have[0] < nbytes:
            if nbytes > self.max_alloc:
                raise Declined(
                    f"buffer {name} of {nbytes} bytes exceeds the allocation limit of {self.max_alloc} bytes"
                )
            self._bufs[name] = (nbytes, cl.Buffer(self.ctx, cl.mem_flags.READ_WRITE, max(nbytes, 4)))
        return self._bufs[name][1]

    def _gemm(self, a, b, c, m, n, k, lda, ldb, ldc, batch, inner, sa, sb, sc, p=(1, 1)) -> None:
        """``gemm_local`` (kernels/projection.cl): C = A B batched, each (s_o, s_i) a stride pair."""
        ts = LOCAL_TILE
        self._kernel("gemm_local", *p)(
            self.queue,
            (-(-n // ts) * ts, -(-m // ts) * ts, batch),
            (ts, ts, 1),
            a,
            b,
            c,
            *(i32(v) for v in (m, n, k, lda, ldb, ldc, inner)),
            *(i64(v) for v in (*sa, *sb, *sc)),
        )

    def _panels(self, n: int) -> int:
        """Column panels of a register-tiled product with ``n`` columns (16 TN each)."""
        if n % (16 * self.tile_vecs):
            raise Declined(f"{n} columns are not a multiple of the {16 * self.tile_vecs}-column tile")
        return n // (16 * self.tile_vecs)

    # -- the pipeline of four mode products ----------------------------------------------------
    def _stage(self, x: np.ndarray, slot: int = 0) -> tuple[cl.Buffer, cl.Event]:
        """Start copying data points (b, n1, n2, n3, n4), contiguous float32 and unpadded (the
        kernels read the input with its own row pitch, so there is no host-side copy), to device
        input buffer ``slot`` on the transfer queue; returns the buffer and the copy's event. Two
        slots let the next pass's upload overlap this pass's kernels."""
        return self._send(x, slot)

    def _scatter_host(self, shape: tuple[int, ...]) -> np.ndarray:
        """A zeroed host buffer of ``shape`` for :meth:`reconstruct`'s coefficients, kept for the
        next call: fresh pages are slow."""
        size = int(np.prod(shape))
        if self._scatter is None or self._scatter.size < size:
            self._scatter = np.zeros(size, np.float32)
        out = self._scatter[:size].reshape(shape)
        out.fill(0.0)
        return out

    def _send(self, host: np.ndarray, slot: int) -> tuple[cl.Buffer, cl.Event]:
        buf = self._buf(f"x{slot}", host.nbytes)
        return buf, cl.enqueue_copy(self.transfer_queue, buf, host, is_blocking=False)

    def _factors(self, ens: Ensemble, transpose: bool) -> tuple[list[tuple[cl.Buffer, ...]], tuple[cl.Buffer, ...]]:
        """The device matrices of :meth:`_pipeline`, uploaded once per ensemble (no host round
        trip between the K dictionaries' kernels): per dictionary (A1, A2, A3, padded A4^T), and
        all K A3 and padded A4^T stacked, which ``modes43`` indexes by dictionary."""

        def build() -> tuple[list[tuple[cl.Buffer, ...]], tuple[cl.Buffer, ...]]:
            n4, vp = ens.dims[3], -(-ens.dims[3] // 32) * 32
            mats = []
            for k in range(ens.k):
                a1, a2, a3, a4 = (f[k].T if transpose else f[k] for f in ens.factors)
                a4p = np.zeros((vp, vp), np.float32)
                a4p[:n4, :n4] = a4.T  # right product: row v of X times column d = sum_v X[v] A4[d, v]
                mats.append((a1, a2, a3, a4p))
            per_k = [tuple(self._const(a, np.float32) for a in m) for m in mats]
            return per_k, tuple(self._const(np.stack([m[j] for m in mats]), np.float32) for j in (2, 3))

        return self._per_ensemble(ens, ("factors", transpose), build)

    def _per_ensemble(self, ens: Ensemble, tag, build):
        """Device copies derived from ``ens``, kept for the last 8 (ensemble, tag) pairs."""
        key = (id(ens), tag)
        have = self._ens_bufs.get(key)
        if have is None or have[0] is not ens:
            if len(self._ens_bufs) >= 8:
                self._ens_bufs.pop(next(iter(self._ens_bufs)))
            have = self._ens_bufs[key] = (ens, build())
        return have[1]

    def _pipeline(
        self, xb, shape: tuple[int, ...], ens: Ensemble, transpose: bool, k0: int, nk: int, out, out_stride: int
    ) -> None:
        """Dictionaries k0 .. k0 + nk - 1 of ``ens`` applied to points x[b] (``xb`` from
        :meth:`_stage`): x[b] x1 A1 x2 A2 x3 A3 x4 A4 with A_j = U_j^T (``transpose``, the
        projection) or U_j, written in device layout (l, p, v padded) for point b and the j-th
        dictionary at ``out`` + b * ``out_stride`` + j * tensor size."""
        b, n1, n2, n3, n4 = shape
        p, vp = n1 * n2, -(-n4 // 32) * 32
        tsize = n3 * p * vp
        per_k, (a3s, b4s) = self._factors(ens, transpose)
        register = self.gemm_variant == "register"
        # identity spatial factors (the screening's angular ensembles) leave modes43's output as is
        spatial = not (
            register
            and all(np.array_equal(f[k], np.eye(len(f[k]))) for f in ens.factors[:2] for k in range(k0, k0 + nk))
        )
        if register:
            local = 4 * n3 * 16 * self.tile_vecs
            if local > self.device.local_mem_size:
                raise Declined(f"{n3} light directions need {local} bytes of local memory, more than the device's")
        else:
            rp = p * vp + self.pitch_pad  # row pitch of the intermediates; see __init__
            sl = n3 * rp
            t1, t2 = self._buf("t1", 4 * b * sl), self._buf("t2", 4 * b * sl)
        # CPUs: point by point, so a point's K tensors (77 MB at full size) are still in cache for
        # the spatial modes (3-5 % faster than the whole batch per kernel on the development machine)
        for first, m in [(i, 1) for i in range(b)] if register else [(0, b)]:
            o = first * out_stride
            if register:  # modes 4 and 3 fused, straight into ``out``
                self._kernel("modes43", n1, n2)(
                    self.queue,
                    (self._panels(vp), m * p),
                    (1, 1),
                    xb,
                    a3s,
                    b4s,
                    out,
                    i64(first * p * n3 * n4),
                    i32(n4),
                    i64(o),
                    i64(out_stride),
                    i32(p * vp),
                    i32(n3),
                    i32(n4),
                    i32(vp),
                    i32(p),
                    i32(k0),
                    i32(nk),
                    i64(tsize),
                    cl.LocalMemory(local),
                )
            for j in range(nk if spatial else 0):
                a1b, a2b, a3b, a4b = per_k[k0 + j]
                if register:  # modes 1 and 2 in place
                    src, src_off, src_pitch, src_stride = out, o + j * tsize, p * vp, out_stride
                else:  # mode 4 (K = n4, the input's row pitch), then mode 3
                    self._gemm(xb, a4b, t1, n3, vp, n4, n4, vp, rp, b * p, p, (p * n3 * n4, n3 * n4), (0, 0), (sl, vp))
                    self._gemm(a3b, t1, t2, n3, p * vp, n3, n3, rp, rp, b, 1, (0, 0), (sl, 0), (sl, 0))
                    src, src_off, src_pitch, src_stride = t2, 0, rp, sl
                self._kernel("spatial", n1, n2)(
                    self.queue,
                    (vp // 16, m * n3),
                    (1, 1) if self.cpu else None,
                    src,
                    out,
                    a1b,
                    a2b,
                    i32(vp),
                    i32(vp),
                    i32(n3),
                    i64(src_stride),
                    i64(src_pitch),
                    i64(src_off),
                    i64(out_stride),
                    i64(p * vp),
                    i64(o + j * tsize),
                )

    def _project_device(self, x: np.ndarray, ens: Ensemble, staged: tuple | None = None):
        """Enqueue the K projections of x (staged by :meth:`_stage`, else now); returns at once."""
        b = x.shape[0]
        n1, n2, n3, n4 = x.shape[1:]
        tsize = n3 * n1 * n2 * (-(-n4 // 32) * 32)
        s = self._buf("s", 4 * b * ens.k * tsize)
        xb, ready = staged if staged is not None else self._stage(x)
        cl.enqueue_barrier(self.queue, wait_for=[ready])
        self._pipeline(xb, x.shape, ens, True, 0, ens.k, s, ens.k * tsize)
        return s, tsize

    # -- the backend contract ------------------------------------------------------------------
    @device_errors
    def project(self, x: np.ndarray, ens: Ensemble) -> np.ndarray:
        """The K projections, read back to a reused host buffer; the device copy stays for a
        :meth:`select` of the returned array (Algorithm 1 then thresholds without an upload)."""
        x = np.ascontiguousarray(x, dtype=np.float32)
        s, tsize = self._project_device(x, ens)
        b, n1, n2, n3, n4 = x.shape
        vp = tsize // (n3 * n1 * n2)
        shape = (b, ens.k, n3, n1 * n2, vp)
        size = int(np.prod(shape))
        if self._host is None or self._host.size < size:  # kept for the next call: fresh pages are slow
            self._host = np.empty(size, np.float32)
        dev = self._host[:size].reshape(shape)
        cl.enqueue_copy(self.queue, dev, s)
        out = np.moveaxis(dev[..., :n4], -2, -3).reshape(b, ens.k, n1, n2, n3, n4)  # a view, no copy
        self._projected = (out, s, tsize)
        return out

    @device_errors
    def select(self, s: np.ndarray, tau: int, eps: float) -> Selection:
        b, k, n1, n2, n3, n4 = s.shape
        last = self._projected
        if last is not None and last[0] is s:
            buf, tsize = last[1], last[2]
        else:  # a host array: upload it in the device layout (l, p, v padded)
            vp = -(-n4 // 32) * 32
            tsize = n3 * n1 * n2 * vp
            host = np.zeros((b, k, n3, n1 * n2, vp), np.float32)
            host[..., :n4] = np.moveaxis(s.reshape(b, k, n1 * n2, n3, n4), 3, 2)
            buf = self._buf("s", host.nbytes)
            cl.enqueue_copy(self.queue, buf, host)
            self._projected = None
        return self._selection((b, n1, n2, n3, n4), buf, tsize, k, tau, eps)

    @device_errors
    def select_mixed(
        self, s: np.ndarray, ens: Ensemble, mix: np.ndarray, spatial: tuple[int, int], tau: int, eps: float
    ) -> Selection:
        """The projection on the device, then the thresholding of the mixed tensors, each computed
        where the selection reads it (kernels/selection.cl) and never written out; only the
        selection comes back."""
        s = np.ascontiguousarray(s, dtype=np.float32)
        b, _, r, n3, n4 = s.shape
        if r > RMAX:
            raise Declined(f"rank {r} above the device's {RMAX}")
        t, rsize = self._project_device(s, ens)
        self._projected = None
        p, vp, k = spatial[0] * spatial[1], rsize // (n3 * r), ens.k
        m64 = np.asarray(mix, np.float64).reshape(b * k, p, r)
        gram = np.matmul(m64.transpose(0, 2, 1), m64)
        bound = np.sqrt((m64**2).sum(axis=2).max(axis=1))
        src = _Tensors(
            t, r, self._const(m64, np.float32), self._const(gram, np.float32), self._const(bound, np.float32)
        )
        return self._selection((b, *spatial, n3, n4), src, n3 * p * vp, k, tau, eps)

    @device_errors
    def candidates(self, x: np.ndarray, ens: Ensemble, cap: int) -> Selection:
        x = np.ascontiguousarray(x, dtype=np.float32)
        s, tsize = self._project_device(x, ens)
        self._projected = None  # nothing on the host refers to the device copy
        return self._selection(x.shape, s, tsize, ens.k, cap, 0.0)

    @device_errors
    def train_sums(
        self, x: np.ndarray, ens: Ensemble, tau: int, weights: Callable[[np.ndarray], np.ndarray]
    ) -> tuple[np.ndarray, list[list[np.ndarray]]]:
        """Projection, selection and each tensor's sums (``gram`` in kernels/train.cl) on the
        device; only the candidates and the small per-tensor sums come back. The host weighs
        the sums in float64."""
        x = np.ascontiguousarray(x, dtype=np.float32)
        b, n1, n2, n3, n4 = x.shape
        if int(np.prod(x.shape[1:])) >= 2**31:
            raise Declined("data point too large for 32-bit device indices")
        s, tsize = self._project_device(x, ens)
        self._projected = None  # nothing on the host refers to the device copy
        sel = self._selection(x.shape, s, tsize, ens.k, tau, 0.0)
        w = weights(sel.tails)
        dims, vp = ens.dims, -(-n4 // 32) * 32
        gsize = sum(n * n for n in dims)
        cols = np.stack(np.unravel_index(sel.locations, dims))  # (4, B, K, tau): l_j of each coefficient
        strides = np.array([n2 * vp, vp, n1 * n2 * vp, 1]).reshape(4, 1, 1, 1)
        offs = (cols * strides).sum(axis=0) - cols * strides  # device offset with l_j set to 0
        gb = self._buf("gram", 4 * b * ens.k * gsize)
        self._kernel("gram", n1, n2)(
            self.queue,
            (b * ens.k,),
            (1,) if self.cpu else None,
            s,
            i64(tsize),
            self._const(cols, np.int32),
            self._const(offs, np.int32),
            self._const(sel.values, np.float32),
            i32(tau),
            *(i32(n) for n in dims),
            i32(vp),
            gb,
        )
        per = np.empty((b, ens.k, gsize), np.float32)
        cl.enqueue_copy(self.queue, per, gb)
        bounds = np.cumsum([0] + [n * n for n in dims])
        g = [[np.zeros((n, n)) for n in dims] for _ in range(ens.k)]
        for k in range(ens.k):
            for i in np.flatnonzero(w[:, k] > 1e-12):
                for j, n in enumerate(dims):
                    g[k][j] += w[i, k] * per[i, k, bounds[j] : bounds[j + 1]].reshape(n, n).T.astype(np.float64)
        return sel.tails, g

    def _selection(self, shape: tuple[int, ...], buf, tsize: int, k: int, tau: int, eps: float) -> Selection:
        """:class:`Selection` of the device projections ``buf`` (or :class:`_Tensors`) of points
        of ``shape``."""
        b = shape[0]
        counts, tails, curves, _, cvals, cidx, base, got = self._threshold(shape, buf, tsize, k, tau, eps, False)
        out = Selection(
            counts,
            tails,
            curves.reshape(b, k, tau + 1).astype(np.float64),
            np.zeros((b, k, tau), np.int64),
            np.zeros((b, k, tau), np.float32),
        )
        for t in range(b * k):
            m = min(int(got[t]), tau)
            out.locations.reshape(-1, tau)[t, :m] = cidx[base[t] : base[t] + m]
            out.values.reshape(-1, tau)[t, :m] = cvals[base[t] : base[t] + m]
        return out

    def _histogram(
        self,
        s,
        nt: int,
        rows: int,
        vp: int,
        n4: int,
        p: tuple[int, int],
        stride: int,
        prefix: np.ndarray,
        pshift: int,
        sshift: int,
    ) -> np.ndarray:
        """(nt, NB) counts, per tensor, of the keys with ``key >> pshift == prefix[t]`` by the
        11-bit field at ``sshift``, over every ``stride``-th row of the :class:`_Tensors` ``s``
        (see ``kernels/selection.cl``)."""
        chunk = CHUNK_ROWS if stride == 1 else rows  # an estimate: one work-item per tensor
        nchunks = -(-rows // chunk)
        hn = self._buf("hn", 4 * nt * nchunks * NB)
        self._kernel("histogram", *p)(
            self.queue,
            (nchunks, nt),
            (1, 1) if self.cpu else None,
            s.buf,
            s.mix or s.buf,
            i32(s.rank),
            i32(rows),
            i32(chunk),
            i32(stride),
            i32(vp),
            i32(n4),
            self._const(prefix, np.uint32),
            np.uint32(pshift),
            np.uint32(sshift),
            hn,
        )
        on = self._buf("on", 8 * nt * NB)
        self._kernel("hist_reduce", *p)(self.queue, (NB, nt), None, hn, i32(nchunks), on)
        counts = np.empty((nt, NB), np.int64)
        cl.enqueue_copy(self.queue, counts, on)
        return counts

    def _exact_cuts(
        self, s, nt: int, rows: int, vp: int, n4: int, p: tuple[int, int], need: int, allowance: int
    ) -> tuple[np.ndarray, np.ndarray]:
        """Per tensor the largest cut key with at least ``need`` coefficients at or above it, and
        how many those are, from full histograms: a cut bucket that would give more than
        ``allowance`` candidates is split by the next 11 key bits, then by the last 9 (exact:
        only coefficients tied with the cut's magnitude can then exceed the allowance)."""
        prefix, above = np.zeros(nt, np.int64), np.zeros(nt, np.int64)
        cut, cap, todo = np.zeros(nt, np.int64), np.zeros(nt, np.int64), np.ones(nt, bool)
        pshift = 31  # level 1: every key (magnitudes have bit 31 clear)
        for level, sshift in enumerate(LEVEL_SHIFTS):
            self.selection_levels[level] += 1
            h = self._histogram(s, nt, rows, vp, n4, p, 1, prefix, pshift, sshift)
            at_or_above = above[:, None] + np.cumsum(h[:, ::-1], axis=1)[:, ::-1]
            for t in np.flatnonzero(todo):
                q = int(np.flatnonzero(at_or_above[t] >= need)[-1])  # exists: level totals are >= need
                if at_or_above[t, q] <= allowance or sshift == 0:
                    cut[t], cap[t], todo[t] = (prefix[t] << pshift) | (q << sshift), at_or_above[t, q], False
                else:  # too many in bucket q: split it at the next level
                    above[t] = at_or_above[t, q] - h[t, q]
                    prefix[t] = (prefix[t] << (pshift - sshift)) | q
            if not todo.any():
                break
            pshift = sshift
        return np.maximum(cut, 1), cap  # key 0 (exact zeros) is never a candidate

    def _compact(
        self, s, nt: int, rows: int, vp: int, n4: int, p: tuple[int, int], cut: np.ndarray, cap: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Candidates at or above each tensor's cut key into the device buffers ``cv`` (values)
        and ``ci`` (device indices) from each tensor's slot base, and the direct energy of all the
        others, per chunk, into ``rest``. Returns how many candidates each tensor had, and the bases."""
        nchunks = s.chunks(rows, p[0] * p[1])
        base = np.concatenate([[0], np.cumsum(cap)[:-1]]).astype(np.int64)
        room = int(cap.sum())
        if room > 2**31 - 1:
            raise Declined("too many selection candidates")
        acc = np.float64 if self.fp64 else np.float32
        fill = cl.Buffer(self.ctx, cl.mem_flags.READ_WRITE | cl.mem_flags.COPY_HOST_PTR, hostbuf=np.zeros(nt, np.int32))
        if s.rank:
            name, head = "compact_mixed", (s.buf, s.mix, s.gram, s.bound, i32(s.rank))
        else:
            name, head = "compact", (s.buf, i32(rows), i32(CHUNK_ROWS))
        self._kernel(name, *p)(
            self.queue,
            (nchunks, nt),
            (1, 1) if self.cpu else None,
            *head,
            i32(vp),
            i32(n4),
            self._const(cut, np.uint32),
            self._const(cap, np.int32),
            self._const(base, np.int64),
            fill,
            self._buf("cv", 4 * max(room, 1)),
            self._buf("ci", 4 * max(room, 1)),
            self._buf("rest", acc().itemsize * nt * nchunks),
        )
        got = np.empty(nt, np.int32)
        cl.enqueue_copy(self.queue, got, fill)
        return got.astype(np.int64), base

    def points_per_pass(self, dims: tuple[int, ...], k: int) -> int:
        """Data points one device pass holds: the K coefficient tensors, two input slots and two
        intermediates per point (each L x P x VP floats) within ``memory_budget`` (default half
        the device's memory; ``SPARSEBTF_OPENCL_MEMORY`` in bytes) and its largest allocation,
        and at most ``pass_points`` (``SPARSEBTF_OPENCL_PASS_POINTS``; 0 = no limit)."""
        n1, n2, n3, n4 = dims
        tensor = 4 * n3 * (n1 * n2 * (-(-n4 // 32) * 32) + self.pitch_pad)
        by_total = self.memory_budget // ((k + 4) * tensor)
        by_alloc = self.max_alloc // (k * tensor)
        per = max(1, min(by_total, by_alloc))
        return int(min(per, self.pass_points) if self.pass_points > 0 else per)

    @device_errors
    def encode(self, x: np.ndarray, ens: Ensemble, tau: int, eps: float) -> Encoded:
        """Encode in passes of :meth:`points_per_pass`; each pass's upload is started on the
        transfer queue while the previous pass computes (double-buffered input)."""
        x = np.ascontiguousarray(x, dtype=np.float32)
        if int(np.prod(x.shape[1:])) >= 2**31:
            raise Declined("data point too large for 32-bit device indices")
        per = self.points_per_pass(x.shape[1:], ens.k)
        passes = [x[i : i + per] for i in range(0, x.shape[0], per)]
        staged, out = self._stage(passes[0], 0), []
        self._projected = None  # the coefficient buffer is overwritten
        self.last_timings = {"projection": 0.0, "selection": 0.0, "points": 0, "passes": len(passes)}
        for j, xs in enumerate(passes):
            t0 = time.perf_counter()
            s, tsize = self._project_device(xs, ens, staged)
            if j + 1 < len(passes):  # slot (j + 1) % 2 was last read by pass j - 1, which has finished
                staged = self._stage(passes[j + 1], (j + 1) % 2)
            self.queue.finish()
            t1 = time.perf_counter()
            b, k = xs.shape[0], ens.k
            counts, tails, curves, choice, cvals, cidx, base, _ = self._threshold(xs.shape, s, tsize, k, tau, eps, True)
            chosen_t = np.arange(b) * k + choice
            chosen = counts[np.arange(b), choice]
            locs = [cidx[base[t] : base[t] + c] for t, c in zip(chosen_t, chosen)]
            vals = [cvals[base[t] : base[t] + c] for t, c in zip(chosen_t, chosen)]
            self.last_timings["projection"] += t1 - t0
            self.last_timings["selection"] += time.perf_counter() - t1
            self.last_timings["points"] += b
            out.append(
                Encoded(
                    choice.astype(np.int64),
                    chosen,
                    tails[np.arange(b), choice],
                    np.concatenate(locs).astype(np.int64),
                    np.concatenate(vals).astype(np.float32),
                    counts,
                    tails,
                    curves[chosen_t].astype(np.float64),
                )
            )
        return out[0] if len(out) == 1 else Encoded.concat(out)

    def _threshold(self, shape: tuple[int, ...], buf, tsize: int, k: int, tau: int, eps: float, choose: bool) -> tuple:
        """Algorithm 2's thresholding and finish (and with ``choose`` the membership) of the
        device projections ``buf`` (or :class:`_Tensors`), ``tsize`` floats per tensor. Returns
        counts and tails (b, k), curves (b k, tau + 1), the choice (b,) or None, and the sorted
        candidates (values, canonical indices, each tensor's base and count)."""
        s = buf if isinstance(buf, _Tensors) else _Tensors(buf)
        b, (n1, n2, n3, n4) = shape[0], shape[1:]
        n = n1 * n2 * n3 * n4
        vp = tsize // (n3 * n1 * n2)
        nt, rows, p = b * k, tsize // vp, (n1, n2)
        need = min(max(tau, 1), n)
        allowance = min(n, 2 * need + self.candidate_slack)
        # Cut from a histogram of every sample_stride-th row, aimed at about twice the tau needed;
        # kept when it catches at least tau candidates (or every non-zero one) and no more than
        # its room, which is checked. A tensor with too few is cut lower from the same sample and
        # one with too many given the room it turned out to need, in one second compaction. Else,
        # or when the sample shows the cut bucket far fuller than the allowance, exact cuts from
        # full histograms, refined by levels.
        st, ts = self.sample_stride or sample_stride(n1 * n2), np.arange(nt)
        want = 2 * need + 32 * st  # >= 32 sampled coefficients above the cut: a miss is rare
        sampled = self._histogram(s, nt, rows, vp, n4, p, st, np.zeros(nt, np.int64), 31, SHIFT)
        est = np.cumsum(sampled[:, ::-1], axis=1)[:, ::-1] * st
        q = np.array([int(np.flatnonzero(e >= want)[-1]) if e[0] >= want else 0 for e in est], np.int64)
        at_cut, cut = est[ts, q], q << SHIFT
        full = at_cut > 2 * allowance
        if full.any():  # a cut bucket far fuller than the room: split it by the next 11 bits, same sample
            self.selection_levels[1] += 1
            finer = self._histogram(s, nt, rows, vp, n4, p, st, q, SHIFT, LEVEL_SHIFTS[1])
            est2 = (est[ts, q] - sampled[ts, q] * st)[:, None] + np.cumsum(finer[:, ::-1], axis=1)[:, ::-1] * st
            q2 = np.array([int(np.flatnonzero(e >= want)[-1]) for e in est2], np.int64)  # est2[:, 0] >= want
            cut = np.where(full, cut | (q2 << LEVEL_SHIFTS[1]), cut)
            at_cut = np.where(full, est2[ts, q2], at_cut)
        # Room for twice the estimate (rooms cost memory only, not work)
        cut, cap = np.maximum(cut, 1), np.minimum(n, 4 * at_cut + self.candidate_slack)
        ok = not (at_cut > 2 * allowance).any()
        if ok:
            got, base = self._compact(s, nt, rows, vp, n4, p, cut, cap)
            low = np.flatnonzero((got < need) & (cut > 1))
            over = (got > cap) & (got <= RECOMPACT_LIMIT * allowance)
            if low.size:  # the sample overestimated these tensors: lower their cuts
                self.selection_recuts += 1
                for t in low:
                    # the sampled counts at or above each bucket, scaled by what the compaction
                    # found at the old cut; the highest bucket below that cut reaching the target
                    e = est[t] * (got[t] / max(at_cut[t], 1))
                    below = np.flatnonzero(e[: (int(cut[t]) - 1 >> SHIFT) + 1] >= want)
                    qt = int(below[-1]) if below.size else 0
                    cut[t], cap[t] = max(qt << SHIFT, 1), min(n, 4 * int(e[qt]) + self.candidate_slack)
            if over.any():  # underestimated: the compaction counted every value at or above the cut
                self.selection_recompactions += 1
                cap[over] = got[over]
            if low.size or over.any():
                got, base = self._compact(s, nt, rows, vp, n4, p, cut, cap)
            ok = bool(((got >= need) | (cut == 1)).all() and (got <= cap).all())
        if not ok:
            self.selection_fallbacks += 1
            cut, cap = self._exact_cuts(s, nt, rows, vp, n4, p, need, allowance)
            got, base = self._compact(s, nt, rows, vp, n4, p, cut, cap)
        # Exact finish and membership on the device; the host only slices out the chosen patches.
        acc = np.float64 if self.fp64 else np.float32
        room = int(base[-1] + got[-1])
        vals_b, idx_b = self._buf("cv", 4 * max(room, 1)), self._buf("ci", 4 * max(room, 1))
        cnt_b, tail_b = self._buf("count", 4 * nt), self._buf("tail", acc().itemsize * nt)
        curve_b, choice_b = self._buf("curve", acc().itemsize * nt * (tau + 1)), self._buf("choice", 4 * b)
        self._kernel("finish", *p)(
            self.queue,
            (nt,),
            (1,) if self.cpu else None,
            vals_b,
            idx_b,
            self._const(base, np.int64),
            self._const(got, np.int32),
            self._bufs["rest"][1],
            i32(s.chunks(rows, n1 * n2)),
            self._buf("sv", 4 * max(room, 1)),
            self._buf("si", 4 * max(room, 1)),
            i32(tau),
            acc(eps * n),
            i32(n1 * n2),
            i32(vp),
            i32(n3),
            i32(n4),
            cnt_b,
            tail_b,
            curve_b,
        )
        if choose:
            self._kernel("choose", *p)(
                self.queue, (b,), (1,) if self.cpu else None, cnt_b, tail_b, i32(k), acc(MEMBERSHIP_RTOL), choice_b
            )
        counts, tails = np.empty(nt, np.int32), np.empty(nt, acc)
        curves, choice = np.empty((nt, tau + 1), acc), np.empty(b, np.int32)
        cvals, cidx = np.empty(max(room, 1), np.float32), np.empty(max(room, 1), np.int32)
        reads = [(counts, cnt_b), (tails, tail_b), (curves, curve_b), (cvals, vals_b), (cidx, idx_b)]
        for dst, src in reads + ([(choice, choice_b)] if choose else []):
            cl.enqueue_copy(self.queue, dst, src)
        self.queue.finish()
        counts, tails = counts.reshape(b, k).astype(np.int64), tails.reshape(b, k).astype(np.float64)
        return counts, tails, curves, choice if choose else None, cvals, cidx, base, got

    @device_errors
    def reconstruct(self, dictionary, counts, locations, values, ens: Ensemble) -> np.ndarray:
        b = len(counts)
        n1, n2, n3, n4 = dims = ens.dims
        p, vp = n1 * n2, -(-n4 // 32) * 32
        out = np.empty((b, p, n3, n4), np.float32)
        point = np.repeat(np.arange(b), counts)
        loc = np.asarray(locations, np.int64)  # canonical flat index (texel, light, view): the input layout
        for k in np.unique(dictionary):
            sel = np.flatnonzero(dictionary == k)
            host = self._scatter_host((len(sel),) + dims)
            rank = np.full(b, -1)
            rank[sel] = np.arange(len(sel))
            mine = rank[point] >= 0
            host.reshape(len(sel), -1)[rank[point[mine]], loc[mine]] = values[mine]
            xb, ready = self._send(host, 0)
            cl.enqueue_barrier(self.queue, wait_for=[ready])
            ob = self._buf("r", 4 * len(sel) * n3 * p * vp)
            self._pipeline(xb, (len(sel),) + dims, ens, False, int(k), 1, ob, n3 * p * vp)
            dev = np.empty((len(sel), n3, p, vp), np.float32)
            cl.enqueue_copy(self.queue, dev, ob)
            out[sel] = np.moveaxis(dev[..., :n4], 1, 2)  # (l, p, v) -> (p, l, v): one copy
        return out.reshape((b,) + dims)

    def _const(self, arr: np.ndarray, dtype) -> cl.Buffer:
        """A small read-only device copy of ``arr`` (never zero-sized)."""
        a = np.ascontiguousarray(arr, dtype=dtype)
        return cl.Buffer(
            self.ctx, cl.mem_flags.READ_ONLY | cl.mem_flags.COPY_HOST_PTR, hostbuf=a if a.size else np.zeros(1, dtype)
        )

    @device_errors
    def images(self, req: ImageRequest) -> np.ndarray:
        nd, nc, (y, x, h, w), mo = len(req.mixes.light), len(req.channels), req.window, len(req.matrix)
        n, (p1, p2, n3, n4) = len(req.channels[0].dictionary), req.ensembles[0].dims
        fin = req.finish
        res = np.empty((nd,) + ((fin.crop[2], fin.crop[3]) if fin else (h, w)) + (mo,), np.float32)
        if not res.size:
            return res
        if (nc, mo) != (3, 3):
            raise Declined(f"{nc} -> {mo} channels: not the decode kernels' shape")
        groups = -(-nd // 8)
        if max(res.nbytes, 8 * groups * h * w * 12) > self.max_alloc:
            raise Declined(f"{res.nbytes} bytes of images: more than the device's largest buffer ({self.max_alloc})")
        if p1 * p2 > 256 or max(n3, n4) > 4096:
            raise Declined(f"{p1} x {p2} x {n3} x {n4} data points: beyond the decode kernels' packed indices")
        if fin and fin.weights is not None and fin.weights.shape[2] > FINISH_DEPTH:
            raise Declined(f"a border filter {fin.weights.shape[2]} texels deep: the kernel holds {FINISH_DEPTH}")
        # The mixed rows' width: 8 lanes a group with the mixes in the lanes, else just the mixes.
        dp = 8 * groups if nd >= FEW_MIXES else nd
        channels = [a for pc, ens in zip(req.channels, req.ensembles) for a in self._channel(pc, ens, req.mixes, dp)]
        # Written in place into ``res`` where the device shares host memory (the CPU device): no copy.
        out = cl.Buffer(self.ctx, cl.mem_flags.WRITE_ONLY | cl.mem_flags.USE_HOST_PTR, hostbuf=res)
        if nd >= FEW_MIXES:  # mixes in the lanes: the channels as they are, then finish_lanes
            decoded = cl.Buffer(self.ctx, cl.mem_flags.READ_WRITE, h * w * 12 * dp)
            self._kernel("angular_stacked", p1, p2)(
                self.queue,
                (n, groups),
                (1, 1) if self.cpu else None,
                *channels,
                *(i32(v) for v in (n3, n4, dp, req.cols, y, x, h, w)),
                decoded,
            )
            self._finish(decoded, (nd, h, w, p1, p2), fin, req, out, dp)
            return self._mapped(out, res)
        # Patches in the lanes: a base alone goes straight into the kernel's output; a filter or a
        # crop needs finish_images.
        alone = fin is not None and fin.weights is None and tuple(fin.crop) == (0, 0, h, w)
        second = fin is not None and not alone
        decoded = cl.Buffer(self.ctx, cl.mem_flags.READ_WRITE, nd * h * w * 12) if second else out
        self._kernel("angular_patches", p1, p2)(
            self.queue,
            (-(-n // 8), nd),
            (1, 1) if self.cpu else None,
            *channels,
            i32(n3),
            i32(n4),
            i32(dp),
            i32(n),
            *(i32(v) for v in (req.cols, y, x, h, w)),
            *self._base_args(fin if alone else None),
            self._const(np.eye(3) if second else req.matrix, np.float32),
            np.float32(-np.inf if req.floor is None or second else req.floor),
            decoded,
        )
        if second:
            self._finish(decoded, (nd, h, w, p1, p2), fin, req, out)
        return self._mapped(out, res)

    def _mapped(self, out: cl.Buffer, res: np.ndarray) -> np.ndarray:
        """``res`` once the queue has written ``out`` (its device view) into it."""
        mapped, _ = cl.enqueue_map_buffer(self.queue, out, cl.map_flags.READ, 0, res.shape, res.dtype)
        mapped.base.release()  # mapping makes ``res`` current (a copy only where memory is not shared)
        return res

    def _finish(
        self,
        decoded: cl.Buffer,
        shape: tuple[int, ...],
        fin: Finish | None,
        req: ImageRequest,
        out: cl.Buffer,
        lanes: int = 0,
    ) -> None:
        """``finish_images`` (kernels/decode.cl): the border filter, crop and base of ``fin`` (None:
        none of them) on the decoded channels (D, H, W, 3) of ``shape`` (D, H, W, p1, p2), then the
        request's matrix and floor, into ``out``; ``finish_lanes`` instead on channels
        (H, W, 3, lanes) as ``angular_stacked`` writes them."""
        nd, H, W, p1, p2 = shape
        cy, cx, h, w = fin.crop if fin else (0, 0, H, W)
        weights = fin.weights if fin else None
        depth = 0 if weights is None else weights.shape[2]
        borders = fin.borders if fin else (np.empty(0, int),) * 2
        (by, ty), (bx, tx) = (border_taps(n, where, depth) for n, where in zip((H, W), borders))
        base = self._base_args(fin)
        if lanes:  # the base's angular part as (nb, lanes), zero past the images
            nb = int(base[0])
            bt = np.zeros((max(nb, 1), lanes), np.float32)
            bt[:nb, :nd] = fin.angular.T if nb else 0.0
            base = (base[0], base[1], self._const(bt, np.float32), base[3])
        self._kernel("finish_lanes" if lanes else "finish_images", p1, p2)(
            self.queue,
            (h, lanes // 8) if lanes else (h, nd),
            (1, 1) if self.cpu else None,
            decoded,
            *(i32(v) for v in (H, W, cy, cx, h, w) + ((nd, lanes) if lanes else ())),
            *(self._const(v, np.int32) for v in (by, ty, bx, tx)),
            self._const(np.zeros(1) if weights is None else weights, np.float32),
            i32(depth),
            *base,
            self._const(req.matrix, np.float32),
            np.float32(-np.inf if req.floor is None else req.floor),
            out,
        )

    def _base_args(self, fin: Finish | None) -> tuple:
        """The decode kernels' BASE_PARAMS: the components of ``fin``'s base (none without one)."""
        if fin is None or fin.channel is None or not len(fin.channel):
            return (i32(0), *(self._const(np.zeros(1), t) for t in (np.int32, np.float32, np.float32)))
        return (
            i32(len(fin.channel)),
            self._const(fin.channel, np.int32),
            self._const(fin.angular, np.float32),
            self._const(fin.spatial, np.float32),
        )

    def _channel(self, pc: PatchCoefficients, ens: Ensemble, mixes: Mixes, dp: int) -> tuple[cl.Buffer, ...]:
        """One channel's arguments of the decode kernels (kernels/decode.cl): U1, U2, the mixed
        rows of U3 and U4 (``dp`` wide), then its coefficients (laid out once per patch set)."""
        if len(pc.values) >= 2**31:
            raise Declined("too many coefficients for 32-bit device indices")
        coeffs = self._coeff_bufs.get(pc)
        if coeffs is None:
            order = spread(pc, ens.dims[3])
            at = pc.cell[order] | pc.l3[order] << 8 | pc.l4[order] << 20
            coeffs = tuple(
                self._const(a, t)
                for a, t in (
                    (pc.dictionary, np.int32),
                    (pc.starts, np.int32),
                    (at, np.uint32),
                    (pc.values[order], np.float32),
                )
            )
            self._coeff_bufs[pc] = coeffs
        u12 = self._per_ensemble(ens, "angular", lambda: tuple(self._const(f, np.float32) for f in ens.factors[:2]))
        rows = tuple(
            self._const(mixed_rows(u, idx, wt, dp), np.float32)
            for u, idx, wt in zip(ens.factors[2:], (mixes.light, mixes.view), (mixes.light_w, mixes.view_w))
        )
        return u12 + rows + coeffs

    def close(self) -> None:
        self.transfer_queue.finish()
        self.queue.finish()
        self._bufs.clear()


def border_taps(length: int, where: np.ndarray, depth: int) -> tuple[np.ndarray, np.ndarray]:
    """Per texel of one axis of the window (``length``), the border at local positions ``where``
    whose filter moves it and its tap for the ``finish_images`` kernel: k + 1 at b - 1 - k, -(k + 1) at
    b + k (k < depth), 0 where no border moves it (then its border is 0).

    >>> [v.tolist() for v in border_taps(8, np.array([4]), 2)]
    [[0, 0, 4, 4, 4, 4, 0, 0], [0, 0, 2, 1, -1, -2, 0, 0]]
    """
    border, tap = np.zeros(max(length, 1), np.int32), np.zeros(max(length, 1), np.int32)
    for k in range(depth):
        for t, value in ((np.asarray(where) - 1 - k, k + 1), (np.asarray(where) + k, -(k + 1))):
            ok = (t >= 0) & (t < length)
            border[t[ok]], tap[t[ok]] = np.asarray(where)[ok], value
    return border, tap


def spread(pc: PatchCoefficients, n4: int) -> np.ndarray:
    """The order in which the decode kernels read a channel's coefficients: per patch, by view
    index l4 (stable), so that successive adds into the patch's core mostly hit different cells
    and need not wait on each other (the coefficients of one l4 lie in different cells, or rows l3).

    >>> pc = PatchCoefficients(np.zeros(2), np.array([0, 4, 5]), np.zeros(5), np.zeros(5), np.array([2, 0, 1, 0, 0]), np.zeros(5))
    >>> spread(pc, 3).tolist()
    [1, 3, 2, 0, 4]
    """
    patch = np.repeat(np.arange(len(pc.starts) - 1, dtype=np.int64), np.diff(pc.starts))
    return np.argsort(patch * n4 + pc.l4, kind="stable")
