"""Direction sets (the sampled light or view directions of a BTF) and angular interpolation weights.

Directions are stored as polar angle theta (from the surface normal) and azimuth phi, in degrees.
All neighbour searches work on 3-D unit vectors, so the pole (where phi is undefined), the
phi = +-180 degree seam and directions below the last sampled ring need no special cases.
"""

from __future__ import annotations

import functools
import json
from collections.abc import Iterator
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Literal

import numpy as np

from .errors import FormatError, ParameterError

Interp = Literal["nearest", "bilinear", "gaussian"]
INTERPOLATIONS: tuple[str, ...] = ("nearest", "bilinear", "gaussian")


def check_interp(method: str) -> str:
    """``method`` if it names an interpolation, else the one message every door gives.

    >>> check_interp("gaussian")
    'gaussian'
    """
    if method not in INTERPOLATIONS:
        raise ParameterError(f"interp = {method!r}: must be one of {', '.join(INTERPOLATIONS)}")
    return method


#: Directions closer than this (radians) to a sample are that sample: interpolation returns it exactly.
SNAP_RAD = 1e-6


def unit_vectors(theta_deg: np.ndarray, phi_deg: np.ndarray) -> np.ndarray:
    """(..., 3) unit vectors for polar angle theta and azimuth phi in degrees (z = normal).

    >>> unit_vectors(np.array([0.0, 90.0]), np.array([0.0, 90.0])).round(6)
    array([[0., 0., 1.],
           [0., 1., 0.]])
    """
    t = np.radians(np.asarray(theta_deg, dtype=np.float64))
    p = np.radians(np.asarray(phi_deg, dtype=np.float64))
    return np.stack([np.sin(t) * np.cos(p), np.sin(t) * np.sin(p), np.cos(t)], axis=-1)


