"""RGB <-> YUV (BT.601 analog, as the original SparseBTF code) and its exact inverse."""

from __future__ import annotations

import numpy as np

#: Rows give Y, U, V from (R, G, B); the coefficients of the original implementation.
RGB_TO_YUV = np.array(
    [[0.299, 0.587, 0.114], [-0.14713, -0.28886, 0.436], [0.615, -0.51499, -0.10001]], dtype=np.float64
)
#: The exact matrix inverse (not the rounded textbook one), so RGB -> YUV -> RGB is the identity.
YUV_TO_RGB = np.linalg.inv(RGB_TO_YUV)

CHANNELS = ("Y", "U", "V")


def rgb_to_yuv(rgb: np.ndarray, axis: int = -1) -> np.ndarray:
    """Transform colour along ``axis`` (length 3) from RGB to YUV, in float64 unless float32 given.

    >>> rgb_to_yuv(np.array([1.0, 1.0, 1.0])).round(4)
    array([1., 0., 0.])
    """
    return _apply(RGB_TO_YUV, rgb, axis)


def yuv_to_rgb(yuv: np.ndarray, axis: int = -1) -> np.ndarray:
    """Inverse of :func:`rgb_to_yuv`.

    >>> yuv_to_rgb(rgb_to_yuv(np.array([0.2, 0.5, 0.9]))).round(6)
    array([0.2, 0.5, 0.9])
    """
    return _apply(YUV_TO_RGB, yuv, axis)


def _apply(matrix: np.ndarray, x: np.ndarray, axis: int) -> np.ndarray:
    x = np.asarray(x)
    if x.shape[axis] != 3:
        raise ValueError(f"colour axis {axis} has length {x.shape[axis]}, expected 3")
    dtype = x.dtype if x.dtype in (np.float32, np.float64) else np.float64
    moved = np.moveaxis(x, axis, -1).astype(dtype, copy=False)
    return np.moveaxis(moved @ matrix.T.astype(dtype), -1, axis)
