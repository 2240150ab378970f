"""The OpenCL backend on a real device (PoCL's CPU device in CI) against the numpy reference."""

import numpy as np
import pytest

from sparsebtf.backends import Mixes, NumpyBackend, get_backend
from sparsebtf.backends.base import Declined
from sparsebtf.backends.opencl import OpenCLBackend, OpenCLConfig, pick_device
from sparsebtf.ensemble import Ensemble, import_reference_bin, random_orthonormal
from sparsebtf.errors import BackendUnavailableError


@pytest.fixture(scope="module")
def ocl():
    be = get_backend("opencl")
    yield be
    be.close()


@pytest.mark.parametrize("dims,b,k", [((4, 4, 11, 6), 5, 3), ((3, 5, 7, 9), 2, 2), ((10, 10, 13, 17), 3, 4)])
def test_projection_matches_numpy(ocl, rng, dims, b, k):
    ens = random_orthonormal(rng, k, dims)
    x = rng.standard_normal((b,) + dims).astype(np.float32)
    a, r = ocl.project(x, ens), NumpyBackend().project(x, ens)
    assert np.abs(a - r).max() <= 1e-5 * np.abs(r).max()


@pytest.mark.parametrize("tile", ["6x16", "8x32", "5x32"])
def test_fused_mode_kernel_tiles_match_numpy(rng, tile):
    """``modes43`` for register tiles that do (8 x 32 at 16 light directions) and do not (6, 5)
    divide the light axis, one and two vectors wide; a tile wider than the padded view axis is
    declined, so the dispatcher runs numpy."""
    be = OpenCLBackend(config=OpenCLConfig(tile=tile))
    for dims in ((4, 4, 16, 6), (3, 5, 19, 37)):
        ens = random_orthonormal(rng, 3, dims)
        x = rng.standard_normal((2,) + dims).astype(np.float32)
        a, r = be.project(x, ens), NumpyBackend().project(x, ens)
        assert np.abs(a - r).max() <= 1e-5 * np.abs(r).max()
    be.close()
    wide = OpenCLBackend(config=OpenCLConfig(tile="4x48"))
    with pytest.raises(Declined, match="32 columns are not a multiple of the 48-column tile"):
        wide.project(x[:, :, :, :, :6], random_orthonormal(rng, 1, (3, 5, 19, 6)))
    wide.close()


def test_local_memory_gemm_variant_matches_numpy(rng):
    """The GPU-oriented local-memory GEMM (SPARSEBTF_OPENCL_GEMM=local) gives the same projection,
    encoding and reconstruction; run here on the CPU device, where it is correct but slow."""
    be = OpenCLBackend()
    be.gemm_variant = "local"
    dims = (3, 5, 19, 21)  # no dimension a multiple of the 16 x 16 tile
    ens = random_orthonormal(rng, 2, dims)
    x = rng.standard_normal((3,) + dims).astype(np.float32)
    a, r = be.project(x, ens), NumpyBackend().project(x, ens)
    assert np.abs(a - r).max() <= 1e-5 * np.abs(r).max()
    e1, e2 = be.encode(x, ens, 40, 1e-3), NumpyBackend().encode(x, ens, 40, 1e-3)
    assert np.array_equal(e1.all_counts, e2.all_counts) and np.array_equal(e1.locations, e2.locations)
    r1 = be.reconstruct(e1.dictionary, e1.counts, e1.locations, e1.values, ens)
    r2 = NumpyBackend().reconstruct(e2.dictionary, e2.counts, e2.locations, e2.values, ens)
    assert np.abs(r1 - r2).max() <= 1e-5 * max(1.0, np.abs(r2).max())
    be.close()


def test_encode_and_reconstruct_match_numpy(ocl, rng):
    ens = random_orthonormal(rng, 3, (4, 4, 11, 6))
    x = rng.standard_normal((6, 4, 4, 11, 6)).astype(np.float32)
    for tau, eps in [(50, 1e-3), (10, 0.0), (528, 0.0), (1, 1e9)]:
        e1, e2 = ocl.encode(x, ens, tau, eps), NumpyBackend().encode(x, ens, tau, eps)
        assert np.array_equal(e1.counts, e2.counts) and np.array_equal(e1.dictionary, e2.dictionary)
        assert np.array_equal(e1.locations, e2.locations)
        np.testing.assert_allclose(e1.values, e2.values, rtol=1e-4, atol=1e-6)
        r1 = ocl.reconstruct(e1.dictionary, e1.counts, e1.locations, e1.values, ens)
        r2 = NumpyBackend().reconstruct(e2.dictionary, e2.counts, e2.locations, e2.values, ens)
        assert np.abs(r1 - r2).max() <= 1e-5 * max(1.0, np.abs(r2).max())