def angular_distance(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Great-circle distance in radians between unit vectors; chord-based, exact near zero.

    >>> d = angular_distance(unit_vectors(0.0, 0.0), unit_vectors([90.0, 1e-6], 0.0))
    >>> bool(np.allclose(d, np.radians([90.0, 1e-6]), rtol=1e-9, atol=0))
    True
    """
    chord = np.linalg.norm(np.asarray(a) - np.asarray(b), axis=-1)
    return 2.0 * np.arcsin(np.clip(chord / 2.0, 0.0, 1.0))


#: The most directions a set may hold. The checks below compare every pair; a set this large
#: with a second of its size already means 2.7e8 angular images, more than any format here holds.
MAX_DIRECTIONS = 16384


def _chords(vectors: np.ndarray, rows: int | None = None) -> Iterator[tuple[int, np.ndarray]]:
    """(first row a, squared chords from vectors a .. a + rows - 1 to every vector), a block at a
    time: about 2^21 distances (50 MB) each, whatever the set's size."""
    rows = rows or max(1, 2**21 // len(vectors))
    for a in range(0, len(vectors), rows):
        yield a, np.sum((vectors[a : a + rows, None, :] - vectors[None, :, :]) ** 2, axis=-1)


def coincident(vectors: np.ndarray, rows: int | None = None) -> tuple[int, int] | None:
    """The first pair i < j of unit vectors within :data:`SNAP_RAD` of each other (two samples of
    one direction: interpolation between them divides by zero, and images named by angle collide),
    else None; ``rows`` at a time.

    >>> coincident(unit_vectors(np.array([0.0, 40.0, 0.0]), np.array([0.0, 0.0, 90.0])))
    (0, 2)
    """
    limit = (2.0 * np.sin(SNAP_RAD / 2.0)) ** 2  # the chord's square at SNAP_RAD
    for a, d in _chords(vectors, rows):
        later = np.arange(len(vectors))[None, :] > np.arange(a, a + len(d))[:, None]
        hit = np.argwhere((d < limit) & later)
        if len(hit):
            return a + int(hit[0][0]), int(hit[0][1])
    return None


@dataclass(frozen=True, eq=False)
class DirectionSet:
    """An ordered list of sampled directions; the index of a direction is its position here.

    >>> ds = DirectionSet("two", np.array([0.0, 45.0]), np.array([0.0, 90.0]))
    >>> len(ds), ds.index_of(45.0, 90.0), ds.weights(np.array([40.0]), np.array([90.0]), "nearest")[0].tolist()
    (2, 1, [[1]])
    """

    name: str
    theta_deg: np.ndarray
    phi_deg: np.ndarray
    _vectors: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        try:
            theta = np.asarray(self.theta_deg, dtype=np.float64).reshape(-1)
            phi = np.asarray(self.phi_deg, dtype=np.float64).reshape(-1)
        except (TypeError, ValueError):
            raise ParameterError(
                f"direction set {self.name!r}: theta_deg and phi_deg must be lists of numbers"
            ) from None
        if theta.shape != phi.shape or theta.size == 0:
            raise ParameterError(
                f"direction set {self.name!r}: theta ({theta.size}) and phi ({phi.size}) "
                "must be equally long and non-empty"
            )
        if theta.size > MAX_DIRECTIONS:
            raise ParameterError(
                f"direction set {self.name!r}: {theta.size} directions, more than the {MAX_DIRECTIONS} a set may hold"
            )
        if not (np.all(np.isfinite(theta)) and np.all(np.isfinite(phi))):
            raise ParameterError(f"direction set {self.name!r}: non-finite angle")
        if np.any(theta < 0) or np.any(theta > 90):
            bad = int(np.flatnonzero((theta < 0) | (theta > 90))[0])
            raise ParameterError(
                f"direction set {self.name!r}: direction {bad} has theta {theta[bad]} degrees, outside [0, 90]"
            )
        vectors = unit_vectors(theta, phi)
        same = coincident(vectors)
        if same is not None:
            i, j = same
            raise ParameterError(
                f"direction set {self.name!r}: directions {i} (theta {theta[i]:g}, phi {phi[i]:g}) and {j} "
                f"(theta {theta[j]:g}, phi {phi[j]:g}) are the same direction"
            )
        object.__setattr__(self, "theta_deg", theta)
        object.__setattr__(self, "phi_deg", phi)
        object.__setattr__(self, "_vectors", vectors)

    def __len__(self) -> int:
        return int(self.theta_deg.size)

    def __eq__(self, other: object) -> bool:
        return (
            isinstance(other, DirectionSet)
            and len(self) == len(other)
            and bool(np.all(angular_distance(self._vectors, other._vectors) < SNAP_RAD))
        )

    __hash__ = None  # type: ignore[assignment]

    @property
    def vectors(self) -> np.ndarray:
        return self._vectors

    def to_dict(self) -> dict:
        return {"name": self.name, "theta_deg": self.theta_deg.tolist(), "phi_deg": self.phi_deg.tolist()}

    @classmethod
    def from_dict(cls, d: dict) -> DirectionSet:
        if not isinstance(d, dict) or "theta_deg" not in d or "phi_deg" not in d:
            raise ParameterError("a direction set is a JSON object with theta_deg and phi_deg lists (degrees)")
        return cls(str(d.get("name", "custom")), d["theta_deg"], d["phi_deg"])

    @classmethod
    def read_json(cls, path: str | Path) -> DirectionSet:
        """The direction set in a JSON file (``{"theta_deg": [...], "phi_deg": [...]}``); a bad
        one is a :class:`FormatError` naming the file.

        >>> _ = (tmp / "d.json").write_text('{"theta_deg": [0, 40], "phi_deg": [0, 0]}')
        >>> len(DirectionSet.read_json(tmp / "d.json"))
        2
        """
        try:
            obj = json.loads(Path(path).read_text())
            return cls.from_dict(obj)
        except ParameterError as err:
            raise FormatError(f"{path}: {err}") from None
        except ValueError as err:  # not JSON, or not text
            raise FormatError(f"{path}: not a readable direction set JSON ({err})") from None

    def index_of(self, theta_deg: float, phi_deg: float, tol_deg: float = 0.05) -> int | None:
        """Index of the sample at (theta, phi), or None if no sample is within ``tol_deg``."""
        d = angular_distance(self._vectors, unit_vectors(theta_deg, phi_deg))
        i = int(np.argmin(d))
        return i if d[i] <= np.radians(tol_deg) else None

    def neighbours(self, theta_deg: np.ndarray, phi_deg: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
        """The ``n`` nearest samples of each query, nearest first; ties broken by lower index.

        Returns (indices (M, n), distances in radians (M, n)).
        """
        q = unit_vectors(np.atleast_1d(theta_deg), np.atleast_1d(phi_deg))
        d = angular_distance(q[:, None, :], self._vectors[None, :, :])
        n = min(n, len(self))
        # Stable sort on distance keeps the lower index first among equal distances.
        order = np.argsort(d, axis=1, kind="stable")[:, :n]
        return order, np.take_along_axis(d, order, axis=1)

    @functools.cached_property
    def _spacing(self) -> float:
        if len(self) < 2:
            return float(np.pi / 2)
        nearest = np.empty(len(self))
        for a, d in _chords(self._vectors):
            d[np.arange(len(d)), np.arange(a, a + len(d))] = np.inf
            nearest[a : a + len(d)] = d.min(axis=1)
        return float(np.mean(2.0 * np.arcsin(np.clip(np.sqrt(nearest) / 2.0, 0.0, 1.0))))

    def spacing_rad(self) -> float:
        """Mean distance from each sample to its nearest other sample (the set's angular resolution),
        computed once per set: every gaussian interpolation asks for it."""
        return self._spacing

    def weights(self, theta_deg: np.ndarray, phi_deg: np.ndarray, method: str) -> tuple[np.ndarray, np.ndarray]:
        """Interpolation indices and weights (each (M, n), weights summing to one) for queries.

        ``nearest``: the nearest sample. ``bilinear``: the two nearest, weighted by inverse distance
        (the seed's equation (1): alpha = d_s / (d_s + d_t)). ``gaussian``: the three nearest with
        weights exp(-d^2 / (2 sigma^2)), sigma = half the set's mean sample spacing (the 3 x 3
        light x view neighbourhood follows from applying it to both sets). A query within
        ``SNAP_RAD`` of a sample gets exactly that sample.
        """
        n = {"nearest": 1, "bilinear": 2, "gaussian": 3}[check_interp(method)]
        check_angles(theta_deg, phi_deg)
        idx, d = self.neighbours(theta_deg, phi_deg, n)
        if method == "nearest" or idx.shape[1] == 1:
            w = np.ones_like(d[:, :1])
            idx = idx[:, :1]
        elif method == "bilinear":
            total = d[:, 0] + d[:, 1]
            safe = np.where(total > 0, total, 1.0)
            w = np.stack([d[:, 1] / safe, d[:, 0] / safe], axis=1)
        else:
            sigma = 0.5 * self.spacing_rad()
            # Subtract the nearest distance before exponentiating: the same ratios, no underflow.
            logw = -(d**2 - d[:, :1] ** 2) / (2.0 * sigma**2)
            w = np.exp(logw)
            w /= w.sum(axis=1, keepdims=True)
        snap = d[:, 0] < SNAP_RAD
        if np.any(snap):
            w = w.copy()
            w[snap] = 0.0
            w[snap, 0] = 1.0
        return idx, w


THETA_MAX = 90.0  # degrees from the normal: a direction below the horizon has no sample
PHI_LIMIT = 360.0  # |phi| in degrees


def check_angles(theta_deg: np.ndarray | float, phi_deg: np.ndarray | float) -> None:
    """Query directions must be above the horizon (theta in [0, 90]) with |phi| <= 360, finite.

    >>> check_angles(95.0, 0.0)
    Traceback (most recent call last):
    ...
    sparsebtf.errors.ParameterError: theta = 95: must be between 0 and 90 degrees
    """
    for name, v, lo, hi in (("theta", theta_deg, 0.0, THETA_MAX), ("phi", phi_deg, -PHI_LIMIT, PHI_LIMIT)):
        a = np.asarray(v, dtype=np.float64).reshape(-1)
        bad = ~np.isfinite(a) | (a < lo) | (a > hi)
        if bad.any():
            raise ParameterError(f"{name} = {a[bad][0]:g}: must be between {lo:g} and {hi:g} degrees")


def _rings(name: str, thetas: list[float], counts: list[int]) -> DirectionSet:
    if len(thetas) != len(counts) or min(counts, default=0) < 1:
        raise ParameterError(
            f"direction set {name!r}: {len(thetas)} ring angles and {len(counts)} counts "
            f"{list(counts)}; each ring needs one angle and a count of 1 or more"
        )
    theta: list[float] = []
    phi: list[float] = []
    for t, c in zip(thetas, counts):
        for j in range(c):
            theta.append(t)
            phi.append(360.0 * j / c if c > 1 else 0.0)
    return DirectionSet(name, np.array(theta), np.array(phi))


def _ubo2014() -> DirectionSet:
    table = json.loads(resources.files("sparsebtf").joinpath("data/ubo2014.json").read_text())
    return DirectionSet("ubo2014", np.array(table["theta_deg"]), np.array(table["phi_deg"]))


#: Ring layout of UBO2014 (151 directions); the exact azimuths come from the shipped table.
UBO2014_RINGS = ([0, 11, 23.5, 30, 37.5, 45, 52.5, 60, 67.5, 75], [1, 6, 12, 12, 12, 18, 18, 24, 24, 24])
#: Ring layout of UBO2003 (81 directions), azimuths evenly spaced from 0.
UBO2003_RINGS = ([0, 15, 30, 45, 60, 75], [1, 6, 12, 18, 20, 24])


def builtin(name: str) -> DirectionSet:
    """A named direction set: ``ubo2014`` (151) or ``ubo2003`` (81).

    >>> len(builtin("ubo2014")), len(builtin("ubo2003"))
    (151, 81)
    """
    if name == "ubo2014":
        return _ubo2014()
    if name == "ubo2003":
        return _rings("ubo2003", *UBO2003_RINGS)
    raise ParameterError(f"unknown direction set {name!r}; built-in sets are ubo2014, ubo2003")


def ring_set(name: str, thetas: list[float], counts: list[int]) -> DirectionSet:
    """A set of rings of evenly spaced azimuths (for small test samplings and user layouts).

    >>> ring_set("test", [0, 40], [1, 3]).phi_deg.tolist()
    [0.0, 0.0, 120.0, 240.0]
    """
    return _rings(name, thetas, counts)


def from_file(name: str, theta_deg: np.ndarray, phi_deg: np.ndarray, where: str) -> DirectionSet:
    """A reader's direction set: the built-in set it equals (:func:`match_builtin`), else its own;
    a bad one is a :class:`FormatError` naming the file ``where``.

    >>> from_file("file-light", np.array([0.0, 0.0]), np.array([0.0, 90.0]), "m.btf")
    Traceback (most recent call last):
    ...
    sparsebtf.errors.FormatError: m.btf: direction set 'file-light': directions 0 (theta 0, phi 0) and 1 (theta 0, phi 90) are the same direction
    """
    try:
        return match_builtin(DirectionSet(name, theta_deg, phi_deg))
    except ParameterError as err:
        raise FormatError(f"{where}: {err}") from None


def match_builtin(ds: DirectionSet) -> DirectionSet:
    """Return the built-in set equal to ``ds`` (same directions, same order), else ``ds`` itself.

    >>> ds = builtin("ubo2003")
    >>> match_builtin(DirectionSet("copy", ds.theta_deg, ds.phi_deg)).name
    'ubo2003'
    """
    for name in ("ubo2014", "ubo2003"):
        b = builtin(name)
        if b == ds:
            return b
    return ds
