"""The ``.sbtf`` archive: one memory-mappable file per compressed BTF.

Layout::

    b"SBTF" | u16 version | u16 0 | u64 header length | header (UTF-8 JSON) | sections ...

The JSON header holds shapes, sampling directions, patch size and padding, the colour transform,
the encoding domain (``domain``: name, offset, white; see :mod:`sparsebtf.domain`), any
normalisation, per-channel tau/eps, the trial that chose auto settings (``settings``), and ``sections``: name -> [offset, nbytes, dtype, shape],
offsets from the file start, each 64-byte aligned. Per channel C the sections are

* ``C.U1.used`` .. ``C.U4.used``: which of the dictionaries' columns some stored coefficient
  uses, one bit per column of each of the K dictionaries (bit-packed, (K, n) C order). Only
  those columns are shipped: at 30 x 30 texels the coefficients of SparseBTF(32) use 2 of 8
  dictionaries per channel and 8 to 46 of their 151 light and view columns, so this cuts the
  archive about 15-fold there. On reading, the unused columns are zero.
* ``C.U.count``, ``C.U.step``, ``C.U.order``, ``C.U.length``, ``C.U.prefix``, ``C.U.suffix``:
  the shipped columns, mode after mode, each in the masks' order, entropy-coded like the
  coefficients (per column its count of non-zero rows, its step, orders and segment lengths,
  and the two streams; :func:`sparsebtf.coding.column_steps`). Version 3 archives stored them as
  float16 rows, ``C.U1`` .. ``C.U4`` (used columns, n), and version 1 all columns, (K, n, n);
  both still read.
* ``C.dictionary``: u8 per patch; ``C.count``: u16 per patch (u32 when tau > 65535);
* ``C.step``: f32 per patch, the quantisation step of its values; ``C.order``: u8 (patch, 2), the
  exponential-Golomb orders of its gaps and magnitudes; ``C.length``: u32 (patch, 2), the bit
  lengths of its segments of ``C.prefix`` and ``C.suffix``, the entropy-coded coefficients (each
  patch sorted by its codes; :mod:`sparsebtf.coding`). ``C.pairs`` and ``C.pair_count`` (u32
  per dictionary), where they pay for themselves: per dictionary the angular (light, view) pairs
  its patches' coefficients use, the most used first (:func:`pair_tables`); a location is then
  coded as spatial index x the table's length + the pair's rank in it, so the gaps between a
  patch's locations shrink where every patch of that dictionary puts its coefficients. About 9
  to 14 bits a coefficient, where the seed's layout (kept by archives of version 2 and earlier, which still read) spends 40:
  ``C.locations``, 3 bytes per coefficient, the little-endian flat C-order index into the (P, P,
  L, V) data point, ``C.values`` float16 in descending magnitude and ``C.scale`` an i8 power of
  two per patch. ``storage()["paper_bytes"]`` is what the seed's layout would take.

Patches are in row-major order over the patch grid; the patch index (where each patch's
coefficients start) is the prefix sum of the counts, built on open, so any patch decodes without
touching the others.
"""

from __future__ import annotations

import json
import os
import struct
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .angular_base import SECTIONS as BASE_SECTIONS
from .angular_base import Base, read_base
from .btf import BTFMeta
from .coding import (
    Coded,
    coded_bytes,
    column_steps,
    columns_bytes,
    decode,
    decode_columns,
    encode,
    encode_columns,
    narrow,
    quantisation_steps,
    rounding_error,
)
from .domain import Domain
from .ensemble import Ensemble
from .errors import CorruptFileError, FormatError

MAGIC = b"SBTF"
#: 4: entropy-coded dictionary columns; 3: entropy-coded coefficients; 2: the seed's layout,
#: dictionaries pruned to their used columns; 1: all columns
VERSION = 4
ALIGN = 64
CHANNELS = ("Y", "U", "V")


@dataclass
class ChannelData:
    """Encoded coefficients of one channel for all patches (float32 values, unscaled)."""

    dictionary: np.ndarray
    counts: np.ndarray
    locations: np.ndarray
    values: np.ndarray


def dequantise(stored: np.ndarray, exps_per_value: np.ndarray) -> np.ndarray:
    """A version 2 archive's float16 values back to float32, scaled by 2^e each.

    >>> dequantise(np.array([16384.0], np.float16), np.array([-14]))
    array([1.], dtype=float32)
    """
    return np.ldexp(stored.astype(np.float32), exps_per_value.astype(np.int32)).astype(np.float32)


