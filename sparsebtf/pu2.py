"""The PU2 perceptually uniform encoding of luminance (Aydin, Mantiuk and Seidel 2008, with
HDR-VDP-2's joint rod-cone sensitivity), behind the PU2-PSNR metric."""

from __future__ import annotations

import numpy as np

# PU2 (Aydin et al. 2008 with HDR-VDP-2's CSF): S(La) = p0 ((p1 / La)^p2 + 1)^-p3 is the
# sensitivity at adapting luminance La; one JND at L is L / S, so P(log10 L) = integral of
# S ln(10) d(log10 L), tabulated on 4096 points of log10 L in [-5, 10] (trapezoids).
_PU2_CSF = (30.162, 4.0627, 1.6596, 0.2712)
_PU2_LOG_L = np.linspace(-5.0, 10.0, 4096)
_PU2_DJND = _PU2_CSF[0] * ((_PU2_CSF[1] / 10.0**_PU2_LOG_L) ** _PU2_CSF[2] + 1.0) ** -_PU2_CSF[3] * np.log(10.0)
_PU2_JND = np.concatenate([[0.0], np.cumsum(0.5 * (_PU2_DJND[1:] + _PU2_DJND[:-1]) * np.diff(_PU2_LOG_L))])
_PU2_LO, _PU2_HI = (float(np.interp(np.log10(v), _PU2_LOG_L, _PU2_JND)) for v in (0.8, 80.0))
#: The table's slope per grid step: the grid is uniform in log10 L, so interpolation is an index
#: computation and a gather, not np.interp's binary search (4x faster, the same values).
_PU2_STEP = float(_PU2_LOG_L[1] - _PU2_LOG_L[0])
_PU2_SLOPE = np.append(np.diff(_PU2_JND), 0.0)
PU_PEAK = 255.0
#: Display white in cd/m^2: PU2-PSNR shows the material's white luminance at this level.
PU2_WHITE = 100.0


def pu2_encode(lum_cdm2: np.ndarray) -> np.ndarray:
    """Absolute luminance (cd/m^2) -> PU2 code values (0.8 -> 0, 80 -> 255, monotone).

    >>> pu2_encode(np.array([0.8, 80.0])).round(1)
    array([  0., 255.])
    """
    x = np.log10(np.clip(np.asarray(lum_cdm2, dtype=np.float64), 1e-5, 1e10))
    x = np.clip((x - _PU2_LOG_L[0]) / _PU2_STEP, 0, len(_PU2_JND) - 1)
    whole = np.floor(x)
    i = whole.astype(np.intp)
    jnd = _PU2_JND[i] + (x - whole) * _PU2_SLOPE[i]
    return 255.0 * (jnd - _PU2_LO) / (_PU2_HI - _PU2_LO)