def test_selection_estimate_miss_is_recut_exactly(rng):
    """Large coefficients only in the rows the estimate samples make it overestimate the count
    above its cut (fewer than tau candidates); the cut must be lowered from the same sample,
    scaled by what the compaction found, and a second compaction give numpy's result exactly
    (no full histograms)."""
    be = OpenCLBackend()
    dims = (4, 4, 11, 6)
    eye = Ensemble(tuple(np.eye(n, dtype=np.float32)[None] for n in dims))  # projection = identity
    x = rng.standard_normal((3,) + dims).astype(np.float32)
    x[:, 0, 0] *= 100.0  # device rows (light, texel 0): every 16th row holds all the large values
    be.sample_stride = 16
    e1, e2 = be.encode(x, eye, 200, 0.0), NumpyBackend().encode(x, eye, 200, 0.0)
    assert (be.selection_recuts, be.selection_fallbacks) == (1, 0)
    assert np.array_equal(e1.all_counts, e2.all_counts) and np.array_equal(e1.locations, e2.locations)
    np.testing.assert_allclose(e1.all_tails, e2.all_tails, rtol=1e-5)
    x = rng.standard_normal((3,) + dims).astype(np.float32)  # no structure: the estimate holds
    assert np.array_equal(be.encode(x, eye, 200, 0.0).locations, NumpyBackend().encode(x, eye, 200, 0.0).locations)
    assert (be.selection_recuts, be.selection_fallbacks) == (1, 0)
    be.close()


@pytest.mark.parametrize("scale", [3.0, 30.0])
def test_selection_underestimate_is_caught_by_a_second_compaction(rng, scale):
    """The sample (every 16th device row: texel 0 only) sees values ``scale`` times smaller than
    the other texels', so its cut lets through far more candidates than the room it sized (at 30,
    nearly all 25600 coefficients: more than 4 times the allowance of 4296, as real training
    patches do). The compaction counted them all, so a second one with that room must finish
    the job (no full histograms) and give numpy's result exactly."""
    be = OpenCLBackend()
    dims = (4, 4, 40, 40)
    x = rng.standard_normal((2,) + dims).astype(np.float32) * scale
    x[:, 0, 0] /= scale  # texel 0, the only one the sample reads
    be.sample_stride = 16
    _agree(be, x, _identity(dims), 100, 0.0)
    assert (be.selection_recompactions, be.selection_fallbacks) == (1, 0)
    be.close()


def test_selection_sample_sees_every_texel(rng):
    """The same data with the default stride: device rows are (light, texel), so a stride sharing
    a factor with the 16 texels (32 did: texel 0 only) sees one texel; the default is coprime with
    P, its estimate holds and one compaction does (numpy's result exactly)."""
    be = OpenCLBackend()
    dims = (4, 4, 40, 40)
    x = rng.standard_normal((2,) + dims).astype(np.float32) * 30.0
    x[:, 0, 0] /= 30.0
    _agree(be, x, _identity(dims), 100, 0.0)
    assert (be.selection_recompactions, be.selection_recuts, be.selection_fallbacks) == (0, 0, 0)
    be.close()


def _identity(dims, k=1):
    """K identity dictionaries: the projection is exact in both backends, so selection sees
    bit-identical coefficients."""
    return Ensemble(tuple(np.repeat(np.eye(n, dtype=np.float32)[None], k, axis=0) for n in dims))


def _agree(be, x, ens, tau, eps):
    e1, e2 = be.encode(x, ens, tau, eps), NumpyBackend().encode(x, ens, tau, eps)
    assert np.array_equal(e1.all_counts, e2.all_counts) and np.array_equal(e1.dictionary, e2.dictionary)
    assert np.array_equal(e1.locations, e2.locations) and np.array_equal(e1.values, e2.values)
    np.testing.assert_allclose(e1.all_tails, e2.all_tails, rtol=1e-9, atol=1e-300)
    np.testing.assert_allclose(e1.curve, e2.curve, rtol=1e-9, atol=1e-300)
    return e1


