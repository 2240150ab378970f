"""Backend choice: explicit argument, then ``SPARSEBTF_BACKEND``, then the default.

The default (``auto``) is numpy for now: the OpenCL projection is correct but, on PoCL's CPU
device, still slower than numpy's BLAS (see bench/encode.py), so making it the default would
slow every user down. ``opencl`` selects it explicitly.
"""
from __future__ import annotations

import os

from ..errors import BackendUnavailableError, ParameterError
from .base import Backend, Declined, Encoded, choose_dictionary
from .numpy_backend import NumpyBackend

__all__ = ["Backend", "Declined", "Encoded", "choose_dictionary", "get_backend", "NumpyBackend"]
NAMES = ("numpy", "opencl", "auto")


def get_backend(name: str | None = None) -> Backend:
    """The named backend; with no name, ``SPARSEBTF_BACKEND`` or the best one available."""
    name = name or os.environ.get("SPARSEBTF_BACKEND") or "auto"
    if name in ("numpy", "auto"):
        return NumpyBackend()
    if name == "opencl":
        try:
            from .opencl import OpenCLBackend
        except ImportError as err:  # pyopencl or its ICD loader missing
            raise BackendUnavailableError(f"OpenCL backend unavailable: {err}") from err
        return OpenCLBackend()
    raise ParameterError(f"unknown backend {name!r}; choose one of {', '.join(NAMES)}")
