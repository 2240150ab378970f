"""Screening (sparsebtf.screen): the rank-r estimate, its device path, and what it does to an encode."""

import numpy as np
import pytest

from sparsebtf.backends import NumpyBackend, get_backend
from sparsebtf.backends.base import mixed_tensors
from sparsebtf.compress import Params, encode_store
from sparsebtf.ensemble import Ensemble, random_orthonormal
from sparsebtf.errors import ParameterError
from sparsebtf.screen import estimate, ranking, screened_selection, spatial_basis
from sparsebtf.spec import Job
from sparsebtf.store import ingest

DIMS = (4, 4, 9, 11)


@pytest.fixture(scope="module")
def ocl():
    be = get_backend("opencl")
    yield be
    be.close()


def low_rank_points(rng, b: int, rank: int) -> np.ndarray:
    """Points whose 16 texels are combinations of ``rank`` angular tables: the rank-r estimate is exact."""
    p, n3, n4 = DIMS[0] * DIMS[1], DIMS[2], DIMS[3]
    a = rng.standard_normal((b, p, rank))
    s = rng.standard_normal((b, rank, n3 * n4)) * np.array([4.0, 2.0, 1.0][:rank])[None, :, None]
    return np.matmul(a, s).reshape((b,) + DIMS).astype(np.float32)


def test_spatial_basis_is_the_leading_singular_subspace(rng):
    x = rng.standard_normal((3,) + DIMS).astype(np.float32)
    a, s = spatial_basis(x, 5)
    for b in range(3):
        m = x[b].reshape(16, -1).astype(np.float64)
        u, sv, _ = np.linalg.svd(m, full_matrices=False)
        proj = a[b].astype(np.float64) @ a[b].T.astype(np.float64)
        np.testing.assert_allclose(proj, u[:, :5] @ u[:, :5].T, atol=1e-4)
        np.testing.assert_allclose(np.linalg.norm(s[b]), np.sqrt((sv[:5] ** 2).sum()), rtol=1e-5)


@pytest.mark.parametrize("name", ["numpy", "opencl"])
def test_estimate_of_a_low_rank_point_is_the_exact_selection(rng, ocl, name):
    """Rank-3 points: the estimate is the projection itself, so it ranks the dictionaries as the
    exact counts and energies do, and screening down to one dictionary keeps Algorithm 2's choice."""
    be = ocl if name == "opencl" else NumpyBackend()
    ens = random_orthonormal(rng, 5, DIMS)
    x = low_rank_points(rng, 6, 3)
    full = NumpyBackend().select(NumpyBackend().project(x, ens), 25, 1e-4)
    est = estimate(be, x, ens, 25, 1e-4, rank=3)
    assert np.array_equal(est.counts, full.counts)
    np.testing.assert_allclose(est.tails, full.tails, rtol=1e-3)
    assert np.array_equal(ranking(est)[:, 0], full.encoded().dictionary)
    one = screened_selection(be, x, ens, 25, 1e-4, keep=1, rank=3).encoded()
    want = full.encoded()
    assert np.array_equal(one.dictionary, want.dictionary) and np.array_equal(one.locations, want.locations)
    np.testing.assert_allclose(one.values, want.values, rtol=1e-4, atol=1e-5)
    assert np.all(one.all_counts[np.arange(6), one.dictionary] == want.counts)
    assert (one.all_counts > 25).sum(axis=1).tolist() == [4] * 6  # the four screened out are marked


def test_device_estimate_matches_numpy(rng, ocl):
    """``select_mixed`` on the device (tensors mixed where the selection reads them) against
    numpy's mixed tensors, including a spatial grid and a view axis that are not multiples of
    anything, and a case where four loud light rows hold every candidate: the compaction then
    takes the quiet rows' energy from the quadratic form a^T G a without mixing them (2 % of the
    tail; zeroing it fails every tensor here), which must agree with numpy's sum over the mixed
    values."""
    for dims, r, loud in (((10, 10, 13, 17), 6, 1.0), ((3, 5, 19, 37), 4, 1.0), ((5, 4, 12, 60), 5, 10.0)):
        ens = random_orthonormal(rng, 3, (1, r, *dims[2:]))
        if loud > 1:
            ens = Ensemble((*ens.factors[:2], np.repeat(np.eye(dims[2])[None], 3, axis=0), ens.factors[3]))
        s = rng.standard_normal((2, 1, r, *dims[2:])).astype(np.float32)
        s[:, :, :, :4] *= loud  # U3 is the identity: light rows 0-3 of every projection are loud
        mix = rng.standard_normal((2, 3, dims[0] * dims[1], r))
        if loud > 1:  # orthonormal columns (as the screening's mixes have) times a non-diagonal r x r
            mix = np.linalg.qr(mix)[0] @ (np.eye(r) + 0.3 * np.triu(rng.standard_normal((r, r)), 1))
        mix = mix.astype(np.float32)
        a = ocl.select_mixed(s, ens, mix, dims[:2], 40, 1e-3)
        ref = NumpyBackend().select(mixed_tensors(NumpyBackend().project(s, ens), mix, dims[:2]), 40, 1e-3)
        assert np.array_equal(a.counts, ref.counts) and np.array_equal(a.locations, ref.locations)
        np.testing.assert_allclose(a.tails, ref.tails, rtol=1e-4)


def test_screened_encode_on_a_material(tmp_path, rng, tiny_source):
    """A whole (tiny) encode with screening: every patch keeps Algorithm 2's dictionary here, both
    allocations, and the stored coefficients are then those of the exact encode."""
    st = ingest(tiny_source, tmp_path / "st", 4)
    ens = {c: random_orthonormal(rng, 4, (4, 4, st.meta.n_light, st.meta.n_view)) for c in "YUV"}
    be = get_backend("numpy")
    for allocate in ("patch", "global"):
        exact = encode_store(st, ens, Params((20, 6, 6), allocate=allocate), be)
        screened = encode_store(st, ens, Params((20, 6, 6), allocate=allocate, screen=2), be)
        for c in "YUV":
            got, want = screened.channels[c], exact.channels[c]
            assert np.array_equal(got.dictionary, want.dictionary)
            assert np.array_equal(got.counts, want.counts) and np.array_equal(got.locations, want.locations)
    st.close()


def test_screen_is_validated_like_every_option():
    job = Job.from_json({"kind": "compress", "inputs": ["m.btf"], "output": "m.sbtf", "screen": 2})
    assert job.params().screen == 2
    with pytest.raises(ParameterError, match="screen = -1"):
        Job.from_json({"kind": "compress", "inputs": ["m.btf"], "output": "m.sbtf", "screen": -1})
