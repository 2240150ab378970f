import numpy as np
import pytest

from sparsebtf.backends import NumpyBackend, get_backend


@pytest.fixture(scope="session")
def opencl():
    return get_backend("opencl")


@pytest.fixture(params=["numpy", "opencl"])
def backend(request, opencl):
    return NumpyBackend() if request.param == "numpy" else opencl


def project64(x: np.ndarray, ens, k: int) -> np.ndarray:
    """float64 reference projection of one data point on dictionary k."""
    u = [f[k].astype(np.float64) for f in ens.factors]
    return np.einsum("ijlv,ia,jb,lc,vd->abcd", x.astype(np.float64), *u)
