"""UBO2014 ``.btf`` files: Bonn's DFMF format (decorrelated full matrix factorisation).

Per colour channel the file holds a factorisation of the (views x lights) x (width x height)
sample matrix: U (rows x K) and SxV (cols x K), row-major, little-endian; a sample is
``sum_k U[v * L + l, k] * SxV[y * W + x, k]``. The K singular values are stored too but are already
folded into SxV (as Bonn's btflib evaluates it), so they do not scale samples. Texel row y is
image row y, top row first (btflib's ``xy = y * W + x``; btf-extractor's images use the same rows).

Colour models: 0 (RGB) and 11 (log-luminance YUV as btflib decodes it:
Y = exp(c0) - 1e-5, U = c1 Y + 1e-5, V = c2 Y + 1e-5, then YUV -> RGB). Others are rejected.
Factorised data reconstructs with small negative ringing; those samples are clamped to zero and
counted in ``meta.extra["clamped_negative"]``.
"""

from __future__ import annotations

import os
import struct
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..btf import BTFMeta, Source
from ..directions import from_file
from ..errors import CorruptFileError, FormatError

SIGNATURES = (b"!DFMF08FCR", b"!DFMF08FC")
SCALAR = {2: np.dtype("<f2"), 4: np.dtype("<f4"), 8: np.dtype("<f8")}
COLOR_MODELS = {0: "RGB", 11: "log-YUV"}
DRR_EPS = 1e-5
#: btflib's YUV -> RGB for colour model 11.
_YUV11_TO_RGB = np.array([[1.0, 0.0, 1.13983], [1.0, -0.39465, -0.5806], [1.0, 2.03211, 0.0]])


@dataclass
class _Channel:
    dtype: np.dtype
    k: int
    u: np.ndarray  # (rows, K) float32, in memory (rows = views x lights is small)
    sxv_offset: int  # byte offset of SxV (cols x K) in the file


class _Reader:
    """Bounds-checked little-endian cursor that names the byte offset of every failure."""

    def __init__(self, f, path: Path, size: int):
        self.f, self.path, self.size = f, path, size

    @property
    def pos(self) -> int:
        return self.f.tell()

    def read(self, n: int, what: str) -> bytes:
        pos = self.pos
        if n < 0 or pos + n > self.size:
            raise CorruptFileError(
                f"{self.path}: truncated at byte offset {pos} reading {what} ({n} bytes needed, {self.size - pos} left)"
            )
        return self.f.read(n)

    def u32(self, what: str) -> int:
        return struct.unpack("<I", self.read(4, what))[0]

    def i32(self, what: str) -> int:
        return struct.unpack("<i", self.read(4, what))[0]

    def f32(self, n: int, what: str) -> np.ndarray:
        raw = np.frombuffer(self.read(4 * n, what), dtype="<f4")
        with np.errstate(invalid="ignore"):  # a signalling NaN's bits: the values are checked where they are used
            return raw.astype(np.float64)


