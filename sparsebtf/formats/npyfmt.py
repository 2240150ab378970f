"""NumPy ``.npy`` BTFs: an array (H, W, L, V, 3) plus a JSON sidecar naming the direction sets.

The sidecar ``NAME.json`` beside ``NAME.npy`` holds ``{"light": SET, "view": SET}`` where SET is
a built-in name (``"ubo2014"``) or ``{"theta_deg": [...], "phi_deg": [...]}``.
"""

from __future__ import annotations

import json
import math
import os
import tokenize
from pathlib import Path

import numpy as np

from ..btf import BTFMeta, Source
from ..directions import DirectionSet, builtin, from_file
from ..errors import CorruptFileError, FormatError

SIGNATURE = b"\x93NUMPY"


def _direction_set(spec: object, what: str, path: Path) -> DirectionSet:
    if isinstance(spec, str):
        return builtin(spec)
    if isinstance(spec, dict) and "theta_deg" in spec and "phi_deg" in spec:
        name, theta, phi = str(spec.get("name", what)), np.asarray(spec["theta_deg"]), np.asarray(spec["phi_deg"])
        return from_file(name, theta, phi, str(sidecar_path(path)))
    raise FormatError(f"{path}: sidecar entry {what!r} must be a set name or theta_deg/phi_deg lists")


HEADER_LIMIT = 2**20  # bytes of .npy header (numpy's own writer uses under 1 kB for any BTF)


def npy_header(path: str | Path) -> tuple[tuple[int, ...], bool, np.dtype, int]:
    """(shape, fortran_order, dtype, data offset) of a .npy file, reading only its header.

    >>> np.save(tmp / "a.npy", np.zeros((2, 3), np.float32))
    >>> npy_header(tmp / "a.npy")
    ((2, 3), False, dtype('float32'), 128)
    """
    with open(path, "rb") as f:
        version = np.lib.format.read_magic(f)
        # numpy reads the header's declared length before checking it: a 4-byte length in a
        # 3 kB file made it allocate 632 MB, so the length is checked against the file first
        width = 2 if version == (1, 0) else 4
        raw = f.read(width)
        declared = int.from_bytes(raw, "little") if len(raw) == width else -1
        room = os.fstat(f.fileno()).st_size - f.tell()
        if not 0 <= declared <= min(room, HEADER_LIMIT):
            raise FormatError(f"{path}: not a readable .npy file (its header claims {declared} bytes, {room} follow)")
        f.seek(-width, os.SEEK_CUR)
        read = np.lib.format.read_array_header_1_0 if version == (1, 0) else np.lib.format.read_array_header_2_0
        shape, fortran, dtype = read(f, max_header_size=HEADER_LIMIT)
        return tuple(shape), bool(fortran), np.dtype(dtype), f.tell()


def sidecar_path(path: Path) -> Path:
    """Where the direction sets of ``NAME.npy`` live: ``NAME.json`` beside it.

    >>> sidecar_path(Path("dir/m.npy")).as_posix()
    'dir/m.json'
    """
    return path.with_suffix(".json")


def sampling_for(n: int, path: Path, what: str) -> DirectionSet:
    """The ``what`` (light or view) direction set of a .npy with ``n`` directions: from its sidecar,
    else the built-in set with that count, else an error naming the file.

    >>> sampling_for(151, tmp / "none.npy", "light").name
    'ubo2014'
    """
    for name in ("ubo2014", "ubo2003"):
        if len(builtin(name)) == n:
            return builtin(name)
    raise FormatError(
        f"{path}: {n} {what} directions match no built-in set and there is no sidecar "
        f"{sidecar_path(path).name} naming them"
    )


