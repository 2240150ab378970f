"""Backend choice: explicit argument, then ``SPARSEBTF_BACKEND``, then OpenCL if a device exists."""
from __future__ import annotations

import os
import warnings

from ..errors import BackendUnavailableError, ParameterError
from .base import Backend, Declined, Encoded, choose_dictionary
from .numpy_backend import NumpyBackend

__all__ = ["Backend", "Declined", "Encoded", "choose_dictionary", "get_backend", "NumpyBackend"]
NAMES = ("numpy", "opencl")


def get_backend(name: str | None = None) -> Backend:
    """The named backend; with no name, ``SPARSEBTF_BACKEND`` or the best one available."""
    name = name or os.environ.get("SPARSEBTF_BACKEND") or "auto"
    if name == "numpy":
        return NumpyBackend()
    if name in ("opencl", "auto"):
        try:
            from .opencl import OpenCLBackend
        except ImportError as err:  # pyopencl or its ICD loader missing
            if name == "opencl":
                raise BackendUnavailableError(f"OpenCL backend unavailable: {err}") from err
            warnings.warn(f"OpenCL unavailable ({err}); using numpy", RuntimeWarning, stacklevel=2)
            return NumpyBackend()
        try:
            return OpenCLBackend()
        except BackendUnavailableError:
            if name == "opencl":
                raise
            return NumpyBackend()
    raise ParameterError(f"unknown backend {name!r}; choose one of {', '.join(NAMES)}")
