"""The backend dispatch: selection on its own (so Algorithm 1 runs on the device), visible
fallback for every operation when the fast path declines, and device memory errors as ours."""

import warnings

import numpy as np
import pyopencl as cl
import pytest

from sparsebtf.backends import BackendFallbackWarning, Dispatch, NumpyBackend, get_backend
from sparsebtf.backends.opencl import OpenCLBackend, OpenCLConfig, device_errors
from sparsebtf.decode import Decoder
from sparsebtf.ensemble import random_orthonormal
from sparsebtf.errors import BackendUnavailableError, DeviceMemoryError
from sparsebtf.train import TrainConfig, train

DIMS = (4, 4, 11, 6)


@pytest.mark.parametrize("tau,eps", [(40, 0.0), (7, 1e-3), (1, 1e9)])
def test_select_matches_numpy_from_device_and_host(rng, tau, eps):
    """select() on the device copy project() left, and on a host array (uploaded), gives numpy's
    counts, locations and curves; values to float32 rounding, tails to summation order."""
    ens = random_orthonormal(rng, 3, DIMS)
    x = rng.standard_normal((5,) + DIMS).astype(np.float32)
    ocl, ref = get_backend("opencl"), NumpyBackend()
    s_ref = ref.project(x, ens)
    want = ref.select(s_ref, tau, eps)
    s_dev = ocl.project(x, ens)
    for got in (ocl.select(s_dev, tau, eps), ocl.select(np.array(s_ref), tau, eps)):
        assert np.array_equal(got.counts, want.counts)
        assert np.array_equal(got.locations, want.locations)
        np.testing.assert_allclose(got.values, want.values, rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(got.tails, want.tails, rtol=1e-4, atol=1e-9)
        np.testing.assert_allclose(got.curves, want.curves, rtol=1e-4, atol=1e-9)
        enc, enc_ref = got.encoded(), want.encoded()
        assert np.array_equal(enc.dictionary, enc_ref.dictionary) and np.array_equal(enc.locations, enc_ref.locations)
    assert ocl.fallbacks == {}
    ocl.close()


@pytest.mark.parametrize("init", ["random", "hosvd"])
def test_training_on_opencl_follows_numpy(rng, init):
    """Algorithm 1 with projection and selection on the device: the same memberships and, to
    float32 accuracy, the same dictionaries and objective as the numpy reference (no fallback)."""
    pts = rng.standard_normal((8,) + DIMS).astype(np.float32)
    cfg = TrainConfig(k=2, sparsity=40, max_outer=3, max_inner=2, seed=4, init=init)
    ocl = get_backend("opencl")
    a, b = train(pts, cfg, ocl), train(pts, cfg, NumpyBackend())
    assert ocl.fallbacks == {} and len(a.trace) == len(b.trace) == 6
    assert np.array_equal(a.memberships.argmax(1), b.memberships.argmax(1))
    for fa, fb in zip(a.ensemble.factors, b.ensemble.factors):
        np.testing.assert_allclose(fa, fb, atol=1e-5)
    np.testing.assert_allclose([r["objective"] for r in a.trace], [r["objective"] for r in b.trace], rtol=1e-5)
    ocl.close()


def test_every_operation_falls_back_visibly(rng, tmp_path):
    """An OpenCL backend whose allocation limit is tiny declines each operation; the dispatcher
    runs numpy instead, warns once per operation and reason, and counts each fallback."""
    fast = OpenCLBackend(config=OpenCLConfig(max_alloc=1024))
    be, ref = Dispatch(fast), NumpyBackend()
    ens = random_orthonormal(rng, 2, DIMS)
    x = rng.standard_normal((3,) + DIMS).astype(np.float32)
    with pytest.warns(BackendFallbackWarning, match="declined project"):
        s = be.project(x, ens)
    np.testing.assert_array_equal(s, ref.project(x, ens))
    with pytest.warns(BackendFallbackWarning, match="declined select"):
        sel = be.select(np.array(s), 20, 0.0)
    assert np.array_equal(sel.locations, ref.select(s, 20, 0.0).locations)
    with pytest.warns(BackendFallbackWarning, match="declined encode"):
        enc = be.encode(x, ens, 20, 0.0)
    with pytest.warns(BackendFallbackWarning, match="declined reconstruct"):
        rec = be.reconstruct(enc.dictionary, enc.counts, enc.locations, enc.values, ens)
    np.testing.assert_array_equal(rec, ref.reconstruct(enc.dictionary, enc.counts, enc.locations, enc.values, ens))
    with warnings.catch_warnings(record=True) as seen:
        warnings.simplefilter("always")
        be.encode(x, ens, 20, 0.0)
        be.encode(x, ens, 20, 0.0)  # the same operation and reason: counted, not warned again
    assert seen == []
    assert dict(be.fallbacks) == {"project": 1, "select": 1, "encode": 3, "reconstruct": 1}
    fast.close()


@pytest.mark.parametrize(
    "size, patch, max_alloc, why",
    [((5, 6), 4, 64, "more than the device's largest buffer"), ((17, 18), 17, None, "packed indices")],
)
def test_decoder_angular_falls_back_visibly(tmp_path, rng, size, patch, max_alloc, why):
    """Images the decode kernels cannot take (larger than the device's largest buffer, or patches
    of more than 256 texels, beyond their packed cell index) decode in numpy, with a warning."""
    from sparsebtf.compress import Params, compress
    from sparsebtf.directions import ring_set
    from sparsebtf.store import ingest
    from sparsebtf.synth import SynthSource

    st = ingest(SynthSource("leather", size, ring_set("l", [0, 40], [1, 5]), seed=1), tmp_path / "st", patch)
    ens = {c: random_orthonormal(rng, 2, (patch, patch, 6, 6)) for c in "YUV"}
    arc, _ = compress(st, tmp_path / "a.sbtf", ens, Params.make(tau=(30, 6, 6)), NumpyBackend())
    be = Dispatch(OpenCLBackend(config=OpenCLConfig(max_alloc=max_alloc)))
    with pytest.warns(BackendFallbackWarning, match=f"declined images.*{why}"):
        img = Decoder(arc, be).angular_image(2, 3)
    np.testing.assert_array_equal(img, Decoder(arc).angular_image(2, 3))
    assert be.fallbacks["images"] == 1  # one request for all three channels
    st.close()


def test_device_memory_errors_become_ours():
    """pyopencl's allocation failures (CL_MEM_OBJECT_ALLOCATION_FAILURE, CL_OUT_OF_RESOURCES)
    become DeviceMemoryError, which the dispatcher treats as a decline; other errors pass."""

    def failing(code):
        @device_errors
        def op():
            raise cl.MemoryError(cl._cl._ErrorRecord(msg="alloc", code=code, routine="clEnqueueNDRangeKernel"))

        return op

    for code in (cl.status_code.MEM_OBJECT_ALLOCATION_FAILURE, cl.status_code.OUT_OF_RESOURCES):
        with pytest.raises(DeviceMemoryError, match="out of memory in clEnqueueNDRangeKernel") as info:
            failing(code)()
        assert isinstance(info.value, MemoryError) and isinstance(info.value.__cause__, cl.Error)

    @device_errors
    def logic():
        raise cl.LogicError(cl._cl._ErrorRecord(msg="bad", code=cl.status_code.INVALID_VALUE, routine="clX"))

    with pytest.raises(cl.LogicError):
        logic()


def test_opencl_settings_are_read_once_and_checked(monkeypatch):
    cfg = OpenCLConfig.from_env(
        {
            "SPARSEBTF_OPENCL_TILE": "4x32",
            "SPARSEBTF_OPENCL_MAX_ALLOC": "4096",
            "SPARSEBTF_OPENCL_OPTIONS": "-cl-mad-enable",
        }
    )
    be = OpenCLBackend(config=cfg)
    assert (be.tile_rows, be.tile_vecs, be.max_alloc, be.config.options) == (4, 2, 4096, ("-cl-mad-enable",))
    monkeypatch.setenv("SPARSEBTF_OPENCL_TILE", "9x9")  # read at construction, not later
    assert be.tile_rows == 4
    be.close()
    with pytest.raises(BackendUnavailableError, match="SPARSEBTF_OPENCL_PASS_POINTS='two': expected an integer"):
        OpenCLConfig.from_env({"SPARSEBTF_OPENCL_PASS_POINTS": "two"})
