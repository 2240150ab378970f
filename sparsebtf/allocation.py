"""Global rate-distortion allocation: coefficients shared out across all patches and channels.

Algorithm 2 keeps, per patch and channel, coefficients until the error is under eps or their count
reaches tau. With ``allocate="global"`` each patch's dictionary is still chosen by that rule, but
the encoder keeps a longer list of candidates (:func:`candidate_cap`) and then every stored
coefficient is chosen by the largest error reduction per stored byte, over the whole BTF: each
coefficient costs the same bytes, so that is the largest weighted square w_c v^2, where w_c turns a
channel's (normalised) YUV error into linear-RGB error. Within a patch the candidates are sorted
by magnitude, so the choice keeps a prefix of each patch's list, and for a given budget it is the
exact minimiser of the total (weighted) discarded energy over those dictionary choices. Flat
patches give their coefficients to complex ones.

The budget is a coefficient count (the payload of the seed's storage formula: location and value
bytes per coefficient); a target MSE picks the smallest count whose predicted linear-RGB MSE,
the weighted discarded energy summed from the discarded end, meets it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .archive import CHANNELS, ChannelData
from .color import YUV_TO_RGB

#: Candidates per patch kept for the global allocation, as a multiple of the channel's tau.
CAP_FACTOR = 4
MAX_COUNT = 0xFFFF  # the archive's 2-byte count


def candidate_cap(tau: int, elements: int) -> int:
    """How many candidates per patch a channel with cap ``tau`` keeps for the allocation.

    >>> candidate_cap(885, 10 * 10 * 151 * 151), candidate_cap(64, 100)
    (3540, 100)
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
    """Counts per patch and channel, and what they were chosen for: the coefficient count used,
    the predicted linear-RGB MSE and, when a target was given, whether the candidates met it."""

    counts: dict[str, np.ndarray]
    coefficients: int
    predicted_mse: float
    target_met: bool | None = None
    measured_mse: float | None = None  # target mode: the archive's linear-RGB MSE, measured
    measured_pu2_psnr: float | None = None  # PU2 target mode: the archive's PU2-PSNR, measured


def allocate(
    channels: dict[str, ChannelData],
    rests: dict[str, np.ndarray],
    weights: np.ndarray,
    samples: int,
    budget: int | None = None,
    target_mse: float | None = None,
) -> Allocation:
    """Choose how many of each patch's sorted candidates to keep (see the module docstring).

    ``channels`` hold every candidate (``counts`` = candidates per patch), ``rests`` the energy
    each patch left beyond its candidates, ``samples`` the number of RGB samples the MSE is over.
    Exactly one of ``budget`` (coefficients) and ``target_mse`` is given. Ties go to the lower
    channel, then patch, then rank, so the result is deterministic.

    >>> ch = {c: ChannelData(np.zeros(2, np.int64), np.array([2, 2]), np.zeros(4, np.int64),
    ...                      np.array([4.0, 1.0, 3.0, 0.5], np.float32)) for c in CHANNELS}
    >>> rest = {c: np.zeros(2) for c in CHANNELS}
    >>> allocate(ch, rest, np.array([1.0, 0.0, 0.0]), 10, budget=2).counts["Y"].tolist()
    [1, 1]
    """
    if (budget is None) == (target_mse is None):
        raise ValueError("give a budget or a target MSE")
    gains, chan, patch, rank = [], [], [], []
    for ci, c in enumerate(CHANNELS):
        ch = channels[c]
        starts = np.concatenate([[0], np.cumsum(ch.counts)])
        p = np.repeat(np.arange(ch.counts.size), ch.counts)
        gains.append(weights[ci] * ch.values.astype(np.float64) ** 2)
        chan.append(np.full(p.size, ci))
        patch.append(p)
        rank.append(np.arange(p.size) - starts[p])
    g, cidx, pidx, ridx = (np.concatenate(a) for a in (gains, chan, patch, rank))
    order = np.lexsort((ridx, pidx, cidx, -g))
    order = order[g[order] > 0]  # a zero candidate reduces nothing
    sorted_g = g[order]
    rest = sum(weights[ci] * float(rests[c].sum()) for ci, c in enumerate(CHANNELS))
    # discarded[m] = what keeping the best m leaves: summed from the discarded end, never total minus kept
    discarded = rest + np.concatenate([np.cumsum(sorted_g[::-1])[::-1], [0.0]])
    met = None
    if budget is not None:
        m = int(min(max(budget, 0), sorted_g.size))
    else:
        ok = np.flatnonzero(discarded / samples <= target_mse)
        met = bool(ok.size)
        m = int(ok[0]) if ok.size else sorted_g.size
    keep = order[:m]
    counts = {
        c: np.bincount(pidx[keep][cidx[keep] == ci], minlength=channels[c].counts.size) for ci, c in enumerate(CHANNELS)
    }
    return Allocation(counts, m, float(discarded[m] / samples), met)


def truncate(ch: ChannelData, counts: np.ndarray) -> ChannelData:
    """The first ``counts[p]`` candidates of every patch p.

    >>> ch = ChannelData(np.zeros(2, np.int64), np.array([3, 2]), np.arange(5), np.arange(5, dtype=np.float32))
    >>> truncate(ch, np.array([1, 2])).locations.tolist()
    [0, 3, 4]
    """
    starts = np.concatenate([[0], np.cumsum(ch.counts)])[:-1]
    take = np.concatenate([np.arange(s, s + n) for s, n in zip(starts, counts)]) if counts.size else np.zeros(0, int)
    return ChannelData(ch.dictionary, counts.astype(np.int64), ch.locations[take], ch.values[take])


def discarded_energy(ch: ChannelData, rest: np.ndarray, counts: np.ndarray) -> np.ndarray:
    """Per patch the energy left once it keeps ``counts`` of its candidates (rest plus the
    squares of the dropped candidates).

    >>> ch = ChannelData(np.zeros(1, np.int64), np.array([3]), np.arange(3), np.array([3.0, 2.0, 1.0], np.float32))
    >>> discarded_energy(ch, np.array([0.5]), np.array([1])).tolist()
    [5.5]
    """
    starts = np.concatenate([[0], np.cumsum(ch.counts)])
    sq = ch.values.astype(np.float64) ** 2
    out = rest.astype(np.float64).copy()
    for p in range(ch.counts.size):
        out[p] += sq[starts[p] + counts[p] : starts[p + 1]].sum()
    return out
