"""The original SparseBTF release's encoded materials (``Coeffs_*.bin`` + ``*_mean_std.bin``).

Layout (little-endian), as the release's ``mat2bin.m`` writes it and its renderer
(``shader/BTFLoader.cpp``) reads it: int16[4] data-point dims; int16[nnz][4] 0-based (l1, l2, l3,
l4) per coefficient; int16[n] **0-based** dictionary per patch; int16[n] non-zero count per patch;
float16[nnz] values, grouped by patch.

Settled by ``tests/test_reference.py`` (and consistent with the release's ``DataBTF4D.inl`` and
renderer):

* dictionary indices are 0-based (the files hold index 0 on patches with 64 coefficients; a
  1-based reading decodes those with the wrong dictionary and gives patch-periodic images);
* the 1600 patches run column-major over the 40 x 40 grid (file patch p is grid row p % 40,
  column p // 40: ``im2col`` on a MATLAB-ordered image), and inside a patch l1 is the texel row,
  l2 the column, l3 the light, l4 the view;
* the mean/std files list angular images view-major, index v * 151 + l, and one mean/std serves
  all three channels: value = normalised * std + mean.

Only U and V were released (the Y files were too large), so an imported archive carries zero Y
coefficients: Y decodes to the per-image mean and only the chroma channels are real data.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .archive import CHANNELS, ChannelData, write_archive
from .btf import BTFMeta
from .coding import FINE_FRACTION, quantisation_steps
from .ensemble import Ensemble
from .errors import CorruptFileError, ParameterError


@dataclass
class ReferenceChannel:
    dims: tuple[int, int, int, int]
    data: ChannelData


def read_coeffs(
    path: str | Path, texture: tuple[int, int] = (400, 400), grid_order: str = "column"
) -> ReferenceChannel:
    """One channel's coefficients, reordered to this package's conventions: patches row-major over
    the grid, each patch's coefficients in descending magnitude, flat C-order locations.

    ``grid_order`` defaults to the release's column-major grid (module docstring); ``"row"``
    exists so a test can show that the alternative decodes to incoherent images. The texture size
    is not in the file (the release's renderer assumes 400 x 400).

    >>> (tmp / "c.bin").write_bytes(b"abc")
    3
    >>> read_coeffs(tmp / "c.bin")
    Traceback (most recent call last):
    ...
    sparsebtf.errors.CorruptFileError: ...c.bin: 3 bytes, too short for the 8-byte dims header
    """
    path = Path(path)
    raw = path.read_bytes()
    if len(raw) < 8:
        raise CorruptFileError(f"{path}: {len(raw)} bytes, too short for the 8-byte dims header")
    dims = tuple(int(d) for d in np.frombuffer(raw[:8], "<i2"))
    if min(dims) <= 0 or texture[0] % dims[0] or texture[1] % dims[1]:
        raise CorruptFileError(f"{path}: dims {dims} at byte 0 do not tile a {texture[0]} x {texture[1]} texture")
    rows, cols = texture[0] // dims[0], texture[1] // dims[1]
    n = rows * cols
    nnz, rem = divmod(len(raw) - 8 - 4 * n, 10)  # 8 (locations) + 2 (value) bytes per coefficient
    if rem or nnz < 0:
        raise CorruptFileError(f"{path}: {len(raw)} bytes do not fit {n} patches (8 + 4 * {n} + 10 * nnz)")
    off = 8
    loc4 = np.frombuffer(raw, "<i2", 4 * nnz, off).reshape(nnz, 4).astype(np.int64)
    bad = np.nonzero(((loc4 < 0) | (loc4 >= np.array(dims))).any(axis=1))[0]
    if bad.size:
        raise CorruptFileError(
            f"{path}: coefficient {bad[0]} (byte offset {off + 8 * bad[0]}) has location "
            f"{loc4[bad[0]].tolist()} outside {dims}"
        )
    off += 8 * nnz
    dic = np.frombuffer(raw, "<i2", n, off).astype(np.int64)
    cnt = np.frombuffer(raw, "<i2", n, off + 2 * n).astype(np.int64)
    vals = np.frombuffer(raw, "<f2", nnz, off + 4 * n).astype(np.float32)
    if (cnt < 0).any() or cnt.sum() != nnz:
        raise CorruptFileError(
            f"{path}: per-patch counts at byte offset {off + 2 * n} sum to {cnt.sum()}, "
            f"but {nnz} coefficients are stored"
        )
    if (dic < 0).any():
        raise CorruptFileError(f"{path}: patch {int(np.argmax(dic < 0))} names a negative dictionary index")
    flat = np.ravel_multi_index(tuple(loc4.T), dims)
    # Reorder patches: file patch p sits at grid (p % rows, p // rows) column-major, or (p // cols, p % cols).
    p = np.arange(n)
    ours = (p % rows) * cols + p // rows if grid_order == "column" else p
    order = np.argsort(ours, kind="stable")  # file patch index of each of our patches
    starts = np.concatenate([[0], np.cumsum(cnt)])
    seg = np.concatenate([np.arange(starts[q], starts[q + 1]) for q in order]) if nnz else np.zeros(0, np.int64)
    owner = np.repeat(np.arange(n), cnt[order])
    seg = seg[np.lexsort((-np.abs(vals[seg]), owner))]  # within each patch: descending magnitude, stable
    return ReferenceChannel(dims, ChannelData(dic[order], cnt[order], flat[seg], vals[seg]))  # type: ignore[arg-type]


def read_mean_std(path: str | Path, n_light: int = 151, n_view: int = 151) -> np.ndarray:
    """(2, L, V) mean and std per angular image (one pair for all three channels), from the
    file's view-major order (index v * L + l) to (light, view).

    >>> _ = (tmp / "ms.bin").write_bytes(np.ones(2 * 3 * 2, "<f8").tobytes())
    >>> read_mean_std(tmp / "ms.bin", n_light=3, n_view=2).shape
    (2, 3, 2)
    """
    v = np.fromfile(path, "<f8")
    if v.size != 2 * n_light * n_view:
        raise CorruptFileError(f"{path}: {v.size} values, expected {2 * n_light * n_view}")
    return v.reshape(2, n_view, n_light).transpose(0, 2, 1)


def import_encoded(
    coeffs: dict[str, str | Path],
    mean_std: str | Path,
    ensembles: dict[str, Ensemble],
    out: str | Path,
    texture: tuple[int, int] = (400, 400),
    eps: float = 1e-5,
) -> Path:
    """Released ``Coeffs_*`` channels (+ the material's mean/std) -> a decodable ``.sbtf``.

    Channels not given (the release has no Y) get zero coefficients, so they decode to the
    per-image mean; the header lists them under ``meta.extra.absent_channels``.

    >>> (tmp / "c.bin").write_bytes(b"abc")
    3
    >>> import_encoded({"U": tmp / "c.bin"}, tmp / "ms.bin", {}, tmp / "x.sbtf")
    Traceback (most recent call last):
    ...
    sparsebtf.errors.CorruptFileError: ...c.bin: 3 bytes, too short for the 8-byte dims header
    """
    from .compress import Params, archive_header
    from .directions import builtin

    unknown = set(coeffs) - set(CHANNELS)
    if unknown:
        raise ParameterError(f"unknown channel {sorted(unknown)[0]!r}; channels are Y, U, V")
    read = {c: read_coeffs(p, texture) for c, p in coeffs.items()}
    dims = next(iter(read.values())).dims if read else ensembles["Y"].dims
    n = (texture[0] // dims[0]) * (texture[1] // dims[1])
    channels = {}
    for c in CHANNELS:
        if ensembles[c].dims != dims:
            raise ParameterError(
                f"channel {c} dictionaries are {ensembles[c].dims}, the coefficients' data points {dims}"
            )
        if c in read:
            ch = read[c].data
            if read[c].dims != dims:
                raise ParameterError(f"{coeffs[c]}: data points {read[c].dims}, other channels {dims}")
            if ch.dictionary.size and int(ch.dictionary.max()) >= ensembles[c].k:
                raise ParameterError(
                    f"{coeffs[c]}: names dictionary {int(ch.dictionary.max())}, the ensemble has {ensembles[c].k}"
                )
        else:
            ch = ChannelData(
                np.zeros(n, np.int64), np.zeros(n, np.int64), np.zeros(0, np.int64), np.zeros(0, np.float32)
            )
        channels[c] = ch
    ds = builtin("ubo2014")
    if dims[2:] != (len(ds), len(ds)):
        raise ParameterError(f"data points {dims} do not have UBO2014's {len(ds)} x {len(ds)} directions")
    ms = read_mean_std(mean_std, len(ds), len(ds)).astype(np.float32)
    norm = np.repeat(ms[:, None], 3, axis=1)  # one mean/std for Y, U and V
    absent = [c for c in CHANNELS if c not in read]
    meta = BTFMeta(
        texture[0],
        texture[1],
        ds,
        ds,
        {"imported_from": {c: Path(p).name for c, p in coeffs.items()}, "absent_channels": absent},
    )
    ens16 = {c: ensembles[c].rounded_float16() for c in CHANNELS}
    params = Params(tuple(int(channels[c].counts.max(initial=0)) for c in CHANNELS), (eps,) * 3, True)  # type: ignore[arg-type]
    header = archive_header(meta, dims[0], params, ens16, {"backend": "original SparseBTF release"})
    # the release's values at float16's precision: its discarded energy is not known here
    steps = {c: quantisation_steps(ch.values, ch.counts, fraction=FINE_FRACTION) for c, ch in channels.items()}
    return write_archive(out, header, ens16, channels, norm, steps=steps)
