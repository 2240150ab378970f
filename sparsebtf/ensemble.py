"""Dictionary ensembles: K orthonormal 4-D dictionaries per colour channel.

A dictionary is four orthonormal factor matrices U1, U2 (the patch's two spatial axes), U3
(light) and U4 (view); columns are atoms. An :class:`Ensemble` holds one channel's K
dictionaries as four arrays of shape (K, n_j, n_j). The project format (``.sbens``) is a NumPy
``.npz`` with ``format = "sparsebtf-ensemble"``, ``version``, ``channels`` and, per channel C and
mode j, the float32 (or, exported, float16) array ``C/U{j}`` of shape (K, n_j, n_j).
"""

from __future__ import annotations

import json
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .errors import CorruptFileError, FormatError

FORMAT = "sparsebtf-ensemble"
VERSION = 1


@dataclass
class Ensemble:
    """One channel's K dictionaries: ``factors[j][k]`` is mode j+1's matrix of dictionary k.

    >>> e = random_orthonormal(np.random.default_rng(0), 3, (3, 3, 4, 4))
    >>> e.k, e.dims, e.select([0, 2]).k, e.rounded_float16().orthonormality_error() < 1e-2
    (3, (3, 3, 4, 4), 2, True)
    """

    factors: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]

    def __post_init__(self) -> None:
        fs = tuple(np.ascontiguousarray(f, dtype=np.float32) for f in self.factors)
        if len(fs) != 4 or any(f.ndim != 3 or f.shape[1] != f.shape[2] for f in fs):
            raise FormatError(f"an ensemble needs four (K, n, n) factor arrays, got {[f.shape for f in fs]}")
        if len({f.shape[0] for f in fs}) != 1:
            raise FormatError(f"factor arrays disagree on K: {[f.shape[0] for f in fs]}")
        self.factors = fs  # type: ignore[assignment]

    @property
    def k(self) -> int:
        return int(self.factors[0].shape[0])

    @property
    def dims(self) -> tuple[int, int, int, int]:
        return tuple(int(f.shape[1]) for f in self.factors)  # type: ignore[return-value]

    def rounded_float16(self) -> Ensemble:
        """The ensemble as the archive stores it (float16), back in float32 for computation."""
        return Ensemble(tuple(f.astype(np.float16).astype(np.float32) for f in self.factors))  # type: ignore[arg-type]

    def analysis(self) -> Ensemble:
        """Matrices A with A^T = U^-1, so projecting with A inverts decoding with U exactly.

        For orthonormal U this is U itself; for the float16-rounded dictionaries an archive stores
        (orthonormal only to ~5e-4) it removes that drift from the encode/decode round trip.
        """
        return Ensemble(tuple(np.linalg.inv(f.astype(np.float64)).transpose(0, 2, 1) for f in self.factors))  # type: ignore[arg-type]

    def orthonormality_error(self) -> float:
        """max |U^T U - I| over all factors, in float64."""
        worst = 0.0
        for f in self.factors:
            f64 = f.astype(np.float64)
            g = np.einsum("kia,kib->kab", f64, f64) - np.eye(f.shape[1])
            worst = max(worst, float(np.abs(g).max()))
        return worst

    def select(self, keep: list[int]) -> Ensemble:
        return Ensemble(tuple(f[keep] for f in self.factors))  # type: ignore[arg-type]


def random_orthonormal(rng: np.random.Generator, k: int, dims: tuple[int, ...]) -> Ensemble:
    """K dictionaries of Haar-random orthonormal matrices (QR of Gaussians, sign-fixed).

    >>> e = random_orthonormal(np.random.default_rng(0), 2, (3, 3, 4, 4))
    >>> e.k, e.dims, e.orthonormality_error() < 1e-6
    (2, (3, 3, 4, 4), True)
    """
    mats = []
    for n in dims:
        g = rng.standard_normal((k, n, n))
        q, r = np.linalg.qr(g)
        q *= np.sign(np.diagonal(r, axis1=1, axis2=2))[:, None, :]
        mats.append(q)
    return Ensemble(tuple(mats))  # type: ignore[arg-type]


def save_ensembles(path, ensembles: dict[str, Ensemble], dtype: str = "float32", settings: dict | None = None):
    """Write ``ensembles`` to a path or a binary file object; ``dtype="float16"`` exports them at
    half size (what an archive stores; loading gives them back as float32). ``settings``: the
    encoding settings the dictionaries were trained for (normalise, domain), which a compress job
    with ``auto`` settings then uses (:func:`ensemble_settings`).

    >>> ens = {c: random_orthonormal(np.random.default_rng(0), 2, (3, 3, 4, 4)) for c in "YUV"}
    >>> _ = save_ensembles(tmp / "e.sbens", ens)
    >>> load_ensembles(tmp / "e.sbens")["U"].dims
    (3, 3, 4, 4)
    """
    arrays: dict[str, np.ndarray] = {
        "format": np.array(FORMAT),
        "version": np.array(VERSION),
        "channels": np.array(list(ensembles)),
    }
    for c, e in ensembles.items():
        for j, f in enumerate(e.factors):
            arrays[f"{c}/U{j + 1}"] = f.astype(dtype)
    if settings is not None:
        arrays["settings"] = np.array(json.dumps(settings, sort_keys=True))
    if hasattr(path, "write"):
        np.savez(path, **arrays)
        return path
    with open(path, "wb") as fh:
        np.savez(fh, **arrays)
    return Path(path)


