"""Exception hierarchy: one root, specific subclasses that also inherit the matching built-in.

The CLI and the service translate these once, at their edge; everything else just raises. Each
class carries ``title``: the human phrase a problem response (RFC 9457) shows for it.
"""

from __future__ import annotations


class SparseBTFError(Exception):
    """Root of every error this library raises on purpose."""

    title = "Request failed"


class FormatError(SparseBTFError, ValueError):
    """A file is not in the format it claims, or no reader knows it."""

    title = "Unreadable file"


class CorruptFileError(FormatError):
    """A file has the right format but its content is truncated or inconsistent."""

    title = "Corrupt file"


class InvalidDataError(SparseBTFError, ValueError):
    """Samples that the method cannot take (NaN, Inf, negative radiance, wrong shape)."""

    title = "Invalid data"


class ParameterError(SparseBTFError, ValueError):
    """A parameter outside what the method or the data allows (tau, eps, preset, direction)."""

    title = "Invalid parameter"


class BackendUnavailableError(SparseBTFError, ImportError):
    """A requested compute backend cannot run here (no OpenCL platform, no device)."""

    title = "Backend unavailable"


class ClusterError(SparseBTFError, ConnectionError):
    """The Dask scheduler cannot be reached, or was lost while a job ran on it."""

    title = "Cluster unavailable"


class DeviceMemoryError(SparseBTFError, MemoryError):
    """A batch does not fit the compute device's memory."""

    title = "Device out of memory"
