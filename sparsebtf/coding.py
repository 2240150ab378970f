"""Entropy coding of the stored coefficients (archive layout 3): about 14 bits a coefficient
where the seed's layout spends 40 (3-byte location, float16 value).

Per patch the coefficients are sorted by location and each is two integers: the gap since the
previous location and its magnitude quantised to the patch's step (``round(|v| / step)``), plus
a sign bit. Both integers are exponential-Golomb codes of an order k chosen per patch and stream
(the one that gives the fewest bits): gaps between the few kept coefficients of 2.28 million
cluster, and magnitudes decay like a power law, so both have long tails that a Rice code would
pay for in unary. A code's leading part (its length, in unary) goes to the ``prefix`` stream and
the rest to the ``suffix`` stream, so decoding is array arithmetic (find the ones, then read
fixed-length fields), with no bit-serial loop. Each patch's segment of either stream starts on a
byte; their bit lengths are stored per patch, so any patch decodes without touching the others.

The step is the smaller of half the patch's smallest kept magnitude (:data:`STEP_FRACTION`) and
what keeps the quantisation error (about step^2 / 12 a coefficient) within :data:`TAIL_FRACTION`
of the energy the patch discards anyway, and at least 2^-RANGE_BITS of its largest magnitude. A
coarser step (the smallest magnitude, 10 % of the tail) gave 0.9 % lower MSE on leather, but it
turns the float32 differences between the numpy and OpenCL encodes into 30 times larger
differences of the decoded error, and it weakens the border filter (BENCHMARKS.md).

The dictionaries' shipped columns are coded the same way, each column a "patch" of its non-zero
rows, with its own step (:func:`column_steps`): a column's rounding error e adds |e|^2 times
the energy of the coefficients that use it to the decoded error, so columns that carry little
energy are stored coarsely. Their error is held to :data:`COLUMN_FRACTION` of the channel's
discarded energy; on a 400 x 400 leather archive that took 38 % of float16's bytes.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .errors import CorruptFileError

STEP_FRACTION = 0.5  # step / the patch's smallest kept magnitude
#: For coefficients from elsewhere (an imported encoding), whose discarded energy is unknown: every
#: value within 2^-11 of itself, as float16 keeps it.
FINE_FRACTION = 2.0**-10
TAIL_FRACTION = 0.01  # quantisation error at most this share of the patch's discarded energy
RANGE_BITS = 40  # magnitudes below 2^-40 of the patch's largest round to zero
#: The dictionary columns' rounding error: at most this share of the channel's discarded energy.
COLUMN_FRACTION = 0.02
COLUMN_RANGE_BITS = 20  # a column's entries below 2^-20 of its largest round to zero (and codes stay exact in float32)
MAX_ORDER = 48  # exponential-Golomb orders tried
MAX_FIELD = 56  # bits of a suffix field: read as one little-endian 64-bit word at any bit offset


@dataclass
class Coded:
    """One channel's coded coefficients: per patch the orders (gap, magnitude) and the bit lengths
    of its prefix and suffix segments, and the two byte streams."""

    orders: np.ndarray  # (n, 2) uint8
    lengths: np.ndarray  # (n, 2) uint32
    prefix: np.ndarray  # uint8
    suffix: np.ndarray  # uint8


def quantisation_steps(
    values: np.ndarray, counts: np.ndarray, tails: np.ndarray | None = None, fraction: float = STEP_FRACTION
) -> np.ndarray:
    """Per-patch quantisation step (float32; see the module docstring), 0 for an empty patch:
    ``fraction`` of its smallest kept magnitude, less where ``tails`` bound it.

    >>> quantisation_steps(np.array([4.0, -1.0, 2.0], np.float32), np.array([2, 1, 0])).tolist()
    [0.5, 1.0, 0.0]
    >>> quantisation_steps(np.array([4.0, -1.0], np.float32), np.array([2]), np.array([0.12])).tolist()
    [0.0848528...]
    """
    n = counts.size
    owner = np.repeat(np.arange(n), counts)
    mag = np.abs(values.astype(np.float64))
    peak, low = np.zeros(n), np.full(n, np.inf)
    np.maximum.at(peak, owner, mag)
    np.minimum.at(low, owner, np.where(mag > 0, mag, np.inf))
    step = fraction * np.where(np.isfinite(low), low, 0.0)
    if tails is not None:
        with np.errstate(divide="ignore"):
            step = np.minimum(step, np.sqrt(12 * TAIL_FRACTION * np.maximum(tails, 0) / np.maximum(counts, 1)))
    step = np.maximum(step, peak * 2.0**-RANGE_BITS)
    return step.astype(np.float32)


def rounding_error(values: np.ndarray, counts: np.ndarray, steps: np.ndarray) -> np.ndarray:
    """Per patch the squared error that quantising its values to its step adds (float64).

    >>> rounding_error(np.array([1.2, -0.9, 3.0], np.float32), np.array([2, 1]), np.array([0.5, 1.0])).round(4).tolist()
    [0.05, 0.0]
    """
    owner = np.repeat(np.arange(counts.size), counts)
    v, step = np.abs(values.astype(np.float64)), steps.astype(np.float64)[owner]
    with np.errstate(divide="ignore", invalid="ignore"):
        back = np.where(step > 0, np.rint(v / step) * step, 0.0)
    return np.bincount(owner, weights=(v - back) ** 2, minlength=counts.size)


def _bit_length(x: np.ndarray) -> np.ndarray:
    """Bits of each non-negative integer (exact below 2^53): 0 -> 0, 1 -> 1, 5 -> 3."""
    return np.frexp(x.astype(np.float64))[1].astype(np.int64)


def code_bits(x: np.ndarray, k: int | np.ndarray) -> np.ndarray:
    """Bits of the order-k exponential-Golomb code of each x >= 0: 2 L - k - 1, L the bit length of
    x + 2^k.

    >>> code_bits(np.array([0, 1, 2, 5, 1000]), 0).tolist(), code_bits(np.array([0, 1000]), 9).tolist()
    ([1, 3, 3, 5, 19], [10, 12])
    """
    return 2 * _bit_length(x + (np.int64(1) << k)) - k - 1


def _orders(x: np.ndarray, owner: np.ndarray, n: int) -> np.ndarray:
    """Per patch the order with the fewest bits for its values ``x`` (the smallest among ties).

    A code's bits depend on k only through x's bit length b and its run r of leading ones: k + 1
    where b <= k, else 2 b - k - 1, plus 2 where adding 2^k carries out of the top (r >= b - k).
    So each order is costed once per distinct (patch, b, r), not once per value.
    """
    b = _bit_length(x)
    r = b - _bit_length((np.int64(1) << b) - 1 - x)
    uniq, count = np.unique((owner * 64 + b) * 64 + r, return_counts=True)
    patch, rest = np.divmod(uniq, 4096)
    ub, ur = np.divmod(rest, 64)
    best, order = np.full(n, np.inf), np.zeros(n, np.int64)
    for k in range(min(int(ub.max(initial=0)) + 1, MAX_ORDER)):
        bits = np.where(ub <= k, k + 1, 2 * ub - k - 1 + 2 * (ur >= ub - k))
        cost = np.bincount(patch, weights=bits * count, minlength=n)
        better = cost < best
        best[better], order[better] = cost[better], k
    return order


@dataclass
class _Fields:
    """Everything the streams hold, in stream order: per patch its gap codes, then its magnitude
    codes (``value``, ``order``, ``patch``), then its signs."""

    patch: np.ndarray
    value: np.ndarray
    order: np.ndarray
    sign: np.ndarray
    sign_patch: np.ndarray
    orders: np.ndarray  # (n, 2)
    prefix_bits: np.ndarray  # per patch
    suffix_bits: np.ndarray


def _fields(locations: np.ndarray, values: np.ndarray, counts: np.ndarray, steps: np.ndarray) -> _Fields:
    n = counts.size
    owner = np.repeat(np.arange(n), counts)
    by = np.lexsort((locations, owner))
    loc, val = np.asarray(locations, np.int64)[by], np.asarray(values, np.float64)[by]
    first = np.concatenate([[0], np.cumsum(counts)[:-1]])[counts > 0]
    prev = np.concatenate([[-1], loc[:-1]])
    prev[first] = -1
    gap = loc - prev - 1
    if (gap < 0).any():
        bad = int(owner[np.argmax(gap < 0)])
        raise ValueError(f"patch {bad} holds location {int(loc[np.argmax(gap < 0)])} twice")
    step = steps.astype(np.float64)[owner]
    with np.errstate(divide="ignore", invalid="ignore"):
        mag = np.where(step > 0, np.rint(np.abs(val) / step), 0).astype(np.int64)
    orders = np.stack([_orders(gap, owner, n), _orders(mag, owner, n)], axis=1)
    # stream order: per patch its gaps, then its magnitudes (a stable sort by patch)
    kind = np.concatenate([np.zeros(owner.size, np.int8), np.ones(owner.size, np.int8)])
    both = np.concatenate([owner, owner])
    seq = np.lexsort((kind, both))
    patch, value = both[seq], np.concatenate([gap, mag])[seq]
    order = orders[patch, kind[seq]]
    lead = _bit_length(value + (np.int64(1) << order)) - order  # z + 1: the unary part
    prefix_bits = np.bincount(patch, weights=lead, minlength=n).astype(np.int64)
    suffix_bits = np.bincount(patch, weights=lead - 1 + order, minlength=n).astype(np.int64) + counts
    return _Fields(patch, value, order, (val < 0) & (mag > 0), owner, orders, prefix_bits, suffix_bits)


def coded_bytes(locations: np.ndarray, values: np.ndarray, counts: np.ndarray, steps: np.ndarray) -> int:
    """Bytes of both streams, as :func:`encode` would write them (its sizes, without the writing).

    >>> coded_bytes(np.array([3, 0, 9]), np.array([1.0, -2.0, 3.0], np.float32), np.array([2, 1]), np.array([0.5, 1.0]))
    4
    """
    f = _fields(locations, values, counts, steps)
    return int((-(-f.prefix_bits // 8)).sum() + (-(-f.suffix_bits // 8)).sum())


def _put(stream_bytes: int, pos: np.ndarray, value: np.ndarray) -> np.ndarray:
    """A little-endian bit stream of ``stream_bytes`` bytes with each value's bits from ``pos``."""
    words = np.zeros(stream_bytes // 8 + 2, np.uint64)
    pos, value = pos.astype(np.uint64), value.astype(np.uint64)
    off = pos & np.uint64(63)
    np.bitwise_or.at(words, (pos >> np.uint64(6)).astype(np.int64), value << off)
    spill = off > 0
    np.bitwise_or.at(
        words, (pos[spill] >> np.uint64(6)).astype(np.int64) + 1, value[spill] >> (np.uint64(64) - off[spill])
    )
    return words.astype("<u8").view(np.uint8)[:stream_bytes].copy()


def _segment_starts(bits: np.ndarray) -> np.ndarray:
    """Byte offsets of the per-patch segments (each starts on a byte), and the total at the end."""
    return np.concatenate([[0], np.cumsum(-(-np.asarray(bits, np.int64) // 8))])


def encode(locations: np.ndarray, values: np.ndarray, counts: np.ndarray, steps: np.ndarray) -> Coded:
    """Code one channel's coefficients (any order within a patch; they decode sorted by location).

    >>> c = encode(np.array([3, 0, 9]), np.array([1.0, -2.0, 3.0], np.float32), np.array([2, 1]), np.array([0.5, 1.0]))
    >>> decode(c, np.array([2, 1]), np.array([0.5, 1.0]), np.array([1, 0]))
    (array([9, 0, 3]), array([ 3., -2.,  1.], dtype=float32))
    """
    f = _fields(locations, values, counts, steps)
    n = counts.size
    pstart, sstart = _segment_starts(f.prefix_bits), _segment_starts(f.suffix_bits)
    lead = _bit_length(f.value + (np.int64(1) << f.order)) - f.order
    # prefix: z zeros then a one per code, so each code's one sits at the end of its lead
    before = np.concatenate([[0], np.cumsum(f.prefix_bits)[:-1]])
    ones = 8 * pstart[f.patch] + np.cumsum(lead) - 1 - before[f.patch]
    prefix = _put(int(pstart[-1]), ones, np.ones(ones.size, np.int64))
    # suffix: per patch the codes' low bits (all but the leading one), then the signs
    width = np.concatenate([lead - 1 + f.order, np.ones(f.sign.size, np.int64)])
    item_patch = np.concatenate([f.patch, f.sign_patch])
    seq = np.lexsort((np.concatenate([np.zeros(f.patch.size), np.ones(f.sign.size)]), item_patch))
    width, item_patch = width[seq], item_patch[seq]
    y = f.value + (np.int64(1) << f.order)
    low = np.concatenate([y - (np.int64(1) << (_bit_length(y) - 1)), f.sign.astype(np.int64)])[seq]
    before = np.concatenate([[0], np.cumsum(f.suffix_bits)[:-1]])
    pos = 8 * sstart[item_patch] + np.cumsum(width) - width - before[item_patch]
    suffix = _put(int(sstart[-1]), pos, low)
    lengths = np.stack([f.prefix_bits, f.suffix_bits], axis=1).astype(np.uint32)
    return Coded(f.orders.astype(np.uint8).reshape(n, 2), lengths, prefix, suffix)


def _ranges(starts: np.ndarray, sizes: np.ndarray) -> np.ndarray:
    """The indices start, ..., start + size - 1 of every (start, size), end to end."""
    total = int(sizes.sum())
    before = np.concatenate([[0], np.cumsum(sizes)[:-1]])
    return np.arange(total, dtype=np.int64) + np.repeat(starts - before, sizes)


def take(coded: Coded, patches: np.ndarray) -> Coded:
    """The coded patches ``patches`` alone, bit for bit (each patch's segments start on a byte).

    >>> c = encode(np.array([5, 1, 7]), np.array([0.5, -4.0, 2.0], np.float32), np.array([2, 1]), np.array([0.25, 1.0]))
    >>> decode(take(c, np.array([1])), np.array([1]), np.array([1.0]), np.array([0]))
    (array([7]), array([2.], dtype=float32))
    """
    patches = np.asarray(patches, np.int64)
    streams = []
    for j, stream in enumerate((coded.prefix, coded.suffix)):
        start, seg = _segment_starts(coded.lengths[:, j]), -(-coded.lengths[patches, j].astype(np.int64) // 8)
        streams.append(np.asarray(stream)[_ranges(start[patches], seg)])
    return Coded(np.asarray(coded.orders)[patches], np.asarray(coded.lengths)[patches], *streams)


def _get(stream: np.ndarray, pos: np.ndarray, width: np.ndarray) -> np.ndarray:
    """The ``width``-bit little-endian fields at bit ``pos`` of ``stream`` (width <= 56): one
    unaligned 64-bit load each, through a view whose items start at every byte."""
    padded = np.zeros(stream.size + 8, np.uint8)
    padded[: stream.size] = stream
    words = np.ndarray((stream.size + 1,), dtype="<u8", buffer=padded, strides=(1,))
    word = words[pos >> 3].astype(np.uint64)
    mask = (np.uint64(1) << width.astype(np.uint64)) - np.uint64(1)
    return ((word >> (pos & 7).astype(np.uint64)) & mask).astype(np.int64)


def decode(
    coded: Coded, counts: np.ndarray, steps: np.ndarray, patches: np.ndarray, where: str = "coefficients"
) -> tuple[np.ndarray, np.ndarray]:
    """(locations, float32 values) of ``patches`` (indices into ``counts``), each patch sorted by
    location; ``where`` names the data in errors.

    >>> c = encode(np.array([5, 1]), np.array([0.5, -4.0], np.float32), np.array([2]), np.array([0.25]))
    >>> decode(c, np.array([2]), np.array([0.25]), np.array([0]))
    (array([1, 5]), array([-4. ,  0.5], dtype=float32))
    """
    patches = np.asarray(patches, np.int64)
    cnt = counts[patches].astype(np.int64)
    plen, slen = coded.lengths[patches, 0].astype(np.int64), coded.lengths[patches, 1].astype(np.int64)
    pstart, sstart = _segment_starts(coded.lengths[:, 0]), _segment_starts(coded.lengths[:, 1])
    if pstart[-1] > coded.prefix.size or sstart[-1] > coded.suffix.size:
        raise CorruptFileError(f"{where}: the per-patch lengths run past the coded streams")
    seg = -(-plen // 8)
    bits = np.unpackbits(np.asarray(coded.prefix)[_ranges(pstart[patches], seg)], bitorder="little")
    valid = np.arange(bits.size) - np.repeat(8 * np.concatenate([[0], np.cumsum(seg)[:-1]]), 8 * seg)
    bits = bits[valid < np.repeat(plen, 8 * seg)]
    ones = np.flatnonzero(bits)
    if ones.size != 2 * cnt.sum() or (ones.size and ones[-1] != bits.size - 1):
        raise CorruptFileError(
            f"{where}: the prefix stream holds {ones.size} codes where the counts say {2 * cnt.sum()}"
        )
    lead = np.diff(ones, prepend=-1)  # z + 1 per code, in stream order
    code_patch = np.repeat(np.arange(patches.size), 2 * cnt)
    rank = np.arange(code_patch.size) - np.repeat(2 * np.concatenate([[0], np.cumsum(cnt)[:-1]]), 2 * cnt)
    order = coded.orders[patches][code_patch, (rank >= np.repeat(cnt, 2 * cnt)).astype(np.int64)].astype(np.int64)
    width = lead - 1 + order
    if width.size and int(width.max()) > MAX_FIELD:
        raise CorruptFileError(f"{where}: a code of {int(width.max())} bits (at most {MAX_FIELD})")
    # suffix positions: per patch its codes' fields back to back, then one sign bit per coefficient
    code_off = np.cumsum(width) - width
    code_base = np.concatenate([[0], np.cumsum(np.bincount(code_patch, weights=width, minlength=patches.size))])
    if (np.diff(code_base).astype(np.int64) + cnt > slen).any():
        raise CorruptFileError(f"{where}: a patch's codes run past its suffix segment")
    within = code_off - code_base[code_patch].astype(np.int64)
    y = (np.int64(1) << (lead - 1 + order)) + _get(coded.suffix, 8 * sstart[patches][code_patch] + within, width)
    x = y - (np.int64(1) << order)
    is_gap = rank < np.repeat(cnt, 2 * cnt)
    gap, mag = x[is_gap], x[~is_gap]
    owner = code_patch[is_gap]
    sign_at = (
        8 * sstart[patches][owner] + code_base[1:][owner].astype(np.int64) - code_base[:-1][owner].astype(np.int64)
    )
    sign_at += np.arange(owner.size) - np.repeat(np.concatenate([[0], np.cumsum(cnt)[:-1]]), cnt)
    sign = _get(coded.suffix, sign_at, np.ones(owner.size, np.int64))
    step_sum = np.bincount(owner, weights=gap + 1, minlength=patches.size).astype(np.int64)
    loc = np.cumsum(gap + 1) - 1 - np.repeat(np.cumsum(step_sum) - step_sum, cnt)
    vals = (1 - 2 * sign) * mag * steps.astype(np.float64)[patches][owner]
    return loc, vals.astype(np.float32)


def column_steps(columns: list[np.ndarray], energies: list[np.ndarray], tail: float) -> list[np.ndarray]:
    """Per mode, the quantisation step of each shipped column (the rows of ``columns[j]``, whose
    coefficients carry ``energies[j]``): equal error shares per stored row, in all at most
    :data:`COLUMN_FRACTION` of the channel's discarded energy ``tail`` (the optimum of the rate
    for that error: step^2 proportional to 1 / energy).

    >>> cols = [np.array([[0.6, 0.8], [0.8, -0.6]])]
    >>> [np.round(s.astype(float), 3).tolist() for s in column_steps(cols, [np.array([100.0, 1.0])], 2.0)]   # 10 x the energy: step / sqrt(10)
    [[0.035, 0.346]]
    """
    rows = sum(f.size for f in columns)
    out = []
    for f, e in zip(columns, energies):
        peak = np.abs(f).max(axis=1) if f.size else np.zeros(len(f))
        with np.errstate(divide="ignore"):
            step = np.sqrt(12 * COLUMN_FRACTION * max(tail, 0.0) / (max(rows, 1) * e.astype(np.float64)))
        out.append(
            np.clip(step, peak * 2.0**-COLUMN_RANGE_BITS, 4 * peak).astype(np.float32)
        )  # 4 x peak: all round to 0
    return out


def _column_entries(columns: list[np.ndarray], steps: list[np.ndarray]):
    """(rows, values, counts, steps) of the columns' entries that do not round to zero, column
    after column, as :func:`encode` takes them."""
    f = np.concatenate([c.reshape(-1) for c in columns]).astype(np.float64)
    n = np.concatenate([np.full(len(c), c.shape[1] if c.ndim == 2 else 0, np.int64) for c in columns])
    step = np.concatenate(steps).astype(np.float64) if steps else np.zeros(0)
    s = np.repeat(step, n)
    with np.errstate(divide="ignore", invalid="ignore"):
        nz = np.where(s > 0, np.rint(np.abs(f) / s), 0) > 0
    rows = np.arange(f.size) - np.repeat(np.cumsum(n) - n, n)
    counts = np.bincount(np.repeat(np.arange(n.size), n)[nz], minlength=n.size)
    return rows[nz], f[nz].astype(np.float32), counts, step.astype(np.float32)


def encode_columns(columns: list[np.ndarray], steps: list[np.ndarray]) -> tuple[Coded, np.ndarray]:
    """Code dictionary columns (per mode an (m, rows) array) at their steps: the coded streams and
    each column's count of non-zero rows.

    >>> cols = [np.array([[0.6, 0.8], [0.0, -1.0]], np.float32)]
    >>> coded, counts = encode_columns(cols, [np.array([0.1, 0.1], np.float32)])
    >>> counts.tolist(), decode_columns(coded, counts, np.array([0.1, 0.1], np.float32), [(2, 2)])[0].tolist()
    ([2, 1], [[0.6000000238418579, 0.800000011920929], [0.0, -1.0]])
    """
    rows, values, counts, step = _column_entries(columns, steps)
    return encode(rows, values, counts, step), counts


def narrow(x: np.ndarray) -> np.ndarray:
    """Counts and bit lengths as the archive stores them: u16 where every one fits, else u32.

    >>> narrow(np.array([3, 70000])).dtype.str, narrow(np.array([3])).dtype.str
    ('<u4', '<u2')
    """
    return np.asarray(x).astype("<u2" if np.max(x, initial=0) <= 0xFFFF else "<u4")


def columns_bytes(columns: list[np.ndarray], steps: list[np.ndarray]) -> int:
    """Bytes the archive takes for the columns coded by :func:`encode_columns`, with their tables
    (a count, a float32 step, two orders and two segment lengths each), without coding.

    >>> columns_bytes([np.array([[0.6, 0.8]], np.float32)], [np.array([0.1], np.float32)])
    14
    """
    rows, values, counts, step = _column_entries(columns, steps)
    f = _fields(rows, values, counts, step)
    streams = int((-(-f.prefix_bits // 8)).sum() + (-(-f.suffix_bits // 8)).sum())
    lengths = np.concatenate([f.prefix_bits, f.suffix_bits])
    return streams + counts.size * (narrow(counts).itemsize + 4 + 2) + 2 * counts.size * narrow(lengths).itemsize


def decode_columns(
    coded: Coded, counts: np.ndarray, steps: np.ndarray, shapes: list[tuple[int, int]], where: str = "columns"
) -> list[np.ndarray]:
    """The columns :func:`encode_columns` coded, per mode an (m, rows) float32 array of the given
    ``shapes``; ``where`` names them in errors.

    >>> coded, counts = encode_columns([np.array([[0.5, 0.0, -0.25]], np.float32)], [np.array([0.25], np.float32)])
    >>> decode_columns(coded, counts, np.array([0.25], np.float32), [(1, 3)])[0].tolist()
    [[0.5, 0.0, -0.25]]
    """
    m = sum(s[0] for s in shapes)
    if counts.shape != (m,) or steps.shape != (m,) or coded.orders.shape != (m, 2) or coded.lengths.shape != (m, 2):
        raise CorruptFileError(f"{where}: the column tables do not hold one entry for each of the {m} columns")
    n = np.concatenate([np.full(k, r, np.int64) for k, r in shapes]) if shapes else np.zeros(0, np.int64)
    if not np.all(np.isfinite(steps) & (steps >= 0)):
        bad = int(np.argmin(np.isfinite(steps) & (steps >= 0)))
        raise CorruptFileError(f"{where}: column {bad} has quantisation step {steps[bad]}")
    if (counts.astype(np.int64) > n).any():
        bad = int(np.argmax(counts.astype(np.int64) > n))
        raise CorruptFileError(f"{where}: column {bad} claims {int(counts[bad])} rows of {int(n[bad])}")
    rows, values = decode(coded, counts.astype(np.int64), steps, np.arange(m), where) if m else (n[:0], np.zeros(0))
    col = np.repeat(np.arange(m), counts.astype(np.int64))
    if rows.size and (rows >= n[col]).any():
        raise CorruptFileError(
            f"{where}: a column entry lies past its column's {int(n[col][np.argmax(rows >= n[col])])} rows"
        )
    flat = np.zeros(int(n.sum()), np.float32)
    flat[(np.cumsum(n) - n)[col] + rows] = values
    out, at = [], 0
    for k, r in shapes:
        out.append(flat[at : at + k * r].reshape(k, r))
        at += k * r
    return out