def test_selection_splits_dense_buckets_by_levels(rng):
    """Thousands of magnitudes in one top-level bucket (1.0 .. 1.0002, in exact ties of 64 steps)
    exceed the candidate allowance: levels 2 and 3 must split the bucket and the result must be
    numpy's exactly (order by magnitude, then lower index among the ties)."""
    be = OpenCLBackend()
    be.candidate_slack = 0  # allowance 2 tau: the dense bucket cannot be taken whole
    dims = (2, 3, 20, 40)
    x = (1.0 + rng.integers(0, 64, (2,) + dims) * 2.0**-20).astype(np.float32)
    x *= rng.choice(np.array([-1.0, 1.0], np.float32), x.shape)
    x[1, 0, 0, :2] = 5.0  # a few large ones in the second point
    before = list(be.selection_levels)
    e = _agree(be, x, _identity(dims, 2), 100, 0.0)
    assert be.selection_fallbacks == 1
    assert be.selection_levels[1] > before[1] and be.selection_levels[2] > before[2]
    assert (e.counts == 100).all()
    be.close()


@pytest.mark.parametrize("case", ["zeros", "sparse", "range", "denormal", "ties"])
def test_selection_on_extreme_coefficients(rng, case):
    """Stiff and extreme coefficient tensors, exact through the identity dictionaries: all zero,
    fewer non-zeros than tau, 60 orders of magnitude, denormals, one value everywhere."""
    be = OpenCLBackend()
    dims = (2, 2, 16, 24)
    x = rng.standard_normal((3,) + dims).astype(np.float32)
    if case == "zeros":
        x[:] = 0.0
    elif case == "sparse":
        x[:] = 0.0
        x.reshape(3, -1)[:, rng.choice(x[0].size, 40, replace=False)] = 1.5
    elif case == "range":
        x *= (10.0 ** rng.uniform(-30, 30, x.shape)).astype(np.float32)
    elif case == "denormal":
        x *= np.float32(1e-40)  # below float32's smallest normal (1.2e-38)
        x[0, 0, 0, 0, :3] = 1e-3
    else:
        x[:] = 0.25
    for tau, eps in ((100, 0.0), (100, 1e-6), (1536, 0.0)):
        e = _agree(be, x, _identity(dims, 2), tau, eps)
        if case == "zeros":
            assert (e.counts == 0).all()
        if case == "sparse" and eps == 0.0:
            assert (e.counts == 40).all()  # the zeros are never kept
    be.close()


@pytest.mark.parametrize("limit", ["memory", "pass_points"])
def test_batch_split_into_passes(rng, limit):
    """A batch larger than the memory budget (or than pass_points) runs as passes whose uploads
    alternate between two input slots while the previous pass computes: the same result."""
    be = OpenCLBackend()
    ens = random_orthonormal(rng, 2, (4, 4, 11, 6))
    x = rng.standard_normal((5, 4, 4, 11, 6)).astype(np.float32)
    if limit == "memory":
        be.memory_budget = 2 * (2 + 4) * 4 * 11 * (16 * 32 + be.pitch_pad)  # two points: (K + 4) tensors of floats
    else:
        be.pass_points = 2
    assert be.points_per_pass((4, 4, 11, 6), 2) == 2
    e1, e2 = be.encode(x, ens, 30, 1e-4), NumpyBackend().encode(x, ens, 30, 1e-4)
    assert be.last_timings["passes"] == 3 and be.last_timings["points"] == 5
    for f in ("dictionary", "counts", "locations", "all_counts"):
        assert np.array_equal(getattr(e1, f), getattr(e2, f)), f
    np.testing.assert_allclose(e1.values, e2.values, rtol=1e-4, atol=1e-6)
    assert e1.curve.shape == e2.curve.shape == (5, 31)
    be.close()


def test_full_size_data_point(ocl, rng):
    """One 10 x 10 x 151 x 151 data point on the released K = 8 dictionaries (random ones without ../shared)."""
    from pathlib import Path

    path = Path(__file__).resolve().parents[1].parent / "shared" / "reference-data" / "DictEnsOrth4DY.bin"
    ens = import_reference_bin(path) if path.exists() else random_orthonormal(rng, 8, (10, 10, 151, 151))
    x = rng.random((1, 10, 10, 151, 151), dtype=np.float32)
    e1, e2 = ocl.encode(x, ens, 885, 1e-5), NumpyBackend().encode(x, ens, 885, 1e-5)
    assert np.array_equal(e1.all_counts, e2.all_counts) and np.array_equal(e1.dictionary, e2.dictionary)
    assert np.array_equal(e1.locations, e2.locations)
    np.testing.assert_allclose(e1.values, e2.values, rtol=1e-4)


def test_device_selection_errors(monkeypatch):
    with pytest.raises(BackendUnavailableError, match="matches no device"):
        pick_device("no-such-device-name")
    monkeypatch.setenv("SPARSEBTF_OPENCL_GEMM", "fastest")
    with pytest.raises(BackendUnavailableError, match="SPARSEBTF_OPENCL_GEMM='fastest'"):
        OpenCLBackend()
    monkeypatch.delenv("SPARSEBTF_OPENCL_GEMM")
    assert isinstance(OpenCLBackend(pick_device("0:0")), OpenCLBackend)


