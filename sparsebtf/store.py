"""The working store: a BTF converted once into patch-major float32 on disk.

Layout: a ``.npy`` array of shape (rows, cols, 3, P, P, L, V) - patch grid row, patch grid
column, RGB, the patch's texel row and column, light, view - with the texture padded to a
multiple of P by edge replication. One patch (the data point of Algorithm 2, all three colours) is
one contiguous run of bytes, so patch batches are read with a single ``pread`` and never through a
long-lived memory map: resident memory stays bounded by the batch, not by the BTF.
"""

from __future__ import annotations

import json
import mmap
import os
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np

from .btf import BTFMeta, Source, check_samples
from .errors import CorruptFileError
from .formats.npyfmt import npy_header

STORE_VERSION = 1
#: Upper bound on the bytes one ingest chunk holds in memory.
CHUNK_BYTES = 192 * 2**20


class BTFStore:
    """Patch-major float32 copy of a BTF; see the module docstring for the layout.

    >>> st = BTFStore(ingest(tiny, tmp / "st", 3).path)
    >>> st.complete, st.shape, st.angular_image(0, 1).shape
    (True, (2, 2, 3, 3, 3, 4, 4), (6, 6, 3))
    """

    def __init__(self, path: str | Path):
        self.path = Path(path)
        try:
            info = json.loads((self.path / "meta.json").read_text())
        except (OSError, ValueError) as err:
            raise CorruptFileError(f"{self.path}: not a sparsebtf store ({err})") from err
        self.meta = BTFMeta.from_dict(info["meta"])
        self.name = str(self.path)
        self.patch = int(info["patch"])
        self.rows, self.cols = int(info["rows"]), int(info["cols"])
        self.complete = bool(info.get("complete", False))
        data = self.path / "data.npy"
        shape, _, dtype, self._offset = npy_header(data)
        if tuple(shape) != self.shape or np.dtype(dtype) != np.float32:
            raise CorruptFileError(f"{data}: shape {shape} does not match meta.json {self.shape}")
        self._file = open(data, "rb")
        #: Run before each batch any pass over the store reads (the pipeline's cancel check), so
        #: every stage that streams the BTF - statistics, PCA, the report - stops within a batch.
        self.before_batch: Callable[[], None] | None = None

    # -- layout ---------------------------------------------------------------------------------
    @property
    def shape(self) -> tuple[int, ...]:
        P = self.patch
        return (self.rows, self.cols, 3, P, P, self.meta.n_light, self.meta.n_view)

    @property
    def n_patches(self) -> int:
        return self.rows * self.cols

    @property
    def patch_values(self) -> int:
        """Scalars in one patch per colour channel (the data point's element count)."""
        return self.patch * self.patch * self.meta.n_light * self.meta.n_view

    # -- creation -------------------------------------------------------------------------------
    @classmethod
    def create(cls, path: str | Path, meta: BTFMeta, patch: int = 10) -> BTFStore:
        path = Path(path)
        path.mkdir(parents=True, exist_ok=True)
        rows, cols = -(-meta.height // patch), -(-meta.width // patch)
        shape = (rows, cols, 3, patch, patch, meta.n_light, meta.n_view)
        arr = np.lib.format.open_memmap(path / "data.npy", mode="w+", dtype=np.float32, shape=shape)
        del arr  # a sparse file of the right size; data is written with pwrite below
        info = {
            "version": STORE_VERSION,
            "patch": patch,
            "rows": rows,
            "cols": cols,
            "meta": meta.to_dict(),
            "complete": False,
        }
        (path / "meta.json").write_text(json.dumps(info))
        return cls(path)

    def _mark_complete(self) -> None:
        info = json.loads((self.path / "meta.json").read_text())
        info["complete"] = True
        tmp = self.path / "meta.json.tmp"
        tmp.write_text(json.dumps(info))
        os.replace(tmp, self.path / "meta.json")
        self.complete = True

    def write_patches(self, first: int, block: np.ndarray) -> None:
        """Write consecutive patches (n, 3, P, P, L, V) starting at flat patch index ``first``."""
        block = np.ascontiguousarray(block, dtype=np.float32)
        nbytes = self.patch_values * 3 * 4
        with open(self.path / "data.npy", "r+b") as f:
            os.pwrite(f.fileno(), block.data, self._offset + first * nbytes)

    # -- reading --------------------------------------------------------------------------------
    def read_patches(self, first: int, count: int) -> np.ndarray:
        """Patches ``first .. first+count-1`` (flat row-major patch index): (n, 3, P, P, L, V)."""
        n = self.patch_values * 3
        buf = np.empty(count * n, dtype=np.float32)
        got = os.preadv(self._file.fileno(), [memoryview(buf).cast("B")], self._offset + first * n * 4)
        if got != buf.nbytes:
            raise CorruptFileError(f"{self.path}: store truncated at patch {first}")
        return buf.reshape((count,) + self.shape[2:])

    def iter_batches(self, batch: int) -> Iterator[tuple[int, np.ndarray]]:
        for first in range(0, self.n_patches, batch):
            if self.before_batch is not None:
                self.before_batch()
            yield first, self.read_patches(first, min(batch, self.n_patches - first))

    def read_texels(self, y0: int, y1: int, x0: int, x1: int) -> np.ndarray:
        P = self.patch
        out = np.empty((y1 - y0, x1 - x0, self.meta.n_light, self.meta.n_view, 3), np.float32)
        for py in range(y0 // P, -(-y1 // P)):
            px0, px1 = x0 // P, -(-x1 // P)
            blk = self.read_patches(py * self.cols + px0, px1 - px0)  # (n, 3, P, P, L, V)
            rows = blk.transpose(2, 0, 3, 4, 5, 1).reshape(P, (px1 - px0) * P, *blk.shape[4:], 3)
            ya, yb = max(y0, py * P), min(y1, py * P + P)
            out[ya - y0 : yb - y0] = rows[ya - py * P : yb - py * P, x0 - px0 * P : x1 - px0 * P]
        return out

    def angular_image(self, light: int, view: int) -> np.ndarray:
        """One (light, view) image, gathered through maps of at most :data:`CHUNK_BYTES` of
        patches at a time, each closed before the next. One map of the whole file (as before)
        let the kernel's fault-around keep tens of kB resident per value read, each on its own
        page: a 400 x 400 x 151 x 151 store (44 GB) held 22 GB resident for one image. The maps
        are read at random: the kernel's read-around (128 kB per page fault, where the values
        an image needs lie 91 kB apart at 151 x 151) read the whole file from disk for one image,
        and evicted everything else from the page cache."""
        *grid, n3, n4 = self.shape
        per = 12 * self.patch_values  # bytes per patch
        group, total = max(1, CHUNK_BYTES // per), grid[0] * grid[1]
        img = np.empty((total, *grid[2:]), np.float32)
        for first in range(0, total, group):
            count = min(group, total - first)
            start = self._offset + first * per
            base = start - start % mmap.ALLOCATIONGRANULARITY
            with mmap.mmap(self._file.fileno(), start + count * per - base, access=mmap.ACCESS_READ, offset=base) as mm:
                if hasattr(mmap, "MADV_RANDOM"):  # no read-around: one page from disk per value, not 128 kB
                    mm.madvise(mmap.MADV_RANDOM)
                arr = np.ndarray((count, *grid[2:], n3, n4), np.float32, buffer=mm, offset=start - base)
                img[first : first + count] = arr[..., light, view]
                del arr  # a map closes only without views of it
        img = img.reshape(grid)  # (rows, cols, 3, P, P)
        P = self.patch
        img = img.transpose(0, 3, 1, 4, 2).reshape(self.rows * P, self.cols * P, 3)
        return img[: self.meta.height, : self.meta.width]

    def close(self) -> None:
        self._file.close()

    def __enter__(self) -> BTFStore:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def ingest(
    source: Source, path: str | Path, patch: int = 10, progress: Callable[[int, int], None] | None = None
) -> BTFStore:
    """Convert ``source`` into a store at ``path``, chunk by chunk, validating every sample.

    Memory is bounded by :data:`CHUNK_BYTES` (a group of patches of one patch row), whatever the
    size of the BTF.

    >>> st = ingest(tiny, tmp / "st", patch=3)
    >>> st.n_patches, st.read_patches(0, 1).shape
    (4, (1, 3, 3, 3, 4, 4))
    """
    meta = source.meta
    store = BTFStore.create(path, meta, patch)
    P = patch
    per_patch = 3 * store.patch_values * 4
    group = max(1, min(store.cols, CHUNK_BYTES // (2 * per_patch)))
    done = 0
    for py in range(store.rows):
        for px0 in range(0, store.cols, group):
            px1 = min(store.cols, px0 + group)
            y0, x0 = py * P, px0 * P
            y1, x1 = min(meta.height, y0 + P), min(meta.width, px1 * P)
            block = np.asarray(source.read_texels(y0, y1, x0, x1), dtype=np.float32)
            check_samples(block, source.name, y0, x0)
            pad_y, pad_x = P - (y1 - y0), (px1 - px0) * P - (x1 - x0)
            if pad_y or pad_x:
                block = np.pad(block, ((0, pad_y), (0, pad_x), (0, 0), (0, 0), (0, 0)), mode="edge")
            # (P, n*P, L, V, 3) -> (n, 3, P, P, L, V)
            block = block.reshape(P, px1 - px0, P, meta.n_light, meta.n_view, 3).transpose(1, 5, 0, 2, 3, 4)
            store.write_patches(py * store.cols + px0, block)
            done += px1 - px0
            if progress:
                progress(done, store.n_patches)
    store._mark_complete()
    return store
