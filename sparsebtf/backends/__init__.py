"""Backend choice and dispatch: explicit argument, then ``SPARSEBTF_BACKEND``, then the default.

The default (``auto``) is OpenCL whenever a device exists (its encode is faster than numpy's,
see bench/encode.py), else numpy, with a warning saying why. Every backend is handed out inside
a :class:`Dispatch`, which owns the fallback: where the fast path declines an operation (a shape,
a device limit, device memory), the numpy reference runs it, with a
:class:`BackendFallbackWarning` and a count per operation (``fallbacks``), so no caller catches
"not supported" by hand.
"""

from __future__ import annotations

import os
import warnings
from collections import Counter
from collections.abc import Callable

import numpy as np

from ..ensemble import Ensemble
from ..errors import BackendUnavailableError, DeviceMemoryError, ParameterError
from .base import (
    Backend,
    Declined,
    Encoded,
    Finish,
    ImageRequest,
    Mixes,
    PatchCoefficients,
    Selection,
    choose_dictionary,
    finished,
)
from .numpy_backend import NumpyBackend

__all__ = [
    "Backend",
    "BackendFallbackWarning",
    "Declined",
    "Dispatch",
    "Encoded",
    "Finish",
    "ImageRequest",
    "Mixes",
    "NAMES",
    "OPERATIONS",
    "PatchCoefficients",
    "Selection",
    "choose_dictionary",
    "dispatch",
    "finished",
    "get_backend",
    "NumpyBackend",
]
NAMES = ("numpy", "opencl", "auto")
#: The contract's operations (:class:`.base.Backend`): what a fallback is counted by.
OPERATIONS = ("project", "select", "select_mixed", "candidates", "train_sums", "encode", "reconstruct", "images")


class BackendFallbackWarning(RuntimeWarning):
    """A fast backend declined an operation and the numpy reference ran it."""


class Dispatch:
    """A backend that runs each operation on ``fast`` and falls back to ``reference`` (numpy) where
    ``fast`` declines it, visibly: one warning per operation and reason, and ``fallbacks`` counts
    them per operation.

    >>> be = Dispatch(NumpyBackend())
    >>> be.name, dict(be.fallbacks)
    ('numpy', {})
    """

    def __init__(self, fast: Backend, reference: Backend | None = None):
        self.fast = fast
        self.reference = reference or (fast if isinstance(fast, NumpyBackend) else NumpyBackend())
        self.name: str = fast.name
        self.fallbacks: Counter[str] = Counter()
        self._warned: set[tuple[str, str]] = set()

    def _call(self, op: str, *args):
        try:
            return getattr(self.fast, op)(*args)
        except (Declined, DeviceMemoryError) as err:
            self.fallbacks[op] += 1
            if (op, str(err)) not in self._warned:
                self._warned.add((op, str(err)))
                warnings.warn(
                    f"{self.name} backend declined {op} ({err}); numpy ran it", BackendFallbackWarning, stacklevel=3
                )
            return getattr(self.reference, op)(*args)

    def project(self, x: np.ndarray, ens: Ensemble) -> np.ndarray:
        return self._call("project", x, ens)

    def select(self, s: np.ndarray, tau: int, eps: float) -> Selection:
        return self._call("select", s, tau, eps)

    def select_mixed(
        self, s: np.ndarray, ens: Ensemble, mix: np.ndarray, spatial: tuple[int, int], tau: int, eps: float
    ) -> Selection:
        return self._call("select_mixed", s, ens, mix, spatial, tau, eps)

    def candidates(self, x: np.ndarray, ens: Ensemble, cap: int) -> Selection:
        return self._call("candidates", x, ens, cap)

    def train_sums(
        self, x: np.ndarray, ens: Ensemble, tau: int, weights: Callable[[np.ndarray], np.ndarray]
    ) -> tuple[np.ndarray, list[list[np.ndarray]]]:
        return self._call("train_sums", x, ens, tau, weights)

    def encode(self, x: np.ndarray, ens: Ensemble, tau: int, eps: float) -> Encoded:
        return self._call("encode", x, ens, tau, eps)

    def reconstruct(
        self, dictionary: np.ndarray, counts: np.ndarray, locations: np.ndarray, values: np.ndarray, ens: Ensemble
    ) -> np.ndarray:
        return self._call("reconstruct", dictionary, counts, locations, values, ens)

    def images(self, req: ImageRequest) -> np.ndarray:
        return self._call("images", req)

    def close(self) -> None:
        close = getattr(self.fast, "close", None)
        if close is not None:
            close()

    def __getattr__(self, attr: str):
        """Anything else (``device``, ``last_timings``) is the fast backend's."""
        return getattr(self.__dict__["fast"] if "fast" in self.__dict__ else None, attr)


def dispatch(backend: Backend | None) -> Dispatch:
    """``backend`` inside a :class:`Dispatch` (unchanged if it is one; numpy for None).

    >>> dispatch(None).name
    'numpy'
    """
    if isinstance(backend, Dispatch):
        return backend
    return Dispatch(backend if backend is not None else NumpyBackend())


def get_backend(name: str | None = None) -> Dispatch:
    """The named backend (``numpy``, ``opencl``, ``auto``); with no name, ``SPARSEBTF_BACKEND`` or
    the best one available. OpenCL settings are read here, once (:class:`.opencl.OpenCLConfig`).

    >>> get_backend("numpy").name
    'numpy'
    """
    name = name or os.environ.get("SPARSEBTF_BACKEND") or "auto"
    if name == "numpy":
        return Dispatch(NumpyBackend())
    if name in ("opencl", "auto"):
        try:
            from .opencl import OpenCLBackend

            return Dispatch(OpenCLBackend())
        except (ImportError, BackendUnavailableError) as err:  # no pyopencl, ICD loader or device
            if name == "opencl":
                if isinstance(err, BackendUnavailableError):
                    raise
                raise BackendUnavailableError(f"OpenCL backend unavailable: {err}") from err
            warnings.warn(f"OpenCL unavailable ({err}); using the numpy backend", RuntimeWarning, stacklevel=2)
            return Dispatch(NumpyBackend())
    raise ParameterError(f"backend = {name!r}: must be one of {', '.join(NAMES)}")
