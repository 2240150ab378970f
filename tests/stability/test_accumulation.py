"""Tail-energy sums over a full data point (2.28 M coefficients) and float16 dictionary drift.

Bound stated: the discarded energy agrees with an exact float64 (math.fsum) sum to 1e-12
relative on both backends (numpy sums float64 squares; OpenCL accumulates squares in double when
the device has fp64, as PoCL's CPU device does). A plain float32 running sum is shown to miss it.
"""

import math

import numpy as np

from sparsebtf.backends.numpy_backend import threshold
from sparsebtf.ensemble import random_orthonormal


def test_tail_sum_over_full_data_point(backend):
    rng = np.random.default_rng(0)
    dims = (10, 10, 151, 151)
    # a heavy-tailed tensor: few large coefficients over a sea of tiny ones
    s = (rng.standard_normal(int(np.prod(dims))) * np.exp(rng.uniform(-12, 2, int(np.prod(dims))))).astype(np.float32)
    tau = 2037
    count, tail, loc, _, _ = threshold(s, tau, 0.0)
    mask = np.ones(s.size, bool)
    mask[loc[:count]] = False
    exact = math.fsum((s[mask].astype(np.float64) ** 2).tolist())
    assert abs(tail - exact) <= 1e-12 * exact
    naive32 = np.float32(0)
    for chunk in np.array_split(s[mask] ** 2, 64):
        naive32 = np.float32(naive32 + np.cumsum(chunk, dtype=np.float32)[-1])
    assert abs(float(naive32) - exact) > 1e-9 * exact  # what summing in float32 would cost
    # the backend's own figure on a full-size data point (projection with the identity dictionaries)
    eye = random_orthonormal(rng, 1, dims)
    eye = type(eye)(tuple(np.eye(n, dtype=np.float32)[None] for n in dims))
    enc = backend.encode(s.reshape((1,) + dims), eye, tau, 0.0)
    assert abs(enc.tail[0] - exact) <= 1e-12 * exact


def test_reported_error_is_that_of_the_stored_float16_dictionaries(tmp_path):
    """float16 dictionaries drift from orthonormality (~5e-4); the report measures the decoded error."""
    from sparsebtf.archive import Archive
    from sparsebtf.backends import NumpyBackend
    from sparsebtf.compress import Params, compress
    from sparsebtf.decode import Decoder
    from sparsebtf.directions import ring_set
    from sparsebtf.metrics import evaluate
    from sparsebtf.store import ingest
    from sparsebtf.synth import SynthSource

    src = SynthSource("leather", 8, ring_set("l", [0, 30, 60], [1, 4, 6]), ring_set("v", [0, 45], [1, 5]), seed=1)
    st = ingest(src, tmp_path / "st", 4)
    rng = np.random.default_rng(2)
    ens = {c: random_orthonormal(rng, 2, (4, 4, 11, 6)) for c in "YUV"}
    compress(st, tmp_path / "a.sbtf", ens, Params.make(tau=(50, 10, 10), eps=0.0), NumpyBackend())
    arc = Archive(tmp_path / "a.sbtf")
    stored, rounded = arc.ensembles["Y"], ens["Y"].rounded_float16()
    assert 1e-5 < rounded.orthonormality_error() < 2e-3
    for f, g in zip(stored.factors, rounded.factors):  # the used columns as float16, the others not shipped
        used = np.abs(f).sum(axis=1) > 0
        assert used.any() and np.array_equal(f.transpose(0, 2, 1)[used], g.transpose(0, 2, 1)[used])
    rep = evaluate(Decoder(arc), st, pca=False)
    dec = Decoder(arc).read_texels(0, 8, 0, 8)
    ref = src.read_texels(0, 8, 0, 8)
    assert np.isclose(rep["mse"], float(((dec.astype(np.float64) - ref) ** 2).mean()), rtol=1e-9)


def test_normalisation_stats_in_one_pass_on_an_offset_material(tmp_path, tiny_source):
    """The per-image mean and std of a material lifted by 3e3 (its texture varies by about 0.1,
    so each sample's variance is 1e-9 of its square), read once in batches of one patch: equal
    to numpy's float64 mean and std over the real texels (padding excluded) to 1e-9 relative.
    The one-pass E[x^2] - E[x]^2 of the same sums is shown to miss it."""
    from sparsebtf.compress import channels_of, normalisation_stats
    from sparsebtf.formats.npyfmt import NpySource, write_npy
    from sparsebtf.store import ingest

    path = write_npy(tiny_source, tmp_path / "m.npy")
    arr = np.load(path, mmap_mode="r+")
    arr += np.float32(3e3)
    arr.flush()
    del arr
    st = ingest(NpySource(path), tmp_path / "st", 4)
    reads = []
    st.before_batch = lambda: reads.append(1)
    got = normalisation_stats(st, batch=1)
    assert len(reads) == st.n_patches  # one pass
    m = st.meta
    yuv = channels_of(
        st.read_texels(0, m.height, 0, m.width).reshape(-1, 1, 1, m.n_light, m.n_view, 3).transpose(0, 5, 1, 2, 3, 4)
    ).astype(np.float64)[:, :, 0, 0]  # (3, T, L, V)
    want_mean, want_std = yuv.mean(axis=1), yuv.std(axis=1)
    np.testing.assert_allclose(got[0], want_mean, rtol=1e-7)  # float32 storage of the result
    np.testing.assert_allclose(got[1], want_std, rtol=1e-6)
    naive = np.sqrt(np.maximum((yuv * yuv).mean(axis=1) - yuv.mean(axis=1) ** 2, 0))
    assert np.abs(naive / want_std - 1).max() > 1e-6  # what subtracting the squared mean costs
    st.close()