@pytest.mark.parametrize("normalise", [False, True])
def test_angular_decode_matches_numpy(ocl, tmp_path, tiny_source, rng, normalise):
    """Sampled images, a crop and a batch of gaussian-interpolated directions decode on the device
    within 1e-5 of the numpy decode."""
    from sparsebtf.compress import Params, compress
    from sparsebtf.decode import Decoder
    from sparsebtf.store import ingest

    st = ingest(tiny_source, tmp_path / "st", 4)
    ens = {c: random_orthonormal(rng, 3, (4, 4, st.meta.n_light, st.meta.n_view)) for c in "YUV"}
    arc, _ = compress(st, tmp_path / "a.sbtf", ens, Params.make(tau=(30, 6, 6), normalise=normalise), NumpyBackend())
    ref, dev = Decoder(arc), Decoder(arc, backend=ocl)
    for li, vi, crop in [(0, 0, None), (5, 3, None), (10, 5, (2, 1, 5, 4))]:
        a, b = dev.angular_image(li, vi, crop), ref.angular_image(li, vi, crop)
        assert np.abs(a - b).max() <= 1e-5 * np.abs(b).max()
    dirs = np.array([[40.0, 20.0, 20.0, 100.0], [5.0, -170.0, 44.0, 179.0], [60.0, 0.0, 0.0, 0.0]])
    a, b = dev.interpolated_images(dirs, "gaussian"), ref.interpolated_images(dirs, "gaussian")
    assert a.shape == (3, 7, 9, 3) and np.abs(a - b).max() <= 1e-5 * np.abs(b).max()
    np.testing.assert_allclose(a[1], ref.interpolated_image(5.0, -170.0, 44.0, 179.0), rtol=1e-4, atol=1e-6)


@pytest.mark.parametrize("n_mix", [1, 2, 9, 17])
def test_angular_kernels_match_numpy_on_a_wider_block(ocl, tmp_path, small_light, small_view, rng, n_mix):
    """Both decode kernels (patches in the vector lanes for one or two mixes, mixes in the lanes for
    more), on 5 x 4 = 20 patches (two full lane groups and a partial one) and 9 or 17 mixes (a
    partial group of mixes), for the whole texture and an offset crop, clamped and not: within
    1e-5 of the numpy decode."""
    from sparsebtf.compress import Params, compress
    from sparsebtf.decode import Decoder
    from sparsebtf.store import ingest
    from sparsebtf.synth import SynthSource

    st = ingest(SynthSource("metal", (18, 15), small_light, small_view, seed=4), tmp_path / "st", 4)
    ens = {c: random_orthonormal(rng, 3, (4, 4, st.meta.n_light, st.meta.n_view)) for c in "YUV"}
    arc, _ = compress(st, tmp_path / "a.sbtf", ens, Params.make(tau=(20, 4, 4), normalise=False), NumpyBackend())
    li, vi = rng.integers(0, st.meta.n_light, (n_mix, 3)), rng.integers(0, st.meta.n_view, (n_mix, 2))
    lw, vw = rng.random((n_mix, 3)), rng.random((n_mix, 2))
    mixes = Mixes(li, lw / lw.sum(1, keepdims=True), vi, vw / vw.sum(1, keepdims=True))
    ref, dev, raw = Decoder(arc, clamp=False), Decoder(arc, backend=ocl), Decoder(arc, backend=ocl, clamp=False)
    for crop in (None, (3, 6, 9, 11)):
        b = ref.mixed_images(mixes, crop)
        assert b.shape == (n_mix,) + ((18, 15) if crop is None else (11, 9)) + (3,) and b.min() < 0
        a = raw.mixed_images(mixes, crop)
        assert a.shape == b.shape and np.abs(a - b).max() <= 1e-5 * np.abs(b).max()
        np.testing.assert_array_equal(dev.mixed_images(mixes, crop), np.maximum(a, 0))
    st.close()


