"""Global rate-distortion allocation: coefficients shared out across all patches and channels.

Algorithm 2 keeps, per patch and channel, coefficients until the error is under eps or their count
reaches tau. With ``allocate="global"`` each patch's dictionary is still chosen by that rule, but
the encoder keeps a longer list of candidates (:func:`candidate_cap`) and then every stored
coefficient is chosen over the whole BTF by the error it removes per stored byte. A candidate's
error reduction is its weighted square w_c v^2 (w_c turns a channel's, possibly normalised, YUV
error into linear-RGB error). Its bytes are its own (``per``: the mean a coefficient takes in the
archive's entropy-coded layout, about 1.7, measured by :func:`sparsebtf.compress.reallocate` on
the archive it is about to write) plus those of the dictionary columns it needs that nothing else
ships: the archive stores only the columns in use, entropy-coded (``row``: the mean bytes a
column's row takes there, measured the same way), and a light or view column costs as much as
about 50 to 100 coefficients. Flat patches give their
coefficients to complex ones, and a column that only a few weak coefficients would use is not
shipped at all.

The choice minimises D + lambda R (discarded energy plus a price per byte): for a price lambda a
candidate is worth keeping when w_c v^2 > lambda x its bytes, and a column is shipped when the
coefficients that need it remove more than lambda x its bytes (:func:`_select`, which drops such
columns until none is left). The price is bisected for a budget in bytes (then the room left is
filled with the best candidates on columns already shipped) or for a target MSE, predicted as the
weighted discarded energy summed over what is discarded. The default budget is the preset's
storage: the bytes its coefficient count (every patch at tau) takes in the seed's layout with the
columns it uses when chosen by magnitude alone (:func:`preset_bytes`); the coded layout and the
column-aware choice spend them better. A normalised archive's
table (mean and std per angular image) is storage too: a budget holds it, and the coefficients
get the rest.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .archive import CHANNELS, ChannelData, coefficient_cost, column_costs
from .color import YUV_TO_RGB
from .errors import ParameterError

#: Candidates per patch kept for the global allocation, as a multiple of the channel's tau. In a
#: preset's bytes the coded layout keeps 9 times tau's Y coefficients a patch on leather (100 x
#: 100), up to 20 times on its complex patches: at 8, 32 % of its Y patches stopped at the cap and
#: at 16, 7 %, for an MSE 13 % lower than at 8 and 0.2 % above 32's; 32 doubles the memory (20
#: bytes a candidate, and 77 in the allocation) for that (BENCHMARKS.md).
CAP_FACTOR = 16
MAX_COUNT = 0xFFFF  # the archive's 2-byte count
CHUNK = 1 << 22  # candidates whose column ids are worked out at a time (temporaries: about 0.3 GB)
PRICE_STEPS = 24  # bisections of the price per byte, in log scale over the gains' range


def candidate_cap(tau: int, elements: int) -> int:
    """How many candidates per patch a channel with cap ``tau`` keeps for the allocation.

    >>> candidate_cap(885, 10 * 10 * 151 * 151), candidate_cap(64, 100)
    (14160, 100)
    """
    return int(min(CAP_FACTOR * tau, elements, MAX_COUNT))


def channel_weights(norm: np.ndarray | None) -> np.ndarray:
    """(3,) linear-RGB squared error per unit of squared error in Y, U, V coefficients: the squared
    column norms of the YUV -> RGB matrix, times the mean variance of the channel's angular
    images when the archive is normalised (its coefficients are then in units of std).

    >>> channel_weights(None).round(3)
    array([3.   , 4.285, 1.636])
    """
    w = (YUV_TO_RGB**2).sum(axis=0)
    if norm is not None:
        w = w * (norm[1].astype(np.float64) ** 2).reshape(3, -1).mean(axis=1)
    return w


@dataclass
class Allocation:
    """What the allocation keeps (per channel, a mask over the candidates, and the counts per
    patch), what it costs (coefficients; payload bytes: their locations and values and the
    dictionary columns they use), the predicted linear-RGB MSE and, when a target was given,
    whether the candidates met it."""

    keep: dict[str, np.ndarray]
    counts: dict[str, np.ndarray]
    coefficients: int
    payload_bytes: int
    column_bytes: int
    predicted_mse: float
    target_met: bool | None = None
    measured_mse: float | None = None  # target mode: the archive's linear-RGB MSE, measured
    measured_pu2_psnr: float | None = None  # PU2 target mode: the archive's PU2-PSNR, measured


def at_cap(alloc: Allocation, candidates: dict[str, ChannelData]) -> dict[str, int]:
    """Patches per channel that kept every candidate they had: those the cap (:data:`CAP_FACTOR`)
    may have held back, which the report counts so that a binding cap shows.

    >>> ch = ChannelData(np.zeros(2, np.int64), np.array([3, 3]), np.zeros(6, np.int64), np.zeros(6, np.float32))
    >>> at_cap(Allocation({}, {"Y": np.array([3, 1])}, 4, 0, 0, 0.0), {"Y": ch})
    {'Y': 1}
    """
    return {c: int(np.count_nonzero(n >= candidates[c].counts)) for c, n in alloc.counts.items()}


class _Candidates:
    """Every candidate with a gain, in a deterministic order (gain down, then channel, patch,
    rank), as flat arrays: gain, where it came from (``index`` into the channels' candidates laid
    end to end) and, mode by mode, the ids of the four dictionary columns it needs. Selections
    are positions in this order."""

    def __init__(
        self,
        channels: dict[str, ChannelData],
        weights: np.ndarray,
        dims: tuple[int, ...],
        k: int,
        per: float | None,
        row: float | None = None,
    ):
        self.paper = coefficient_cost(int(np.prod(dims)))
        self.per = float(self.paper if per is None else per)
        base = np.concatenate([[0], np.cumsum(dims)])[:-1]  # a dictionary's columns: mode after mode
        span = int(sum(dims))
        costs = np.array(column_costs(dims), np.float64) if row is None else row * np.array(dims, np.float64)
        self.cost = np.tile(np.repeat(costs, dims), len(CHANNELS) * k)
        self.sizes = [channels[c].values.size for c in CHANNELS]
        g = np.concatenate([weights[ci] * channels[c].values.astype(np.float64) ** 2 for ci, c in enumerate(CHANNELS)])
        # laid out by channel, patch and rank already: a stable sort keeps that order among ties
        order = np.argsort(-g, kind="stable")
        self.index = order[g[order] > 0]  # a zero candidate reduces nothing
        del order
        self.g, self.size = g[self.index], g.size
        del g
        # where each candidate, in this order, comes from: channel, patch and the ids of its
        # dictionary columns, filled a chunk at a time so that the temporaries stay small: the
        # peak is then the selection's, 77 bytes a candidate, where whole arrays took 163
        starts = np.cumsum([0, *self.sizes])
        self.chan = (np.searchsorted(starts, self.index, side="right") - 1).astype(np.int8)
        self.patch = np.empty(self.index.size, np.int32)
        self.cols = np.empty((len(dims), self.index.size), np.int32)  # (modes, candidates)
        strides = np.cumprod([1, *dims[:0:-1]])[::-1]
        for lo in range(0, self.index.size, CHUNK):
            at = self.index[lo : lo + CHUNK]
            ci = self.chan[lo : lo + CHUNK].astype(np.int64)
            for i, c in enumerate(CHANNELS):  # each chunk's candidates of channel c
                here = np.flatnonzero(ci == i)
                if here.size == 0:
                    continue
                ch, own = channels[c], at[here] - starts[i]
                first = np.concatenate([[0], np.cumsum(ch.counts)])
                patch = np.searchsorted(first, own, side="right") - 1
                self.patch[lo + here] = patch
                owner = (i * k + np.asarray(ch.dictionary, np.int64)[patch]) * span
                locs = np.asarray(ch.locations, np.int64)[own]
                for j in range(len(dims)):
                    self.cols[j, lo + here] = owner + base[j] + locs // strides[j] % dims[j]
        # prices from the largest gain per byte (nothing is kept) down to where everything pays
        # for its bytes and for every column it needs
        self.prices = (self.g[0] / self.per, self.g[-1] / (self.per + self.cost.max())) if self.g.size else (1.0, 1.0)

    def columns(self, kept: np.ndarray) -> int:
        """Bytes of the dictionary columns the kept candidates (positions) need."""
        used = np.zeros(self.cost.size, bool)
        used[self.cols[:, kept].reshape(-1)] = True
        return int(self.cost[used].sum())

    def payload(self, kept: np.ndarray, per: float | None = None) -> int:
        """Bytes of the kept candidates (positions), at ``per`` bytes each, and of their columns."""
        return int(np.ceil((self.per if per is None else per) * kept.size)) + self.columns(kept)

    def discarded(self, kept: np.ndarray) -> float:
        """The weighted energy of every candidate not kept, summed over those (no cancellation)."""
        mask = np.ones(self.g.size, bool)
        mask[kept] = False
        return float(self.g[mask].sum())


def _select(cand: _Candidates, price: float) -> np.ndarray:
    """Positions of the candidates kept at ``price`` per byte: those whose gain beats their own
    bytes, minus those on a column whose users together do not pay for it (dropped until none)."""
    n = int(np.searchsorted(-cand.g, -price * cand.per, side="left"))
    net, cols = cand.g[:n] - price * cand.per, cand.cols[:, :n]
    alive, kept = np.ones(cand.cost.size, bool), np.ones(n, bool)
    while True:
        value = sum(np.bincount(c, weights=net, minlength=alive.size) for c in cols)
        weak = (value > 0) & (value < price * cand.cost)
        if not weak.any():
            return np.flatnonzero(kept)
        alive[weak] = False
        kept &= alive[cols].all(axis=0)
        net = np.where(kept, net, 0.0)


def _fill(cand: _Candidates, kept: np.ndarray, room: int) -> np.ndarray:
    """``kept`` plus the best candidates on columns already shipped, ``room`` bytes' worth."""
    used = np.zeros(cand.cost.size, bool)
    used[cand.cols[:, kept].reshape(-1)] = True
    free = np.ones(cand.g.size, bool)
    free[kept] = False
    more = np.flatnonzero(free & used[cand.cols].all(axis=0))
    return np.sort(np.concatenate([kept, more[: int(max(room, 0) // cand.per)]]))


def _trim(cand: _Candidates, kept: np.ndarray, allowed: float) -> np.ndarray:
    """``kept`` less its weakest candidates while the discarded energy stays within ``allowed``: a
    price only reaches the points where a column and its coefficients come in together, and the
    smallest archive for a target lies between them. ``kept`` is sorted (strongest first)."""
    spare = allowed - cand.discarded(kept)
    dropped = np.cumsum(cand.g[kept][::-1])  # the weakest first, summed as they are dropped
    return kept[: kept.size - int(np.searchsorted(dropped, spare, side="right"))]


def _boundary(holds, prices: tuple[float, float]) -> tuple[float, float]:
    """Prices (below, above) either side of where ``holds`` turns true, bisected in log scale
    between ``prices`` (top: nothing is kept, and ``holds`` is true; bottom: everything is); both
    are the bottom price when it holds there too."""
    hi, lo = np.log(prices[0]), np.log(prices[1])
    if holds(float(np.exp(lo))):
        return float(np.exp(lo)), float(np.exp(lo))
    for _ in range(PRICE_STEPS):
        mid = (hi + lo) / 2
        hi, lo = (mid, lo) if holds(float(np.exp(mid))) else (hi, mid)
    return float(np.exp(lo)), float(np.exp(hi))


def allocate(
    channels: dict[str, ChannelData],
    rests: dict[str, np.ndarray],
    weights: np.ndarray,
    samples: int,
    dims: tuple[int, ...],
    k: int,
    budget: int | None = None,
    target_mse: float | None = None,
    table_bytes: int = 0,
    per: float | None = None,
    row: float | None = None,
) -> Allocation:
    """Choose which of each patch's candidates to keep (see the module docstring).

    ``channels`` hold every candidate (``counts`` = candidates per patch), ``rests`` the energy
    each patch left beyond its candidates, ``samples`` the number of RGB samples the MSE is over,
    ``dims`` and ``k`` the dictionaries' shape. Exactly one of ``budget`` (payload bytes; a
    preset's: :func:`preset_bytes`) and ``target_mse`` is given; a budget also holds ``table_bytes``
    (a normalised archive's table), so what the archive's coefficients get is the rest. ``per``:
    bytes a kept coefficient is charged (the seed's layout's when None; the coded archive's mean,
    calibrated by :func:`sparsebtf.compress.reallocate`); ``row``: bytes a shipped column's row
    is charged (float16's 2 when None; the coded archive's mean, calibrated alike). Ties go to the lower channel, then patch, then rank, so the
    result is deterministic.

    >>> ch = {c: ChannelData(np.zeros(2, np.int64), np.array([2, 2]), np.array([0, 1, 0, 1]),
    ...                      np.array([4.0, 1.0, 3.0, 0.5], np.float32)) for c in CHANNELS}
    >>> rest = {c: np.zeros(2) for c in CHANNELS}
    >>> a = allocate(ch, rest, np.array([1.0, 0.0, 0.0]), 10, (1, 1, 1, 2), 1, budget=2 * 5 + 10)
    >>> a.counts["Y"].tolist(), a.payload_bytes   # both patches' first candidate, on shared columns
    ([1, 1], 20)
    """
    if (budget is None) == (target_mse is None):
        raise ValueError("give a budget or a target MSE")
    cand = _Candidates(channels, weights, dims, k, per, row)
    rest = sum(weights[ci] * float(rests[c].sum()) for ci, c in enumerate(CHANNELS))
    met = None
    if budget is not None:
        check_room(budget, table_bytes)
        room = budget - table_bytes
        kept = _select(cand, _boundary(lambda p: cand.payload(_select(cand, p)) <= room, cand.prices)[1])
        kept = _fill(cand, kept, room - cand.payload(kept))
    else:

        def misses(kept: np.ndarray) -> bool:
            return (rest + cand.discarded(kept)) / samples > target_mse

        every = np.arange(cand.g.size)
        met = not misses(every)
        kept = every[:0]
        if met and misses(kept):  # the highest price (the smallest archive) that still meets it
            kept = _select(cand, _boundary(lambda p: misses(_select(cand, p)), cand.prices)[0])
            kept = every if misses(kept) else _trim(cand, kept, target_mse * samples - rest)
        elif not met:
            kept = every
    mask = np.zeros(cand.size, bool)
    mask[cand.index[kept]] = True
    keep, counts, start = {}, {}, 0
    for ci, c in enumerate(CHANNELS):
        keep[c] = mask[start : start + cand.sizes[ci]]
        counts[c] = np.bincount(cand.patch[kept][cand.chan[kept] == ci], minlength=channels[c].counts.size)
        start += cand.sizes[ci]
    predicted = (rest + cand.discarded(kept)) / samples
    return Allocation(keep, counts, int(kept.size), cand.payload(kept), cand.columns(kept), predicted, met)


def preset_bytes(
    channels: dict[str, ChannelData], weights: np.ndarray, dims: tuple[int, ...], k: int, count: int
) -> int:
    """A preset's storage, in the seed's layout: the bytes the ``count`` best candidates take (5
    each for a UBO2014-sized point) with the dictionary columns they use.

    >>> ch = {c: ChannelData(np.zeros(1, np.int64), np.array([2]), np.array([0, 1]),
    ...                      np.array([4.0, 1.0], np.float32)) for c in CHANNELS}
    >>> preset_bytes(ch, np.array([1.0, 0.0, 0.0]), (1, 1, 1, 2), 1, 2)   # 2 x 5 bytes, 5 columns
    24
    """
    cand = _Candidates(channels, weights, dims, k, None)
    return cand.payload(np.arange(min(max(count, 0), cand.g.size)))


def budget_of(budget_bytes: int | None, bits_per_texel: float | None, texels: int) -> int | None:
    """The byte budget a job gives: ``budget_bytes``, or ``bits_per_texel`` over ``texels``; None
    for the preset's storage.

    >>> budget_of(None, 8.0, 100), budget_of(500, None, 100), budget_of(None, None, 100)
    (100, 500, None)
    """
    if budget_bytes is not None:
        return budget_bytes
    return None if bits_per_texel is None else int(bits_per_texel * texels / 8)


def check_room(budget: int, table_bytes: int) -> None:
    """Refuse a budget that cannot hold a normalised archive's table.

    >>> check_room(1000, 1000)
    >>> check_room(999, 1000)
    Traceback (most recent call last):
    ...
    sparsebtf.errors.ParameterError: the budget (999 bytes) is smaller than the normalisation table (1,000 bytes) it must hold: give normalise off or a larger budget
    """
    if budget < table_bytes:
        raise ParameterError(
            f"the budget ({budget:,} bytes) is smaller than the normalisation table ({table_bytes:,} bytes) "
            "it must hold: give normalise off or a larger budget"
        )


def keep_only(ch: ChannelData, keep: np.ndarray) -> ChannelData:
    """The candidates ``keep`` marks, in their order (each patch stays in descending magnitude).

    >>> ch = ChannelData(np.zeros(2, np.int64), np.array([3, 2]), np.arange(5), np.arange(5, dtype=np.float32))
    >>> part = keep_only(ch, np.array([True, False, True, False, True]))
    >>> part.counts.tolist(), part.locations.tolist()
    ([2, 1], [0, 2, 4])
    """
    owner = np.repeat(np.arange(ch.counts.size), ch.counts)
    counts = np.bincount(owner[keep], minlength=ch.counts.size)
    return ChannelData(ch.dictionary, counts.astype(np.int64), ch.locations[keep], ch.values[keep])


def discarded_energy(ch: ChannelData, rest: np.ndarray, keep: np.ndarray) -> np.ndarray:
    """Per patch the energy left once it keeps the candidates ``keep`` marks (rest plus the
    squares of the dropped candidates).

    >>> ch = ChannelData(np.zeros(1, np.int64), np.array([3]), np.arange(3), np.array([3.0, 2.0, 1.0], np.float32))
    >>> discarded_energy(ch, np.array([0.5]), np.array([True, False, False])).tolist()
    [5.5]
    """
    owner = np.repeat(np.arange(ch.counts.size), ch.counts)
    sq = ch.values.astype(np.float64) ** 2
    return rest.astype(np.float64) + np.bincount(owner[~keep], weights=sq[~keep], minlength=ch.counts.size)
