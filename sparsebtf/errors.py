"""Exception hierarchy: one root, specific subclasses that also inherit the matching built-in.

The CLI and the service translate these once, at their edge; everything else just raises.
"""
from __future__ import annotations


class SparseBTFError(Exception):
    """Root of every error this library raises on purpose."""


class FormatError(SparseBTFError, ValueError):
    """A file is not in the format it claims, or no reader knows it."""


class CorruptFileError(FormatError):
    """A file has the right format but its content is truncated or inconsistent."""


class InvalidDataError(SparseBTFError, ValueError):
    """Samples that the method cannot take (NaN, Inf, negative radiance, wrong shape)."""


class ParameterError(SparseBTFError, ValueError):
    """A parameter outside what the method or the data allows (tau, eps, preset, direction)."""


class BackendUnavailableError(SparseBTFError, ImportError):
    """A requested compute backend cannot run here (no OpenCL platform, no device)."""


class DeviceMemoryError(SparseBTFError, MemoryError):
    """A batch does not fit the compute device's memory."""