def test_decode_kernels_take_the_largest_packed_patch(ocl, tmp_path, small_light, small_view, rng):
    """16 x 16 patches (256 cells: the packed cell index's full 8 bits), a texture that is not a
    multiple of the patch, one mix and three: the device images equal numpy's within 1e-5."""
    from sparsebtf.compress import Params, compress
    from sparsebtf.decode import Decoder
    from sparsebtf.store import ingest
    from sparsebtf.synth import SynthSource

    st = ingest(SynthSource("brick", (20, 35), small_light, small_view, seed=3), tmp_path / "st", 16)
    ens = {c: random_orthonormal(rng, 2, (16, 16, st.meta.n_light, st.meta.n_view)) for c in "YUV"}
    arc, _ = compress(st, tmp_path / "a.sbtf", ens, Params.make(tau=(300, 40, 40), normalise=False), NumpyBackend())
    ref, dev = Decoder(arc, clamp=False), Decoder(arc, backend=ocl, clamp=False)
    for n_mix in (1, 3):
        li, vi = rng.integers(0, st.meta.n_light, (n_mix, 2)), rng.integers(0, st.meta.n_view, (n_mix, 2))
        mixes = Mixes(li, np.full((n_mix, 2), 0.5), vi, np.full((n_mix, 2), 0.5))
        b = ref.mixed_images(mixes)
        a = dev.mixed_images(mixes)
        assert a.shape == b.shape == (n_mix, 20, 35, 3) and np.abs(a - b).max() <= 1e-5 * np.abs(b).max()
    st.close()


def test_candidates_match_numpy_and_select(ocl, rng):
    """The global allocation's candidates (projection and selection on the device, nothing read
    back but the candidates) equal numpy's and the device's own select(project(x))."""
    dims = (4, 4, 11, 6)
    ens = random_orthonormal(rng, 3, dims)
    x = rng.standard_normal((5,) + dims).astype(np.float32)
    a, b = ocl.candidates(x, ens, 120), NumpyBackend().candidates(x, ens, 120)
    c = ocl.select(ocl.project(x, ens), 120, 0.0)
    for got in (a, c):
        assert np.array_equal(got.counts, b.counts) and np.array_equal(got.locations, b.locations)
        np.testing.assert_allclose(got.values, b.values, rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(got.curves, b.curves, rtol=1e-4)


def test_train_sums_match_numpy(ocl, rng):
    """Algorithm 1's batch sums with projection, selection and the fibre sums on the device: the
    reference's tails and sums to float32 accuracy, points whose weight is negligible skipped."""
    dims = (4, 3, 11, 6)
    ens = random_orthonormal(rng, 3, dims)
    x = rng.standard_normal((5,) + dims).astype(np.float32)

    def weights(tails):
        w = np.exp(-(tails - tails.min(axis=1, keepdims=True)))
        w[1, :] = 0.0  # one point weighs nothing: it adds nothing
        w[3, 2] = 1e-13
        return w / np.maximum(w.sum(axis=1, keepdims=True), 1e-300)

    t1, g1 = ocl.train_sums(x, ens, 25, weights)
    t2, g2 = NumpyBackend().train_sums(x, ens, 25, weights)
    np.testing.assert_allclose(t1, t2, rtol=1e-5)
    for k in range(ens.k):
        for a, b in zip(g1[k], g2[k]):
            assert a.shape == b.shape and np.abs(a - b).max() <= 1e-5 * np.abs(b).max()
    assert ocl.fallbacks == {}


def test_decode_matches_numpy_on_coded_columns_and_pair_tables(ocl, tmp_path, rng):
    """An archive whose dictionary columns are entropy-coded and whose locations are ranks in
    pair tables (31 x 17 directions): device images and data points within 1e-5 of numpy's."""
    from sparsebtf.archive import Archive
    from sparsebtf.compress import Params, compress
    from sparsebtf.decode import Decoder
    from sparsebtf.directions import ring_set
    from sparsebtf.store import ingest
    from sparsebtf.synth import SynthSource

    light, view = ring_set("l", [0, 30, 60], [1, 12, 18]), ring_set("v", [0, 45], [1, 16])
    st = ingest(SynthSource("fabric", 12, light, view, seed=4), tmp_path / "st", 4)
    ens = {c: random_orthonormal(rng, 2, (4, 4, 31, 17)) for c in "YUV"}
    arc, _ = compress(st, tmp_path / "a.sbtf", ens, Params.make(tau=(300, 30, 30), eps=0.0), NumpyBackend())
    assert {"Y.pairs", "Y.U.prefix"} <= set(Archive(arc).header["sections"])
    ref, dev = Decoder(arc, clamp=False), Decoder(arc, backend=ocl, clamp=False)
    for li, vi in ((0, 0), (5, 3), (30, 16)):
        a, b = dev.angular_image(li, vi), ref.angular_image(li, vi)
        assert np.abs(a - b).max() <= 1e-5 * np.abs(b).max()
    a, b = dev.patches([0, 3, 8]), ref.patches([0, 3, 8])
    assert np.abs(a - b).max() <= 1e-5 * np.abs(b).max()
    st.close()
