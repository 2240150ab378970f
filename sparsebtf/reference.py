"""The original SparseBTF release's encoded materials (``Coeffs_*.bin`` + ``*_mean_std.bin``).

Layout (little-endian): int16[4] data-point dims; int16[nnz][4] 0-based (l1, l2, l3, l4) per
coefficient; int16[n] 1-based dictionary per patch; int16[n] non-zero count per patch;
float16[nnz] values, grouped by patch. Patches with no coefficient carry dictionary index 0
(no dictionary); they are read as dictionary 0 with count 0.

Settled (``tests/test_reference.py``): the mean/std files list angular images view-major,
index v * 151 + l, like Bonn's DFMF rows. Evidence: averaged over the other index, one index's
mean falls with cos(theta) and the other's rises with it, on both materials and in both mean and
std; only light carries the cos(theta_l) irradiance factor, so the rising one is light, and it is
the second (fastest-varying) index.

Open: the patch order over the 40 x 40 grid and the texel order inside a patch. None of the 32
combinations tried (row- or column-major grid, each of U1..U4 used as stored or transposed) decodes
the released U/V coefficients to images that are coherent across patch borders (border jumps stay
2.5-4.5 x the interior ones), so the spatial layout of these files is not yet understood.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .archive import ChannelData
from .errors import CorruptFileError

#: How the mean/std files order the 22,801 angular images (settled by a test; see module docstring).
ANGULAR_ORDER = "view-major"


@dataclass
class ReferenceChannel:
    dims: tuple[int, int, int, int]
    data: ChannelData


def read_coeffs(path: str | Path) -> ReferenceChannel:
    raw = Path(path).read_bytes()
    dims = tuple(int(d) for d in np.frombuffer(raw[:8], "<i2"))
    body = len(raw) - 8
    # 8 nnz + 2 nnz + 4 n = body, with n patches: try the n that makes nnz integral.
    for n in (1600,):
        nnz, rem = divmod(body - 4 * n, 10)
        if rem == 0 and nnz >= 0:
            break
    else:
        raise CorruptFileError(f"{path}: size {len(raw)} fits no patch count")
    off = 8
    loc4 = np.frombuffer(raw[off: off + 8 * nnz], "<i2").reshape(nnz, 4).astype(np.int64)
    off += 8 * nnz
    dic = np.maximum(np.frombuffer(raw[off: off + 2 * n], "<i2").astype(np.int64) - 1, 0)
    off += 2 * n
    cnt = np.frombuffer(raw[off: off + 2 * n], "<i2").astype(np.int64)
    off += 2 * n
    vals = np.frombuffer(raw[off: off + 2 * nnz], "<f2").astype(np.float32)
    if cnt.sum() != nnz:
        raise CorruptFileError(f"{path}: counts sum to {cnt.sum()}, {nnz} coefficients stored")
    flat = np.ravel_multi_index(tuple(loc4.T), dims)
    return ReferenceChannel(dims, ChannelData(dic, cnt, flat, vals))  # type: ignore[arg-type]


def read_mean_std(path: str | Path, n_light: int = 151, n_view: int = 151) -> np.ndarray:
    """(2, L, V) mean and std of one channel, reordered to (light, view)."""
    v = np.fromfile(path, "<f8")
    if v.size != 2 * n_light * n_view:
        raise CorruptFileError(f"{path}: {v.size} values, expected {2 * n_light * n_view}")
    v = v.reshape(2, n_view, n_light).transpose(0, 2, 1) if ANGULAR_ORDER == "view-major" else v.reshape(2, n_light, n_view)
    return v
