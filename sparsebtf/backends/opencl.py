"""The OpenCL backend (pyopencl host side; kernels in ``kernels/*.cl``).

Projection and reconstruction run on the device as the numpy backend's three products (the
kron(U1, U2) spatial product, the mode-4 right product, the batched mode-3 product) through one
register-tiled GEMM kernel. Thresholding and compaction currently run on the host with the
reference code, on the coefficients read back, so results match numpy's rule exactly.

Device: ``SPARSEBTF_OPENCL_DEVICE`` (``platform:device`` indices or a name substring), default a
GPU if present, else the first CPU device.
"""
from __future__ import annotations

import os
from importlib import resources

import numpy as np

try:
    import pyopencl as cl
except ImportError as err:  # re-raised as BackendUnavailableError by get_backend
    raise ImportError(f"pyopencl is not importable: {err}") from err

from ..ensemble import Ensemble
from ..errors import BackendUnavailableError
from .base import Encoded, choose_dictionary
from .numpy_backend import threshold


def pick_device(spec: str | None = None) -> "cl.Device":
    spec = spec if spec is not None else os.environ.get("SPARSEBTF_OPENCL_DEVICE", "")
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


class OpenCLBackend:
    name = "opencl"

    def __init__(self, device: "cl.Device | None" = None):
        self.device = device or pick_device()
        self.ctx = cl.Context([self.device])
        self.queue = cl.CommandQueue(self.ctx)
        gpu = bool(self.device.type & cl.device_type.GPU)
        self.tm, self.tn = (4, 4) if gpu else (4, 8)
        src = resources.files("kernels").joinpath("gemm.cl").read_text()
        self.prg = cl.Program(self.ctx, src).build(options=[f"-DTM={self.tm}", f"-DTN={self.tn}"])
        self._gemm = self.prg.gemm
        self._bufs: dict[str, tuple[int, "cl.Buffer"]] = {}

    def _buf(self, name: str, nbytes: int) -> "cl.Buffer":
        """A device buffer reused across batches, grown when needed."""
        have = self._bufs.get(name)
        if have is None or have[0] < nbytes:
            if nbytes > self.device.max_mem_alloc_size:
                from .base import Declined

                raise Declined(f"buffer {name} of {nbytes} bytes exceeds the device's allocation limit")
            self._bufs[name] = (nbytes, cl.Buffer(self.ctx, cl.mem_flags.READ_WRITE, max(nbytes, 4)))
        return self._bufs[name][1]

    def _mm(self, a, b, c, m: int, n: int, k: int, batch: int, inner: int, sa=(0, 0), sb=(0, 0), sc=(0, 0),
            offs=(0, 0, 0)) -> None:
        """C = A @ B for ``batch`` slices; offsets and (outer, inner) strides in floats."""
        gs = (-(-n // self.tn), -(-m // self.tm), batch)
        self._gemm(self.queue, gs, None, a, b, c, *(np.int64(o) for o in offs),
                   np.int32(m), np.int32(n), np.int32(k), np.int32(inner), *(np.int64(v) for v in (*sa, *sb, *sc)))

    def _mode_products(self, x_buf, out_buf, out_off: int, out_stride: int, b: int, dims, mats, transpose: bool) -> None:
        """out[b] (at out_off + b * out_stride floats) = x[b] times the four matrices on the device."""
        n1, n2, n3, n4 = dims
        u1, u2, u3, u4 = mats
        a12 = np.kron(u1, u2)
        a12, a3, a4 = (a12.T, u3.T, u4) if transpose else (a12, u3, u4.T)
        n12, n34 = n1 * n2, n3 * n4
        mats_buf = self._buf("mats", 4 * (n12 * n12 + n3 * n3 + n4 * n4))
        host = np.concatenate([np.ascontiguousarray(m, np.float32).reshape(-1) for m in (a12, a3, a4)])
        cl.enqueue_copy(self.queue, mats_buf, host)
        t1 = self._buf("t1", 4 * b * n12 * n34)
        t2 = self._buf("t2", 4 * b * n12 * n34)
        # modes 1+2: t1[b] = a12 (n12 x n12) @ x[b] (n12 x n34)
        self._mm(mats_buf, x_buf, t1, n12, n34, n12, b, 1, sb=(n12 * n34, 0), sc=(n12 * n34, 0))
        # mode 4: t2 = t1 (b n12 n3 x n4) @ a4 (n4 x n4)
        self._mm(t1, mats_buf, t2, b * n12 * n3, n4, n4, 1, 1, offs=(0, n12 * n12 + n3 * n3, 0))
        # mode 3: out[slice] = a3 (n3 x n3) @ t2[slice] (n3 x n4), slice = (b, p)
        self._mm(mats_buf, t2, out_buf, n3, n4, n3, b * n12, n12,
                 sb=(n12 * n34, n34), sc=(out_stride, n34), offs=(n12 * n12, 0, out_off))

    def project(self, x: np.ndarray, ens: Ensemble) -> np.ndarray:
        x = np.ascontiguousarray(x, dtype=np.float32)
        b = x.shape[0]
        n = int(np.prod(x.shape[1:]))
        xb = self._buf("x", x.nbytes)
        cl.enqueue_copy(self.queue, xb, x)
        out = self._buf("s", 4 * b * ens.k * n)
        for k in range(ens.k):
            self._mode_products(xb, out, k * n, ens.k * n, b, x.shape[1:], tuple(f[k] for f in ens.factors), True)
        s = np.empty((b, ens.k) + x.shape[1:], np.float32)
        cl.enqueue_copy(self.queue, s, out)
        self.queue.finish()
        return s

    def encode(self, x: np.ndarray, ens: Ensemble, tau: int, eps: float) -> Encoded:
        s = self.project(x, ens)
        b, k = s.shape[:2]
        eps_sum = eps * int(np.prod(s.shape[2:]))
        counts = np.zeros((b, k), np.int64)
        tails = np.zeros((b, k))
        cands = {}
        for i in range(b):
            for j in range(k):
                counts[i, j], tails[i, j], loc, val = threshold(s[i, j], tau, eps_sum)
                cands[i, j] = (loc, val)
        choice = choose_dictionary(counts, tails, tau)
        chosen = counts[np.arange(b), choice]
        locs = [cands[i, int(choice[i])][0][: chosen[i]] for i in range(b)]
        vals = [cands[i, int(choice[i])][1][: chosen[i]] for i in range(b)]
        return Encoded(choice, chosen, tails[np.arange(b), choice], np.concatenate(locs).astype(np.int64),
                       np.concatenate(vals).astype(np.float32), counts, tails)

    def reconstruct(self, dictionary, counts, locations, values, ens: Ensemble) -> np.ndarray:
        b = len(counts)
        n = int(np.prod(ens.dims))
        s = np.zeros((b, n), np.float32)
        s[np.repeat(np.arange(b), counts), locations] = values
        out = np.empty((b,) + ens.dims, np.float32)
        for k in np.unique(dictionary):
            sel = np.flatnonzero(dictionary == k)
            xs = np.ascontiguousarray(s[sel])
            xb = self._buf("x", xs.nbytes)
            cl.enqueue_copy(self.queue, xb, xs)
            ob = self._buf("s", xs.nbytes)
            self._mode_products(xb, ob, 0, n, len(sel), ens.dims, tuple(f[k] for f in ens.factors), False)
            res = np.empty((len(sel),) + ens.dims, np.float32)
            cl.enqueue_copy(self.queue, res, ob)
            self.queue.finish()
            out[sel] = res
        return out

    def close(self) -> None:
        self._bufs.clear()
        self.queue.finish()