class NpySource:
    """Lazy reader: each texel row segment is one ``pread``; no memory map is held.

    >>> src = NpySource(write_npy(tiny, tmp / "m.npy"))
    >>> src.meta.light.name, bool(np.array_equal(src.angular_image(1, 1), tiny.angular_image(1, 1)))
    ('tiny', True)
    """

    def __init__(self, path: str | Path, light: DirectionSet | None = None, view: DirectionSet | None = None):
        self.path = Path(path)
        self.name = str(self.path)
        try:
            shape, fortran, dtype, self._offset = npy_header(self.path)
        except FormatError:  # already says what is wrong
            raise
        except (ValueError, OSError, SyntaxError, TypeError, MemoryError, RecursionError, tokenize.TokenError) as err:
            # numpy parses the header with the tokenizer: a malformed one raises any of these
            raise FormatError(
                f"{self.path}: not a readable .npy file (malformed header: {type(err).__name__})"
            ) from err
        if any(not isinstance(n, int) or n < 0 for n in shape):
            raise FormatError(f"{self.path}: the header's shape {shape} has a negative dimension")
        if any(n == 0 for n in shape) or math.prod(shape) * dtype.itemsize > 2**62:
            raise FormatError(f"{self.path}: the header's shape {shape} is empty or too large to be a BTF")
        self._file = open(self.path, "rb")
        if fortran or len(shape) != 5 or shape[4] != 3:
            raise FormatError(
                f"{self.path}: expected a C-order array (H, W, L, V, 3), found shape {shape}"
                + (" in Fortran order" if fortran else "")
            )
        if dtype.kind != "f":
            raise FormatError(f"{self.path}: samples must be floating point, found {dtype}")
        self.dtype = dtype
        expected = self._offset + int(np.prod(shape)) * dtype.itemsize
        size = os.fstat(self._file.fileno()).st_size
        if size != expected:
            raise CorruptFileError(
                f"{self.path}: {size} bytes but the header's shape {shape} needs {expected} "
                f"({'truncated' if size < expected else 'trailing bytes'} from byte offset {min(size, expected)})"
            )
        H, W, L, V, _ = shape
        side = sidecar_path(self.path)
        if light is None or view is None:
            if side.exists():
                try:
                    spec = json.loads(side.read_text())
                except (ValueError, UnicodeDecodeError) as err:
                    raise CorruptFileError(
                        f"{side}: the sidecar of {self.path.name} is not valid JSON ({err})"
                    ) from err
                if not isinstance(spec, dict):
                    raise CorruptFileError(f"{side}: the sidecar of {self.path.name} must be a JSON object")
                light = light or _direction_set(spec.get("light"), "light", side)
                view = view or _direction_set(spec.get("view"), "view", side)
            else:
                light = light or sampling_for(L, self.path, "light")
                view = view or sampling_for(V, self.path, "view")
        if len(light) != L or len(view) != V:
            raise FormatError(
                f"{self.path}: array has {L} lights x {V} views but the direction sets have {len(light)} x {len(view)}"
            )
        self.meta = BTFMeta(H, W, light, view, {"format": "npy"})
        self._texel = L * V * 3

    def read_texels(self, y0: int, y1: int, x0: int, x1: int) -> np.ndarray:
        W = self.meta.width
        n = (x1 - x0) * self._texel
        out = np.empty((y1 - y0, n), dtype=self.dtype)
        for i, y in enumerate(range(y0, y1)):
            off = self._offset + (y * W + x0) * self._texel * self.dtype.itemsize
            os.preadv(self._file.fileno(), [memoryview(out[i]).cast("B")], off)
        shape = (y1 - y0, x1 - x0, self.meta.n_light, self.meta.n_view, 3)
        return out.reshape(shape).astype(np.float32, copy=False)

    def angular_image(self, light: int, view: int) -> np.ndarray:
        mm = np.load(self.path, mmap_mode="r")
        try:
            return np.array(mm[:, :, light, view, :], dtype=np.float32)
        finally:
            del mm

    def close(self) -> None:
        self._file.close()


def write_npy(source: Source, path: str | Path, dtype: str = "float32", progress=None) -> Path:
    """Stream ``source`` into ``path`` (.npy) and its direction sidecar, one texel row at a time.

    >>> NpySource(write_npy(tiny, tmp / "m.npy")).meta.n_view
    4
    """
    path = Path(path)
    m = source.meta
    shape = (m.height, m.width, m.n_light, m.n_view, 3)
    arr = np.lib.format.open_memmap(path, mode="w+", dtype=np.dtype(dtype), shape=shape)
    del arr
    offset = npy_header(path)[3]
    row_bytes = m.width * m.n_light * m.n_view * 3 * np.dtype(dtype).itemsize
    with open(path, "r+b") as f:
        for y in range(m.height):
            row = np.ascontiguousarray(source.read_texels(y, y + 1, 0, m.width), dtype=dtype)
            os.pwrite(f.fileno(), row.data, offset + y * row_bytes)
            if progress:
                progress(y + 1, m.height)
    sidecar_path(path).write_text(json.dumps({"light": m.light.to_dict(), "view": m.view.to_dict()}))
    return path