def unpack_locations(raw: np.ndarray, nbytes: int) -> np.ndarray:
    """A version 2 archive's locations (``nbytes`` little-endian bytes each) as integers.

    >>> unpack_locations(np.array([7, 0, 0, 0xA3, 0xCA, 0x22], np.uint8), 3)
    array([      7, 2280099])
    """
    b = np.zeros((raw.size // nbytes, 4), np.uint8)
    b[:, :nbytes] = np.asarray(raw).reshape(-1, nbytes)
    return b.view("<u4").reshape(-1).astype(np.int64)


def location_bytes(elements: int) -> int:
    """Bytes per stored location: 3 while a data point's flat index fits in 24 bits.

    >>> location_bytes(10 * 10 * 151 * 151), location_bytes(2**24 + 1)
    (3, 4)
    """
    return 3 if elements <= 2**24 else 4


def coefficient_cost(elements: int) -> int:
    """Bytes per stored coefficient in the seed's layout (what presets are counted in): its
    location and its float16 value.

    >>> coefficient_cost(10 * 10 * 151 * 151)
    5
    """
    return location_bytes(elements) + 2


def column_costs(dims: tuple[int, ...]) -> tuple[int, ...]:
    """Bytes per shipped dictionary column, per mode, in the seed's layout (float16 rows): what
    presets are counted in.

    >>> column_costs((10, 10, 151, 151))
    (20, 20, 302, 302)
    """
    return tuple(2 * n for n in dims)


def normalisation_bytes(n_light: int, n_view: int) -> int:
    """Bytes of a normalised archive's table: mean and std per channel and angular image (float32).
    They are part of the archive's storage, so a budget holds them too.

    >>> normalisation_bytes(151, 151)
    547224
    """
    return 2 * 3 * n_light * n_view * 4


def coefficient_bytes(n_patches: int, dims: tuple[int, int, int, int], tau: tuple[int, ...]) -> int:
    """Bytes an archive spends on coefficients, per-patch index and scales when every patch keeps
    ``tau`` (Y, U, V) coefficients: what a preset costs before its dictionaries' used columns,
    which only the encoding can tell.

    >>> coefficient_bytes(1600, (10, 10, 151, 151), (885, 64, 64))   # SparseBTF(32) at 400 x 400
    8123200
    """
    per_coeff = coefficient_cost(int(np.prod(dims)))
    per_patch = 1 + (2 if max(tau) <= 0xFFFF else 4) + 1  # dictionary index, count, scale
    return int(sum(n_patches * (per_patch + t * per_coeff) for t in tau))


def used_columns(ch: ChannelData, dims: tuple[int, ...], k: int) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Per mode, a (K, n) mask of the dictionary columns some coefficient of ``ch`` uses, and the
    energy (sum of squared values) of the coefficients on each column.

    >>> ch = ChannelData(np.array([1]), np.array([2]), np.array([0, 5]), np.array([1.0, 2.0], np.float32))
    >>> masks, energy = used_columns(ch, (2, 2, 2, 2), 2)
    >>> [m.nonzero()[1].tolist() for m in masks], energy[3][1].tolist()   # locations 0 and 5
    ([[0], [0, 1], [0], [0, 1]], [1.0, 4.0])
    """
    owner = np.repeat(np.asarray(ch.dictionary, np.int64), np.asarray(ch.counts, np.int64))
    modes = np.unravel_index(np.asarray(ch.locations, np.int64), dims)
    sq = np.asarray(ch.values, np.float64) ** 2
    masks, energies = [], []
    for j, n in enumerate(dims):
        at = owner * n + modes[j]
        masks.append((np.bincount(at, minlength=k * n) > 0).reshape(k, n))
        energies.append(np.bincount(at, weights=sq, minlength=k * n).reshape(k, n))
    return masks, energies


def shipped_columns(
    ens: Ensemble, ch: ChannelData, tails: np.ndarray | None
) -> tuple[list[np.ndarray], list[np.ndarray], list[np.ndarray] | None, int]:
    """What the archive ships of a channel's dictionaries: per mode the used-column mask and those
    columns' rows (m, n); their quantisation steps (``tails``: the energy each patch discards,
    which bounds the columns' rounding error), or None for float16 rows: where those take fewer
    bytes (short columns, whose tables would outweigh them) or without ``tails`` (an imported
    encoding's dictionaries are kept as released); and the bytes they take (the masks aside).

    >>> from sparsebtf.ensemble import random_orthonormal
    >>> ens = random_orthonormal(np.random.default_rng(0), 2, (2, 2, 40, 40))
    >>> ch = ChannelData(np.array([1]), np.array([2]), np.array([0, 4841]), np.array([1.0, 2.0], np.float32))
    >>> masks, cols, steps, nbytes = shipped_columns(ens, ch, np.array([0.01]))
    >>> [c.shape for c in cols], float(steps[3][0]) > float(steps[3][1]), nbytes < 2 * sum(c.size for c in cols)
    ([(2, 2), (2, 2), (2, 40), (2, 40)], True, True)
    >>> short = ChannelData(np.array([1]), np.array([2]), np.array([0, 15]), np.array([1.0, 2.0], np.float32))
    >>> shipped_columns(random_orthonormal(np.random.default_rng(0), 2, (2, 2, 2, 2)), short, None)[2:]   # float16 rows
    (None, 32)
    """
    masks, energies = used_columns(ch, ens.dims, ens.k)
    cols = [np.ascontiguousarray(f.transpose(0, 2, 1)[m]) for f, m in zip(ens.factors, masks)]
    float16 = 2 * sum(f.size for f in cols)
    if tails is None:
        return masks, cols, None, float16
    steps = column_steps(cols, [e[m] for e, m in zip(energies, masks)], float(np.sum(tails)))
    coded = columns_bytes(cols, steps)
    return (masks, cols, steps, coded) if coded < float16 else (masks, cols, None, float16)


def column_blobs(c: str, masks: list[np.ndarray], cols: list[np.ndarray], steps: list[np.ndarray] | None) -> list:
    """The sections that store a channel's shipped columns (see the module docstring): coded at
    ``steps``, or float16 rows.

    >>> masks, cols = [np.array([[True, False]])] * 4, [np.array([[0.6, 0.8]], np.float32)] * 4
    >>> [name for name, _ in column_blobs("Y", masks, cols, None)][3:]
    ['Y.U4.used', 'Y.U1', 'Y.U2', 'Y.U3', 'Y.U4']
    >>> [name for name, _ in column_blobs("Y", masks, cols, [np.array([0.1], np.float32)] * 4)][4:6]
    ['Y.U.count', 'Y.U.step']
    """
    blobs = [(f"{c}.U{j + 1}.used", np.packbits(m.reshape(-1))) for j, m in enumerate(masks)]
    if steps is None:
        return blobs + [(f"{c}.U{j + 1}", f.astype("<f2")) for j, f in enumerate(cols)]
    coded, counts = encode_columns(cols, steps)
    return blobs + [
        (f"{c}.U.count", narrow(counts)),
        (f"{c}.U.step", np.concatenate(steps).astype("<f4")),
        (f"{c}.U.order", coded.orders),
        (f"{c}.U.length", narrow(coded.lengths)),
        (f"{c}.U.prefix", coded.prefix),
        (f"{c}.U.suffix", coded.suffix),
    ]


def write_archive(
    path: str | Path,
    header: dict,
    ensembles: dict[str, Ensemble],
    channels: dict[str, ChannelData],
    normalisation: np.ndarray | None = None,
    tails: dict[str, np.ndarray] | None = None,
    steps: dict[str, np.ndarray] | None = None,
    base: Base | None = None,
) -> Path:
    """Write the archive atomically (temp file + rename); ``header`` gets ``sections`` added.
    ``tails`` (per channel, the energy each patch discards) bound the quantisation steps
    (:func:`~sparsebtf.coding.quantisation_steps`); ``steps`` gives them outright; ``base`` is
    the shared angular base the coefficients are a residual of (:mod:`sparsebtf.angular_base`).

    >>> arc = Archive(tiny_archive())   # written by compress() through write_archive
    >>> [name for name in arc.header["sections"] if name.startswith("Y.")][4:7]
    ['Y.U1', 'Y.U2', 'Y.U3']
    """
    path = Path(path)
    max_count = max((int(ch.counts.max()) if ch.counts.size else 0) for ch in channels.values())
    count_dtype = "<u2" if max_count <= 0xFFFF else "<u4"
    blobs: list[tuple[str, np.ndarray]] = []
    for c in CHANNELS:
        ens, ch = ensembles[c], channels[c]
        blobs += column_blobs(c, *shipped_columns(ens, ch, None if tails is None else tails[c])[:3])
        step = steps[c] if steps is not None else channel_steps(ch, None if tails is None else tails[c])
        tables, _ = location_plan(ch, ens.dims, ens.k, step)
        coded = encode(ch.locations if tables is None else _ranked(ch, tables, ens.dims), ch.values, ch.counts, step)
        if tables is not None:
            blobs += [
                (f"{c}.pairs", narrow(np.concatenate(tables))),
                (f"{c}.pair_count", np.array([t.size for t in tables], "<u4")),
            ]
        blobs += [
            (f"{c}.dictionary", ch.dictionary.astype(np.uint8)),
            (f"{c}.count", ch.counts.astype(count_dtype)),
            (f"{c}.step", step.astype("<f4")),
            (f"{c}.order", coded.orders),
            (f"{c}.length", coded.lengths.astype("<u4")),
            (f"{c}.prefix", coded.prefix),
            (f"{c}.suffix", coded.suffix),
        ]
    if normalisation is not None:
        blobs.append(("normalisation", normalisation.astype("<f4")))
    dictionaries = {c: ensembles[c].k for c in CHANNELS}  # the reader rebuilds the used columns from it
    header = dict(header, count_dtype=count_dtype, dictionaries=dictionaries)
    if base is not None:
        blobs += base.blobs()
        header["base"] = base.header()
    header.pop("location_bytes", None)
    return write_sections(path, header, blobs)


def channel_steps(ch: ChannelData, tails: np.ndarray | None) -> np.ndarray:
    """The quantisation steps the archive gives a channel's patches (see :mod:`sparsebtf.coding`).

    >>> ch = ChannelData(np.zeros(1, np.int64), np.array([2]), np.array([0, 1]), np.array([3.0, 1.0], np.float32))
    >>> channel_steps(ch, None).tolist()
    [0.5]
    """
    return quantisation_steps(ch.values, ch.counts, tails)


def rounding(ch: ChannelData, tails: np.ndarray | None) -> np.ndarray:
    """Per patch the squared error the archive's quantisation adds to a channel's coefficients.

    >>> ch = ChannelData(np.zeros(1, np.int64), np.array([2]), np.array([0, 1]), np.array([3.2, 1.0], np.float32))
    >>> rounding(ch, None).round(4).tolist()   # step 0.5: 3.2 stored as 3.0
    [0.04]
    """
    return rounding_error(ch.values, ch.counts, channel_steps(ch, tails))


def pair_tables(ch: ChannelData, dims: tuple[int, ...], k: int) -> list[np.ndarray]:
    """Per dictionary, the angular (light, view) pairs its patches' coefficients use, the most used
    first (ties: the lower index). Coded as ranks in these tables, a patch's locations cluster
    where every patch of that dictionary puts its coefficients, and their gaps shrink (on leather
    at 100 x 100, 11.4 bits a coefficient fell to 8.2 with the tables' bytes left out).

    >>> ch = ChannelData(np.array([0, 0]), np.array([2, 1]), np.array([5, 2, 5]), np.ones(3, np.float32))
    >>> [t.tolist() for t in pair_tables(ch, (1, 1, 2, 3), 1)]   # pair 5 twice, pair 2 once
    [[5, 2]]
    """
    a = int(dims[2] * dims[3])
    owner = np.repeat(np.asarray(ch.dictionary, np.int64), np.asarray(ch.counts, np.int64))
    use = np.bincount(owner * a + np.asarray(ch.locations, np.int64) % a, minlength=k * a).reshape(k, a)
    return [np.flatnonzero(u)[np.lexsort((np.flatnonzero(u), -u[u > 0]))] for u in use]


def _ranked(ch: ChannelData, tables: list[np.ndarray], dims: tuple[int, ...]) -> np.ndarray:
    """The locations as the archive codes them with pair tables: spatial index x its dictionary's
    table length + the rank of the angular pair in that table."""
    a = int(dims[2] * dims[3])
    rank = np.zeros((len(tables), a), np.int64)
    for d, t in enumerate(tables):
        rank[d, t] = np.arange(t.size)
    owner = np.repeat(np.asarray(ch.dictionary, np.int64), np.asarray(ch.counts, np.int64))
    spatial, pair = np.divmod(np.asarray(ch.locations, np.int64), a)
    return spatial * np.array([t.size for t in tables], np.int64)[owner] + rank[owner, pair]


def _table_bytes(tables: list[np.ndarray]) -> int:
    """Bytes of a channel's ``C.pairs`` and ``C.pair_count`` sections."""
    pairs = np.concatenate(tables) if tables else np.zeros(0, np.int64)
    return narrow(pairs).nbytes + 4 * len(tables)


def location_plan(
    ch: ChannelData, dims: tuple[int, ...], k: int, steps: np.ndarray
) -> tuple[list[np.ndarray] | None, int]:
    """How the archive codes a channel's locations: its pair tables (:func:`pair_tables`), or None
    (plain flat locations) where the tables would cost more than they save; and the bytes of
    the coded coefficients (``C.prefix``, ``C.suffix``, and the tables), without writing.

    >>> ch = ChannelData(np.zeros(1, np.int64), np.array([2]), np.array([0, 1]), np.array([3.0, 1.0], np.float32))
    >>> location_plan(ch, (1, 1, 1, 2), 1, channel_steps(ch, None))   # two coefficients: no table
    (None, 2)
    """
    plain = coded_bytes(ch.locations, ch.values, ch.counts, steps)
    tables = pair_tables(ch, dims, k)
    ranked = coded_bytes(_ranked(ch, tables, dims), ch.values, ch.counts, steps) + _table_bytes(tables)
    return (tables, ranked) if ranked < plain else (None, plain)


def coded_size(ch: ChannelData, tails: np.ndarray | None, dims: tuple[int, ...], k: int) -> int:
    """Bytes of a channel's coded coefficients (``C.prefix``, ``C.suffix`` and any pair tables),
    without writing.

    >>> ch = ChannelData(np.zeros(1, np.int64), np.array([2]), np.array([0, 1]), np.array([3.0, 1.0], np.float32))
    >>> coded_size(ch, None, (1, 1, 1, 2), 1)
    2
    """
    return location_plan(ch, dims, k, channel_steps(ch, tails))[1]


#: Bytes per patch and channel besides its coefficients: dictionary index, count, step, the two
#: orders and the two segment lengths.
PATCH_TABLE_BYTES = 1 + 2 + 4 + 2 + 8


def write_sections(path: str | Path, header: dict, blobs: list[tuple[str, np.ndarray]]) -> Path:
    """Lay out named arrays after the JSON header, 64-byte aligned; atomic (temp file + rename).

    >>> out = write_sections(tmp / "s.sbtf", {"note": "raw sections"}, [("a", np.arange(3, dtype=np.uint8))])
    >>> out.read_bytes()[:4]
    b'SBTF'
    """
    path = Path(path)
    header = dict(header, format="sparsebtf-archive", version=VERSION, channels=list(CHANNELS))
    # Offsets depend on the header length, which depends on the offsets: iterate to a fixed point.
    head_len = 0
    for _ in range(8):
        off = _align(16 + head_len)
        sections = {}
        for name, arr in blobs:
            sections[name] = [off, int(arr.nbytes), arr.dtype.str, list(arr.shape)]
            off = _align(off + arr.nbytes)
        header["sections"] = sections
        text = json.dumps(header, separators=(",", ":")).encode()
        if len(text) == head_len:
            break
        head_len = len(text)
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as f:
        f.write(MAGIC + struct.pack("<HHQ", VERSION, 0, len(text)) + text)
        for name, arr in blobs:
            f.seek(sections[name][0])
            f.write(np.ascontiguousarray(arr).tobytes())
        f.truncate(max(off, f.tell()))
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    return path


def header_fields(header: dict) -> dict:
    """A header without what :func:`write_sections` writes itself (layout, format, version).

    >>> header_fields({"patch": 10, "sections": {}, "version": 2})
    {'patch': 10}
    """
    return {k: v for k, v in header.items() if k not in ("sections", "format", "version", "channels")}


def read_sections(path: str | Path) -> tuple[dict, list[tuple[str, np.ndarray]]]:
    """An archive's header and its sections as (name, array), read whole (to write them again).

    >>> header, blobs = read_sections(write_sections(tmp / "r.sbtf", {"a": 1}, [("x", np.arange(3, dtype=np.uint8))]))
    >>> header["a"], blobs[0][0], blobs[0][1].tolist()
    (1, 'x', [0, 1, 2])
    """
    with open(path, "rb") as f:
        head = f.read(16)
        header = json.loads(f.read(struct.unpack("<Q", head[8:16])[0]))
        blobs = []
        for name, (off, nbytes, dtype, shape) in header["sections"].items():
            f.seek(off)
            blobs.append((name, np.frombuffer(f.read(nbytes), np.dtype(dtype)).reshape(shape)))
    return header, blobs


def rewrite_header(path: str | Path, **fields: object) -> Path:
    """The archive with header fields set (None removes one), its sections copied: atomic, and
    cheap (an archive is small beside its BTF).

    >>> out = rewrite_header(write_sections(tmp / "h.sbtf", {"a": 1}, [("x", np.arange(3, dtype=np.uint8))]), b=2)
    >>> n = struct.unpack("<Q", out.read_bytes()[8:16])[0]
    >>> h = json.loads(out.read_bytes()[16 : 16 + n]); h["a"], h["b"], h["sections"]["x"][1]
    (1, 2, 3)
    """
    header, blobs = read_sections(path)
    new = header_fields(header)
    for k, v in fields.items():
        if v is None:
            new.pop(k, None)
        else:
            new[k] = v
    return write_sections(path, new, blobs)


def _align(n: int) -> int:
    return -(-n // ALIGN) * ALIGN


class Archive:
    """Read side: header parsed, sections memory-mapped, nothing decoded until asked.

    >>> arc = Archive(tiny_archive())
    >>> arc.patch, arc.n_patches, arc.storage()["total_bytes"] == arc.path.stat().st_size
    (3, 4, True)
    """

    def __init__(self, path: str | Path):
        self.path = Path(path)
        size = self.path.stat().st_size
        with open(self.path, "rb") as f:
            head = f.read(16)
            if len(head) < 16 or head[:4] != MAGIC:
                raise FormatError(f"{self.path}: not a .sbtf archive (first bytes {head[:4]!r})")
            version, _, n = struct.unpack("<HHQ", head[4:])
            self.version = version
            if version > VERSION:
                raise FormatError(f"{self.path}: archive version {version} is newer than this sparsebtf ({VERSION})")
            if 16 + n > size:
                raise CorruptFileError(f"{self.path}: header of {n} bytes runs past the end of the file ({size} bytes)")
            try:
                self.header = json.loads(f.read(n))
            except ValueError as err:
                raise CorruptFileError(f"{self.path}: header is not valid JSON ({err})") from err
        try:
            self._parse(size)
        except CorruptFileError:
            raise
        except KeyError as err:
            raise CorruptFileError(f"{self.path}: header lacks the entry {err.args[0]!r}") from None
        except (IndexError, TypeError, ValueError) as err:  # ParameterError too: a bad direction set
            raise CorruptFileError(f"{self.path}: malformed header: {err}") from None

    def _parse(self, size: int) -> None:
        """The header's fields, checked against the file's ``size`` and each other."""
        for name, (off, nbytes, _, _) in self.header["sections"].items():
            if off + nbytes > size:
                raise CorruptFileError(
                    f"{self.path}: section {name} at byte offset {off} runs past the end ({size} bytes)"
                )
        self._mm = np.memmap(self.path, dtype=np.uint8, mode="r")
        h = self.header
        self.meta = BTFMeta.from_dict(h["meta"])
        self.patch = int(h["patch"])
        self.rows, self.cols = int(h["rows"]), int(h["cols"])
        self.dims = tuple(h["data_point"])
        sub = h.get("subset")
        self.subset = sub
        self.ensembles = {c: self._ensemble(c) for c in CHANNELS}
        self.counts = {c: self.section(f"{c}.count").astype(np.int64) for c in CHANNELS}
        self.starts = {c: np.concatenate([[0], np.cumsum(self.counts[c])]) for c in CHANNELS}
        self.base = self._base()
        for c in CHANNELS:
            nnz = int(self.starts[c][-1])
            if self.version >= 3:
                self._check_coded(c)
            elif self.section(f"{c}.values").size != nnz:
                raise CorruptFileError(
                    f"{self.path}: channel {c} counts sum to {nnz} but {self.section(f'{c}.values').size} values are stored"
                )
            d = self.section(f"{c}.dictionary")
            if d.size and int(d.max()) >= self.ensembles[c].k:
                bad = int(np.argmax(d >= self.ensembles[c].k))
                raise CorruptFileError(
                    f"{self.path}: channel {c} patch {bad} names dictionary {int(d[bad])} of {self.ensembles[c].k}"
                )

    def _base(self) -> Base | None:
        """The shared angular base (:mod:`sparsebtf.angular_base`), its rows for every (light, view) pair
        (a subset's missing ones zero) and its texel weights over the stored patches; None without one."""
        secs = self.header["sections"]
        arrays = [self.section(name) if name in secs else None for name in BASE_SECTIONS]
        base = read_base(self.header.get("base"), *arrays, str(self.path))
        if base is None:
            return None
        if "normalisation" in secs or not Domain.from_json(self.header.get("domain")).linear:
            raise CorruptFileError(f"{self.path}: a base is stored only in the linear domain without normalisation")
        m, P, L, V = self.meta, self.patch, self.dims[2], self.dims[3]
        sub = self.subset or {"patch_origin": (0, 0), "patch_grid": (self.rows, self.cols)}
        (py0, px0), (rows, cols) = sub["patch_origin"], sub["patch_grid"]
        texels = (min(m.height, (py0 + rows) * P) - py0 * P, min(m.width, (px0 + cols) * P) - px0 * P)
        lights, views = (self.subset["light_rows"], self.subset["view_rows"]) if self.subset else (range(L), range(V))
        want = (len(lights) * len(views), *texels, (py0 * P, px0 * P))
        if (base.angular.shape[0], *base.spatial.shape[:2], tuple(base.origin)) != want:
            raise CorruptFileError(
                f"{self.path}: the base holds {base.angular.shape[0]} angular rows and {base.spatial.shape[0]} x "
                f"{base.spatial.shape[1]} texel weights from texel {list(base.origin)}, where the archive needs "
                f"{want[0]} and {texels[0]} x {texels[1]} from {list(want[3])}"
            )
        if self.subset:
            full = np.zeros((L, V, base.n), np.float32)
            full[np.ix_(list(lights), list(views))] = base.angular.reshape(len(lights), len(views), base.n)
            base.angular = full.reshape(L * V, base.n)
        return base

    def _check_coded(self, c: str) -> None:
        """The per-patch tables of a coded channel agree with each other and with its streams."""
        n = self.counts[c].size
        for name, shape in (("step", (n,)), ("order", (n, 2)), ("length", (n, 2))):
            if self.section(f"{c}.{name}").shape != shape:
                raise CorruptFileError(f"{self.path}: channel {c} {name} table is not one entry per patch")
        steps = self.section(f"{c}.step")
        if not np.all(np.isfinite(steps) & (steps >= 0)):
            bad = int(np.argmin(np.isfinite(steps) & (steps >= 0)))
            raise CorruptFileError(f"{self.path}: channel {c} patch {bad} has quantisation step {steps[bad]}")
        if f"{c}.pairs" in self.header["sections"]:
            sizes, pairs = self.section(f"{c}.pair_count").astype(np.int64), self.section(f"{c}.pairs")
            k, a = int(self.header["dictionaries"][c]), int(self.dims[2] * self.dims[3])
            if sizes.shape != (k,) or int(sizes.sum()) != pairs.size or (pairs.size and int(pairs.max()) >= a):
                raise CorruptFileError(
                    f"{self.path}: channel {c} pair tables do not hold {k} lists of angular pairs below {a}"
                )
        lengths = self.section(f"{c}.length").astype(np.int64)
        for j, stream in enumerate(("prefix", "suffix")):
            need = int((-(-lengths[:, j] // 8)).sum())
            if need != self.section(f"{c}.{stream}").size:
                raise CorruptFileError(
                    f"{self.path}: channel {c} {stream} stream holds {self.section(f'{c}.{stream}').size} bytes "
                    f"where its patches' lengths say {need}"
                )

    def _ensemble(self, c: str) -> Ensemble:
        """The channel's dictionaries; the columns no coefficient uses, and in a subset archive
        the missing U3/U4 rows, are zero."""
        mats = self._factors(c)
        if self.subset:
            for j, key in ((2, "light_rows"), (3, "view_rows")):
                rows = np.asarray(self.subset[key], dtype=np.int64)
                full = np.zeros((mats[j].shape[0], self.dims[j], self.dims[j]), np.float32)
                full[:, rows] = mats[j]
                mats[j] = full
        return Ensemble(tuple(mats))  # type: ignore[arg-type]

    def _factors(self, c: str) -> list[np.ndarray]:
        """(K, stored rows, n) float32 mode matrices, rebuilt from the shipped columns."""
        secs = self.header["sections"]
        if f"{c}.U1.used" not in secs:  # version 1: every column, (K, n, n) float16
            return [self.section(f"{c}.U{j}").astype(np.float32) for j in range(1, 5)]
        k, masks = int(self.header["dictionaries"][c]), self._masks(c)
        if f"{c}.U.prefix" in secs:
            shapes = [(int(m.sum()), r) for m, r in zip(masks, self.stored_rows())]
            coded = Coded(*(self.section(f"{c}.U.{name}") for name in ("order", "length", "prefix", "suffix")))
            where = f"{self.path} channel {c} dictionary columns"
            data = decode_columns(coded, self.section(f"{c}.U.count"), self.section(f"{c}.U.step"), shapes, where)
        else:  # version 3 and earlier: float16 rows
            data = [self.section(f"{c}.U{j}").astype(np.float32) for j in range(1, 5)]
        mats = []
        for j, (m, d) in enumerate(zip(masks, data), 1):
            if int(m.sum()) != len(d):
                raise CorruptFileError(
                    f"{self.path}: channel {c} U{j} marks {int(m.sum())} used columns but stores {len(d)}"
                )
            cols = np.zeros((k, m.shape[1], d.shape[1]), np.float32)
            cols[m] = d
            mats.append(np.ascontiguousarray(cols.transpose(0, 2, 1)))
        return mats

    def stored_rows(self) -> list[int]:
        """Rows each mode's stored columns have: a subset archive keeps some light and view rows."""
        rows = list(self.dims)
        if self.subset:
            rows[2], rows[3] = len(self.subset["light_rows"]), len(self.subset["view_rows"])
        return rows

    def _masks(self, c: str) -> list[np.ndarray]:
        """Per mode the (K, n) mask of the shipped columns (all of them in version 1)."""
        if f"{c}.U1.used" not in self.header["sections"]:
            return [np.ones(self.section(f"{c}.U{j}").shape[::2], bool) for j in range(1, 5)]
        k = int(self.header["dictionaries"][c])
        return [
            np.unpackbits(self.section(f"{c}.U{j}.used"))[: k * n].reshape(k, n).astype(bool)
            for j, n in enumerate(self.dims, 1)
        ]

    def columns(self, c: str) -> tuple[list[np.ndarray], list[np.ndarray], list[np.ndarray] | None]:
        """Per mode the used-column mask, those columns' stored rows (m, stored rows) and their
        steps (None: float16 rows): what a subset codes again."""
        masks = self._masks(c)
        cols = [np.ascontiguousarray(f.transpose(0, 2, 1)[m]) for f, m in zip(self._factors(c), masks)]
        if f"{c}.U.step" not in self.header["sections"]:
            return masks, cols, None
        ends = np.cumsum([len(f) for f in cols])[:-1]
        return masks, cols, np.split(self.section(f"{c}.U.step").astype(np.float32), ends)

    def stored_patches(self, patches: np.ndarray) -> np.ndarray:
        """Map patch indices of the full grid to the stored ones (identity unless a subset)."""
        patches = np.asarray(patches, dtype=np.int64)
        if not self.subset:
            return patches
        (py0, px0), (srows, scols) = self.subset["patch_origin"], self.subset["patch_grid"]
        py, px = np.divmod(patches, self.cols)
        inside = (py >= py0) & (py < py0 + srows) & (px >= px0) & (px < px0 + scols)
        if not inside.all():
            from .errors import ParameterError

            bad = int(patches[~inside][0])
            raise ParameterError(
                f"{self.path}: patch {bad} (grid row {bad // self.cols}, column {bad % self.cols}) "
                "is not in this subset archive"
            )
        return (py - py0) * scols + (px - px0)

    def check_directions(self, lights: np.ndarray, views: np.ndarray) -> None:
        """A subset archive decodes only the light/view rows it kept."""
        if not self.subset:
            return
        from .errors import ParameterError

        for what, idx, key in (("light", lights, "light_rows"), ("view", views, "view_rows")):
            missing = sorted(set(np.asarray(idx).tolist()) - set(self.subset[key]))
            if missing:
                raise ParameterError(f"{self.path}: {what} direction {missing[0]} is not in this subset archive")

    def section(self, name: str) -> np.ndarray:
        off, nbytes, dtype, shape = self.header["sections"][name]
        return self._mm[off : off + nbytes].view(np.dtype(dtype)).reshape(shape)

    @property
    def n_patches(self) -> int:
        return self.rows * self.cols

    def raw(self, name: str) -> np.ndarray:
        """A section's stored array, as is (for copying into a subset)."""
        return np.array(self.section(name))

    def normalisation(self) -> np.ndarray | None:
        """(2, 3, L, V) mean and std per channel and angular image, or None; a subset archive
        stores only its kept (light, view) pairs, the others read as zero."""
        if "normalisation" not in self.header["sections"]:
            return None
        norm = self.section("normalisation")
        if not self.subset:
            return norm
        full = np.zeros(norm.shape[:2] + tuple(self.dims[2:]), np.float32)
        full[
            np.ix_(range(norm.shape[0]), range(norm.shape[1]), self.subset["light_rows"], self.subset["view_rows"])
        ] = norm
        return full

    def coefficients(self, c: str, patches: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(dictionary, counts, flat locations, float32 values) of the given patches of channel c (each
        patch in the order of its codes: by location, or by rank where the channel has pair tables; by
        descending magnitude in version 2 archives)."""
        patches = self.stored_patches(patches)
        starts, counts = self.starts[c], self.counts[c]
        cnt = counts[patches]
        # positions of the patches' coefficients in a version 2 archive: a run of cnt[i] indices
        # from starts[p_i], vectorised
        before = np.concatenate([[0], np.cumsum(cnt)[:-1]]) if cnt.size else np.empty(0, np.int64)
        idx = np.arange(int(cnt.sum()), dtype=np.int64) + np.repeat(starts[patches] - before, cnt)
        if self.version >= 3:
            coded = Coded(*(self.section(f"{c}.{name}") for name in ("order", "length", "prefix", "suffix")))
            locs, vals = decode(coded, counts, self.section(f"{c}.step"), patches, f"{self.path} channel {c}")
            if f"{c}.pairs" in self.header["sections"]:
                locs = self._unranked(
                    c, np.repeat(self.section(f"{c}.dictionary")[patches].astype(np.int64), cnt), locs
                )
        else:
            lb = int(self.header["location_bytes"])
            raw = self.section(f"{c}.locations").reshape(-1, lb)[idx].reshape(-1)
            locs = unpack_locations(raw, lb)
            exps = np.repeat(self.section(f"{c}.scale")[patches].astype(np.int64), cnt)
            vals = dequantise(self.section(f"{c}.values")[idx], exps)
        if locs.size and int(locs.max()) >= int(np.prod(self.dims)):
            raise CorruptFileError(f"{self.path}: channel {c} holds a coefficient location outside the data point")
        return self.section(f"{c}.dictionary")[patches].astype(np.int64), cnt, locs, vals

    def _unranked(self, c: str, owner: np.ndarray, codes: np.ndarray) -> np.ndarray:
        """Flat locations from the codes of a channel with pair tables (:func:`pair_tables`), each
        coefficient's dictionary ``owner``."""
        sizes = self.section(f"{c}.pair_count").astype(np.int64)
        n = sizes[owner]
        if (n == 0).any():
            raise CorruptFileError(f"{self.path}: channel {c} codes a coefficient of a dictionary with no pair table")
        spatial, rank = np.divmod(codes, n)
        start = np.cumsum(sizes) - sizes
        return spatial * int(self.dims[2] * self.dims[3]) + self.section(f"{c}.pairs")[start[owner] + rank].astype(
            np.int64
        )

    def storage(self) -> dict:
        """Bytes by section group: the payload (dictionary index; the per-patch count, orders and
        segment lengths; the coded coefficients; the dictionaries' shipped columns, their tables
        and masks) apart from the coefficients' quantisation steps (``scales``), the
        normalisation and the header. ``paper_bytes``: what the seed's layout (5 bytes a
        coefficient, 3 a patch and channel, float16 columns) would spend on the same coefficients
        and columns."""
        secs = self.header["sections"]
        own = {k: v[1] for k, v in secs.items() if ".U" not in k}

        def total(*suffixes: str) -> int:
            return sum(v for k, v in own.items() if k.endswith(suffixes))

        groups = {
            "dictionary_index": total(".dictionary"),
            "counts": total(".count", ".order", ".length"),
            "coefficients": total(".locations", ".values", ".prefix", ".suffix", ".pairs", ".pair_count"),
            "dictionaries": sum(v[1] for k, v in secs.items() if ".U" in k),
            "base": total(*BASE_SECTIONS),
        }
        payload = sum(groups.values())
        masks = sum(v[1] for k, v in secs.items() if k.endswith(".used"))
        extra = {"scales": total(".scale", ".step"), "normalisation": secs.get("normalisation", [0, 0])[1]}
        size = self.path.stat().st_size
        nnz = sum(int(self.starts[c][-1]) for c in CHANNELS)
        float16 = sum(  # the shipped columns as float16 rows (as version 3 and earlier store them)
            secs[f"{c}.U{j}"][1] if f"{c}.U{j}" in secs else 2 * int(m.sum()) * r
            for c in CHANNELS
            for j, (m, r) in enumerate(zip(self._masks(c), self.stored_rows()), 1)
        )
        return {
            "total_bytes": size,
            "payload_bytes": payload,
            # what a budget holds besides a normalisation table: all but the column masks
            "allocated_bytes": payload - masks + extra["scales"],
            "paper_bytes": coefficient_cost(int(np.prod(self.dims))) * nnz
            + 3 * len(CHANNELS) * self.n_patches
            + float16
            + masks,
            "coefficients": nnz,
            "sections": groups,
            "scales_bytes": extra["scales"],
            "normalisation_bytes": extra["normalisation"],
            "header_and_padding_bytes": size - payload - extra["scales"] - extra["normalisation"],
        }

    def close(self) -> None:
        del self._mm