def _angles(theta_phi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    theta = np.degrees(theta_phi[:, 0])
    phi = np.degrees(theta_phi[:, 1])
    phi = (phi + 180.0) % 360.0 - 180.0
    return np.round(theta, 4), np.round(phi, 4)


class DFMFSource:
    """Lazy reader: U of each channel in memory, SxV rows read per texel rectangle.

    >>> src = DFMFSource(write_dfmf(tiny, tmp / "m.btf"))
    >>> src.meta.width, src.read_texels(1, 2, 0, 6).shape
    (6, (1, 6, 4, 4, 3))
    """

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self.name = str(self.path)
        self._file = open(self.path, "rb")
        size = os.fstat(self._file.fileno()).st_size
        r = _Reader(self._file, self.path, size)
        head = r.read(min(10, size), "signature")
        if head.startswith(SIGNATURES[0]):
            rotations = True
        elif head[:9] == SIGNATURES[1]:
            rotations = False
            self._file.seek(9)
        else:
            raise FormatError(f"{self.path}: not a DFMF .btf file (signature {head[:10]!r}, expected '!DFMF08FC[R]')")
        extra: dict = {"format": "btf"}
        start = r.pos
        meta_size = r.u32("meta block size")
        version = r.u32("meta version")
        extra["version"] = version
        for key in ("measurement_setup", "image_sensor", "light_source"):
            extra[key] = r.read(80, key).split(b"\0")[0].decode("latin-1")
        extra["ppmm"] = float(r.f32(1, "pixels per mm")[0])
        extra["rgb_scale"] = r.f32(3, "RGB scale").tolist()
        if version > 1:
            extra["cosine_flag"] = r.u32("cosine flag")
        if version > 2:
            extra["xml"] = r.read(r.u32("XML size"), "XML string").decode("utf-8", "replace")
        if version > 3:
            n_ch = r.u32("channel count")
            extra["channel_names"] = [
                r.read(r.u32("channel name size"), "channel name").decode("latin-1") for _ in range(n_ch)
            ]
            if n_ch != 3:
                raise FormatError(f"{self.path}: {n_ch} colour channels, only 3 are supported")
        if r.pos != start + meta_size:
            raise CorruptFileError(
                f"{self.path}: meta block at byte offset {start} says {meta_size} bytes but its "
                f"fields end at offset {r.pos} (version {version})"
            )
        n_view = r.u32("view count")
        if n_view == 0 or n_view * 12 > size:
            raise CorruptFileError(f"{self.path}: implausible view count {n_view} at byte offset {r.pos - 4}")
        views = np.empty((n_view, 2))
        lights = None
        for v in range(n_view):
            views[v] = r.f32(2, f"view {v} direction")
            pos = r.pos
            n_light = r.u32(f"light count of view {v}")
            if n_light == 0 or n_light * 8 > size:
                raise CorruptFileError(f"{self.path}: implausible light count {n_light} at byte offset {pos}")
            lv = r.f32(2 * n_light, f"light directions of view {v}").reshape(n_light, 2)
            if lights is None:
                lights = lv
            elif lv.shape != lights.shape or not np.allclose(lv, lights, atol=1e-6):
                raise FormatError(
                    f"{self.path}: view {v} (byte offset {pos}) has a light list different from view 0 "
                    f"({n_light} vs {len(lights)} lights); DFMF needs one light list for all views"
                )
        width = r.u32("width")
        height = r.u32("height")
        if rotations:
            n_rot = r.u32("rotation count")
            extra["rotations"] = r.f32(9 * n_rot, "rotations").reshape(n_rot, 3, 3).tolist()
        r.u32("maximum component count")
        model_pos = r.pos
        self.color_model = r.i32("colour model")
        if self.color_model not in COLOR_MODELS:
            raise FormatError(
                f"{self.path}: colour model {self.color_model} at byte offset {model_pos} is not "
                f"supported (supported: {', '.join(f'{k} {v}' for k, v in COLOR_MODELS.items())})"
            )
        extra["color_model"] = self.color_model
        extra["color_mean"] = r.f32(3, "colour mean").tolist()
        extra["color_transform"] = r.f32(9, "colour transform").tolist()
        assert lights is not None
        L, V = len(lights), n_view
        rows, cols = V * L, width * height
        self._channels: list[_Channel] = []
        for c in range(3):
            pos = r.pos
            scalar = r.read(1, f"channel {c} scalar size")[0]
            if scalar not in SCALAR:
                raise CorruptFileError(
                    f"{self.path}: channel {c} scalar size {scalar} at byte offset {pos} (expected 2, 4 or 8)"
                )
            dt = SCALAR[scalar]
            k = r.u32(f"channel {c} component count")
            nr = r.u32(f"channel {c} row count")
            nc = r.u32(f"channel {c} column count")
            if nr != rows or nc != cols:
                raise CorruptFileError(
                    f"{self.path}: channel {c} at byte offset {pos} is {nr} x {nc}, expected "
                    f"views x lights = {rows} by width x height = {cols}"
                )
            if k == 0 or k > min(rows, cols):
                raise CorruptFileError(f"{self.path}: channel {c} has {k} components (1..{min(rows, cols)} allowed)")
            r.read(k * dt.itemsize, f"channel {c} scale values")
            u = np.frombuffer(r.read(rows * k * dt.itemsize, f"channel {c} U"), dtype=dt).reshape(rows, k)
            sxv_offset = r.pos
            need = cols * k * dt.itemsize
            if sxv_offset + need > size:
                raise CorruptFileError(
                    f"{self.path}: truncated in channel {c} SxV starting at byte offset {sxv_offset} "
                    f"({need} bytes needed, {size - sxv_offset} left)"
                )
            self._file.seek(need, os.SEEK_CUR)
            if not np.all(np.isfinite(u)):
                raise CorruptFileError(f"{self.path}: channel {c} U holds non-finite values")
            self._channels.append(_Channel(dt, k, u.astype(np.float32), sxv_offset))
        if r.pos != size:
            raise CorruptFileError(f"{self.path}: {size - r.pos} unexpected trailing bytes after byte offset {r.pos}")
        lt, lp = _angles(lights)
        vt, vp = _angles(views)
        light_set = from_file("file-light", lt, lp, str(self.path))
        view_set = from_file("file-view", vt, vp, str(self.path))
        extra["clamped_negative"] = 0
        self.meta = BTFMeta(int(height), int(width), light_set, view_set, extra)

    def _sxv(self, c: int, y0: int, y1: int, x0: int, x1: int) -> np.ndarray:
        ch = self._channels[c]
        W = self.meta.width
        row = ch.k * ch.dtype.itemsize
        out = np.empty((y1 - y0, (x1 - x0) * ch.k), dtype=ch.dtype)
        for i, y in enumerate(range(y0, y1)):
            os.preadv(self._file.fileno(), [memoryview(out[i]).cast("B")], ch.sxv_offset + (y * W + x0) * row)
        sxv = out.reshape(-1, ch.k).astype(np.float32)
        if not np.all(np.isfinite(sxv)):
            raise CorruptFileError(f"{self.path}: channel {c} SxV holds non-finite values in texel rows {y0}..{y1 - 1}")
        return sxv

    def _to_rgb(self, ch: np.ndarray, clamp: bool = True) -> np.ndarray:
        """(..., 3) decoded channels -> linear RGB, per the file's colour model; negative
        samples clamped to zero (and counted) unless ``clamp`` is off."""
        if self.color_model == 11:
            y = np.exp(ch[..., 0]) - DRR_EPS
            yuv = np.stack([y, ch[..., 1] * y + DRR_EPS, ch[..., 2] * y + DRR_EPS], axis=-1)
            ch = yuv @ _YUV11_TO_RGB.T.astype(np.float32)
        neg = ch < 0
        if clamp and neg.any():
            self.meta.extra["clamped_negative"] += int(neg.sum())
            ch = np.maximum(ch, 0)
        return ch.astype(np.float32, copy=False)

    def read_texels(self, y0: int, y1: int, x0: int, x1: int) -> np.ndarray:
        L, V = self.meta.n_light, self.meta.n_view
        out = np.empty((y1 - y0, x1 - x0, L, V, 3), np.float32)
        for c, ch in enumerate(self._channels):
            vals = self._sxv(c, y0, y1, x0, x1) @ ch.u.T  # (texels, V*L), view-major
            out[..., c] = vals.reshape(y1 - y0, x1 - x0, V, L).transpose(0, 1, 3, 2)
        return self._to_rgb(out)

    def angular_image(self, light: int, view: int) -> np.ndarray:
        H, W = self.meta.height, self.meta.width
        row = view * self.meta.n_light + light
        img = np.empty((H, W, 3), np.float32)
        for c, ch in enumerate(self._channels):
            img[..., c] = (self._sxv(c, 0, H, 0, W) @ ch.u[row]).reshape(H, W)
        return self._to_rgb(img)

    def close(self) -> None:
        self._file.close()


def _write_head(f, m: BTFMeta, k_max: int) -> None:
    """Signature, meta block, directions, size and colour model 0 (RGB): all before channel 0."""
    L, V = m.n_light, m.n_view
    f.write(SIGNATURES[0])
    meta_block = struct.pack("<I", 2)
    for key in ("measurement_setup", "image_sensor", "light_source"):
        meta_block += str(m.extra.get(key, "sparsebtf"))[:79].encode("latin-1").ljust(80, b"\0")
    meta_block += struct.pack("<f", float(m.extra.get("ppmm", 0.0)))
    meta_block += struct.pack("<3f", *m.extra.get("rgb_scale", [1.0, 1.0, 1.0]))
    meta_block += struct.pack("<I", 0)
    f.write(struct.pack("<I", 4 + len(meta_block)) + meta_block)
    lights = np.radians(np.stack([m.light.theta_deg, m.light.phi_deg], 1)).astype("<f4")
    f.write(struct.pack("<I", V))
    for v in range(V):
        f.write(np.radians([m.view.theta_deg[v], m.view.phi_deg[v]]).astype("<f4").tobytes())
        f.write(struct.pack("<I", L) + lights.tobytes())
    f.write(struct.pack("<II", m.width, m.height))
    f.write(struct.pack("<I", 0))  # no rotations
    f.write(struct.pack("<Ii", k_max, 0) + struct.pack("<3f", 0, 0, 0) + np.eye(3, dtype="<f4").tobytes())


def _write_channel_head(f, scalar: int, u: np.ndarray, cols: int, scales: np.ndarray | None = None) -> None:
    """A channel's scalar size, shape, scale values (informative: btflib folds them into SxV)
    and U (rows x K, row v * L + l); SxV (cols x K) follows."""
    dt = SCALAR[scalar]
    rows, k = u.shape
    f.write(struct.pack("<BIII", scalar, k, rows, cols))
    scales = np.ones(k) if scales is None else np.minimum(np.asarray(scales), np.finfo(dt).max)  # informative only
    f.write(scales.astype(dt).tobytes())
    f.write(np.ascontiguousarray(u, dtype=dt).tobytes())


def write_factors(path: str | Path, meta: BTFMeta, factors: list[tuple[np.ndarray, np.ndarray, int]]) -> Path:
    """Write a per-RGB-channel factorisation as a DFMF .btf (colour model 0), atomically.

    ``factors``: for R, G, B each (U, SxV, scalar bytes): U is (V * L, K) with row v * L + l,
    SxV is (height * width, K) with row y * width + x; channels may differ in K and scalar size.

    >>> m = tiny.meta
    >>> u, s = np.ones((m.n_view * m.n_light, 1)), np.full((m.height * m.width, 1), 0.5)
    >>> src = DFMFSource(write_factors(tmp / "f.btf", m, [(u, s, 2)] * 3))
    >>> float(src.angular_image(1, 2)[0, 0, 0])
    0.5
    """
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as f:
        _write_head(f, meta, max(u.shape[1] for u, _, _ in factors))
        for u, sxv, scalar in factors:
            _write_channel_head(f, scalar, u, len(sxv), np.sqrt((np.asarray(sxv, np.float64) ** 2).sum(0)))
            f.write(np.ascontiguousarray(sxv, dtype=SCALAR[scalar]).tobytes())
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    return path


def write_dfmf(source: Source, path: str | Path, scalar: int = 4, progress=None) -> Path:
    """Write ``source`` as a DFMF .btf (colour model 0) holding it exactly.

    The factorisation is the trivial exact one - U = identity and SxV = the samples when
    views x lights <= texels, else U = the samples and SxV = identity - so the file round-trips
    losslessly at the chosen scalar size (4 = float32 by default; 2 = half as in UBO2014).

    >>> src = DFMFSource(write_dfmf(tiny, tmp / "m.btf"))
    >>> bool(np.array_equal(src.angular_image(2, 1), tiny.angular_image(2, 1)))
    True
    """
    path = Path(path)
    m = source.meta
    L, V, H, W = m.n_light, m.n_view, m.height, m.width
    rows, cols = V * L, W * H
    dt = SCALAR[scalar]
    by_texel = rows <= cols
    k = rows if by_texel else cols
    with open(path, "wb") as f:
        _write_head(f, m, k)
        for c in range(3):
            if by_texel:
                _write_channel_head(f, scalar, np.eye(rows), cols)
                for y in range(H):
                    t = source.read_texels(y, y + 1, 0, W)[0, :, :, :, c]  # (W, L, V)
                    f.write(np.ascontiguousarray(t.transpose(0, 2, 1), dtype=dt).tobytes())
                    if progress:
                        progress(c * H + y + 1, 3 * H)
            else:
                f.write(struct.pack("<BIII", scalar, k, rows, cols))
                f.write(np.ones(k, dt).tobytes())
                for v in range(V):
                    for l in range(L):
                        f.write(source.angular_image(l, v)[..., c].astype(dt).tobytes())
                f.write(np.eye(cols, dtype=dt).tobytes())
    return path
