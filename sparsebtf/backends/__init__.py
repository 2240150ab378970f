"""Backend choice: explicit argument, then ``SPARSEBTF_BACKEND``, then the default.

The default (``auto``) is OpenCL whenever a device exists (its encode is faster than numpy's,
see bench/encode.py), else numpy, with a warning saying why.
"""
from __future__ import annotations

import os
import warnings

from ..errors import BackendUnavailableError, ParameterError
from .base import Backend, Declined, Encoded, Mixes, PatchCoefficients, choose_dictionary
from .numpy_backend import NumpyBackend

__all__ = ["Backend", "Declined", "Encoded", "Mixes", "PatchCoefficients", "choose_dictionary", "get_backend", "NumpyBackend"]
NAMES = ("numpy", "opencl", "auto")


def get_backend(name: str | None = None) -> Backend:
    """The named backend; with no name, ``SPARSEBTF_BACKEND`` or the best one available."""
    name = name or os.environ.get("SPARSEBTF_BACKEND") or "auto"
    if name == "numpy":
        return NumpyBackend()
    if name in ("opencl", "auto"):
        try:
            from .opencl import OpenCLBackend

            return OpenCLBackend()
        except (ImportError, BackendUnavailableError) as err:  # no pyopencl, ICD loader or device
            if name == "opencl":
                if isinstance(err, BackendUnavailableError):
                    raise
                raise BackendUnavailableError(f"OpenCL backend unavailable: {err}") from err
            warnings.warn(f"OpenCL unavailable ({err}); using the numpy backend", RuntimeWarning, stacklevel=2)
            return NumpyBackend()
    raise ParameterError(f"unknown backend {name!r}; choose one of {', '.join(NAMES)}")
