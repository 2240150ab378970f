"""Training sets: the sampled data points of one channel, read in batches.

Algorithm 1 passes over every training point at each dictionary update. Holding them in memory
caps training at a few dozen full-size patches (a UBO2014 point is 9 MB); a :class:`PointFile` keeps
them on disk, written once by :func:`write_points`, and each update reads them back a batch at a
time (``pread`` into one buffer, no memory map), so training memory is set by the batch, not by
the number of points. :class:`PointArray` serves points already in memory the same way.
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Protocol

import numpy as np

from .errors import CorruptFileError, ParameterError
from .formats.npyfmt import npy_header


class Points(Protocol):
    """N data points of shape ``dims``, readable by consecutive ranges."""

    n: int
    dims: tuple[int, ...]

    def read(self, first: int, count: int, out: np.ndarray | None = None) -> np.ndarray:
        """Points ``first .. first + count - 1``: possibly a view of the points, or of ``out``
        (a buffer a previous call returned, reused: fresh pages are slow), valid until the next
        call that is given the same buffer."""
        ...


class PointArray:
    """Points held in memory: an (N, n1, n2, n3, n4) array.

    >>> p = PointArray(np.zeros((3, 2, 2, 2, 2), np.float32))
    >>> p.n, p.dims, p.read(1, 2).shape
    (3, (2, 2, 2, 2), (2, 2, 2, 2, 2))
    """

    def __init__(self, points: np.ndarray):
        self.points = np.ascontiguousarray(points, dtype=np.float32)
        self.n, self.dims = len(self.points), tuple(self.points.shape[1:])

    def read(self, first: int, count: int, out: np.ndarray | None = None) -> np.ndarray:
        return self.points[first : first + count]


class PointFile:
    """Points in a float32 ``.npy`` file, read with ``pread``: memory is one batch.

    >>> (y,) = write_points([tmp / "y.npy"], 2, (2, 2, 3, 3), lambda i: np.full((1, 2, 2, 3, 3), i))
    >>> float(PointFile(y).read(1, 1).max()), PointFile(y).n
    (1.0, 2)
    """

    def __init__(self, path: str | Path):
        self.path = Path(path)
        shape, _, dtype, self._offset = npy_header(self.path)
        if len(shape) != 5 or np.dtype(dtype) != np.float32:
            raise CorruptFileError(f"{self.path}: not a float32 training set of 4-D points (shape {shape})")
        self.n, self.dims = int(shape[0]), tuple(int(d) for d in shape[1:])
        self._size = int(np.prod(self.dims))
        self._file = open(self.path, "rb")

    def read(self, first: int, count: int, out: np.ndarray | None = None) -> np.ndarray:
        count = max(0, min(count, self.n - first))
        fits = out is not None and out.dtype == np.float32 and out.shape[1:] == self.dims and len(out) >= count
        buf = out[:count] if fits and out.flags.c_contiguous else np.empty((count, *self.dims), np.float32)
        got = os.preadv(self._file.fileno(), [memoryview(buf).cast("B")], self._offset + first * self._size * 4)
        if got != buf.nbytes:
            raise CorruptFileError(f"{self.path}: training set truncated at point {first}")
        return buf

    def close(self) -> None:
        self._file.close()


def write_points(
    paths: Sequence[str | Path], n: int, dims: tuple[int, ...], point: Callable[[int], np.ndarray]
) -> list[Path]:
    """Write ``point(i)`` - one (len(paths), *dims) array per i < n, e.g. a patch's Y, U and V -
    to one training set per path, reading each point once. Finished sets (a ``.done`` file
    beside each names its shape) are kept, so a resumed run does not sample again.

    >>> y, u = write_points([tmp / "y.npy", tmp / "u.npy"], 2, (2, 2, 3, 3), lambda i: np.full((2, 2, 2, 3, 3), i))
    >>> float(PointFile(u).read(1, 1).max())
    1.0
    """
    paths = [Path(p) for p in paths]
    done = [p.with_name(p.name + ".done") for p in paths]
    if all(d.exists() and json.loads(d.read_text()) == [n, *dims] for d in done):
        return paths
    offsets = []
    for p in paths:
        arr = np.lib.format.open_memmap(p, mode="w+", dtype=np.float32, shape=(n, *dims))
        offsets.append(arr.offset)
        del arr  # a sparse file of the right size, written with pwrite below
    size = int(np.prod(dims)) * 4
    files = [open(p, "r+b") for p in paths]
    try:
        for i in range(n):
            x = np.ascontiguousarray(point(i), dtype=np.float32)
            if x.shape != (len(paths), *dims):
                raise ParameterError(f"training point {i} has shape {x.shape}, expected {(len(paths), *dims)}")
            for f, off, xc in zip(files, offsets, x):
                os.pwrite(f.fileno(), xc.data, off + i * size)
    finally:
        for f in files:
            f.close()
    for d in done:
        d.write_text(json.dumps([n, *dims]))
    return paths


def as_points(points: np.ndarray | Points) -> Points:
    """An array as :class:`PointArray`; a point set as itself.

    >>> as_points(np.zeros((2, 1, 1, 3, 3))).n
    2
    """
    return PointArray(points) if isinstance(points, np.ndarray) else points