def is_ensemble(path: str | Path) -> bool:
    """Whether ``path`` is a zip that holds an ensemble's ``format`` entry, as every ``.sbens``
    does: ``info`` tells ensembles from archives by it (a zip of EXR images is not one).

    >>> ens = {c: random_orthonormal(np.random.default_rng(0), 2, (3, 3, 4, 4)) for c in "YUV"}
    >>> with zipfile.ZipFile(tmp / "images.zip", "w") as z:
    ...     z.writestr("l000_v000.exr", b"")
    >>> is_ensemble(save_ensembles(tmp / "z.sbens", ens)), is_ensemble(tmp / "images.zip")
    (True, False)
    """
    try:
        with zipfile.ZipFile(path) as z:
            return "format.npy" in z.namelist()
    except (OSError, zipfile.BadZipFile):
        return False


def load_ensembles(path: str | Path) -> dict[str, Ensemble]:
    """The ensembles of an ``.sbens`` file, per channel, as float32; a file that is not one is a
    clear error.

    >>> (tmp / "bad.sbens").write_bytes(b"not an ensemble")
    15
    >>> load_ensembles(tmp / "bad.sbens")
    Traceback (most recent call last):
    ...
    sparsebtf.errors.FormatError: ...bad.sbens: not a sparsebtf ensemble file (an .sbens is a .npz archive)
    """
    path = Path(path)
    with open(path, "rb") as f:
        if f.read(4) != b"PK\x03\x04":
            raise FormatError(f"{path}: not a sparsebtf ensemble file (an .sbens is a .npz archive)")
    try:
        with np.load(path, allow_pickle=False) as z:
            if str(z["format"]) != FORMAT:
                raise FormatError(f"{path}: not a sparsebtf ensemble file")
            if int(z["version"]) > VERSION:
                raise FormatError(f"{path}: ensemble format version {int(z['version'])} is newer than this sparsebtf")
            return {str(c): Ensemble(tuple(z[f"{c}/U{j}"] for j in range(1, 5))) for c in z["channels"]}
    except (OSError, KeyError, ValueError) as err:
        if isinstance(err, FormatError):
            raise
        raise CorruptFileError(f"{path}: unreadable ensemble file ({err})") from err


def ensemble_settings(path: str | Path) -> dict | None:
    """The settings an ``.sbens`` was trained for, or None (files from before, imported ones).

    >>> ens = {c: random_orthonormal(np.random.default_rng(0), 2, (3, 3, 4, 4)) for c in "YUV"}
    >>> _ = save_ensembles(tmp / "s.sbens", ens, settings={"normalise": "on", "domain": "log"})
    >>> ensemble_settings(tmp / "s.sbens"), ensemble_settings(save_ensembles(tmp / "n.sbens", ens))
    ({'domain': 'log', 'normalise': 'on'}, None)
    """
    load_ensembles(path)  # the same checks and messages
    with np.load(Path(path), allow_pickle=False) as z:
        return json.loads(str(z["settings"])) if "settings" in z.files else None


# -- the original implementation's released ensembles ---------------------------------------------
def import_reference_mat(path: str | Path) -> Ensemble:
    """``DictEnsOrth4D?.mat`` (MATLAB v7.3 / HDF5): ``DictDim{j}`` (K, n, n); U(:,:,k) = dataset[k].T.

    >>> (tmp / "x.mat").write_bytes(b"MATLAB 5.0")
    10
    >>> import_reference_mat(tmp / "x.mat")
    Traceback (most recent call last):
    ...
    sparsebtf.errors.FormatError: ...x.mat: not a SparseBTF dictionary .mat file (...)
    """
    import h5py

    try:
        with h5py.File(path, "r") as h:
            return Ensemble(
                tuple(np.transpose(np.asarray(h[f"DictDim{j}"], dtype=np.float64), (0, 2, 1)) for j in range(1, 5))
            )
    except (OSError, KeyError) as err:
        raise FormatError(f"{path}: not a SparseBTF dictionary .mat file ({err})") from err


def import_reference_bin(path: str | Path, k: int = 8, dims: tuple[int, ...] = (10, 10, 151, 151)) -> Ensemble:
    """``DictEnsOrth4D?.bin``: float16, mode-major (all K U1, then U2, U3, U4), each column-major.

    >>> e = random_orthonormal(np.random.default_rng(0), 2, (3, 3, 4, 4))
    >>> raw = b"".join(f.astype("<f2").transpose(0, 2, 1).tobytes() for f in e.factors)
    >>> _ = (tmp / "d.bin").write_bytes(raw)
    >>> float(np.abs(import_reference_bin(tmp / "d.bin", 2, (3, 3, 4, 4)).factors[0] - e.factors[0]).max()) < 1e-3
    True
    """
    raw = np.fromfile(path, dtype="<f2")
    need = k * sum(n * n for n in dims)
    if raw.size != need:
        raise CorruptFileError(f"{path}: {raw.size * 2} bytes, expected {need * 2} for K={k} and dims {dims}")
    mats, off = [], 0
    for n in dims:
        block = raw[off : off + k * n * n].reshape(k, n, n)  # C-order of a column-major matrix = U^T
        mats.append(np.transpose(block, (0, 2, 1)).astype(np.float32))
        off += k * n * n
    return Ensemble(tuple(mats))  # type: ignore[arg-type]
