"""Algorithm 2, the archive and decoding, checked against float64 references."""

from dataclasses import replace

import numpy as np
import pytest

from sparsebtf.archive import Archive, ChannelData, write_archive
from sparsebtf.backends import NumpyBackend, choose_dictionary
from sparsebtf.backends.numpy_backend import threshold
from sparsebtf.compress import PRESETS, Params, compress
from sparsebtf.decode import Decoder
from sparsebtf.ensemble import Ensemble, random_orthonormal
from sparsebtf.errors import ParameterError
from sparsebtf.store import ingest

DIMS = (4, 4, 11, 6)


@pytest.fixture
def ens(rng):
    return {c: random_orthonormal(rng, 3, DIMS) for c in "YUV"}


def test_projection_matches_float64_einsum(rng):
    e = random_orthonormal(rng, 3, (2, 3, 4, 5))
    x = rng.standard_normal((4, 2, 3, 4, 5)).astype(np.float32)
    s = NumpyBackend().project(x, e)
    for b in range(4):
        for k in range(3):
            u = [f[k].astype(np.float64) for f in e.factors]
            ref = np.einsum("ijlv,ia,jb,lc,vd->abcd", x[b].astype(np.float64), *u)
            np.testing.assert_allclose(s[b, k], ref, atol=2e-6)


def test_threshold_against_sorted_float64(rng):
    s = rng.standard_normal(5000).astype(np.float32) * np.exp(rng.uniform(-6, 3, 5000)).astype(np.float32)
    sq = s.astype(np.float64) ** 2
    desc = np.sort(sq)[::-1]
    for tau in (1, 10, 400, 5000):
        for eps_sum in (0.0, 1e-3 * sq.sum(), 0.2 * sq.sum(), 2 * sq.sum()):
            count, tail, loc, val, curve = threshold(s, tau, eps_sum)
            assert curve[count] == tail and np.all(np.diff(curve) <= 0)
            tails = np.array([desc[c:].sum() for c in range(tau + 1)])
            ok = np.flatnonzero(tails <= eps_sum)
            want = int(ok[0]) if ok.size else tau
            assert count == want
            assert np.isclose(tail, tails[want], rtol=1e-12)
            assert np.array_equal(val[:count], s[loc[:count]])
            assert np.all(np.abs(val[:-1]) >= np.abs(val[1:]))


@pytest.mark.parametrize("kind", ["ties and zeros", "only every 16th non-zero"])
def test_threshold_on_large_tensors_equals_a_full_sort(rng, kind):
    """Large tensors take the one-pass path (a cut from a sample, the exact choice among the
    candidates above it); the second kind leaves the sampled cut too few candidates, so the full
    path runs. Either way: the same coefficients in the same order (magnitude, then index) and
    the same discarded energies as sorting everything in float64."""
    n = 300_000
    if kind == "ties and zeros":  # quantised: many equal magnitudes at every cut, a third zeros
        s = (np.round(rng.standard_normal(n) * 8) / 8 * (rng.random(n) > 0.3)).astype(np.float32)
    else:
        s = np.zeros(n, np.float32)
        s[::16] = rng.standard_normal(-(-n // 16)).astype(np.float32)
    mag, sq = np.abs(s).astype(np.float64), s.astype(np.float64) ** 2
    order = np.lexsort((np.arange(n), -mag))
    order = order[mag[order] > 0]
    for tau in (1, 64, 885, 3000):
        count, tail, loc, val, curve = threshold(s, tau, 0.0)
        want = order[:tau]
        assert count == tau and np.array_equal(loc, want) and np.array_equal(val, s[want])
        rest = np.delete(sq, want)
        tails = [rest.sum() + sq[want[c:]].sum() for c in (0, tau // 2, tau)]
        np.testing.assert_allclose(curve[[0, tau // 2, tau]], tails, rtol=1e-12)
        assert tail == curve[tau] and np.isclose(curve[0], sq.sum(), rtol=1e-12)


def test_threshold_ties_take_lower_index():
    s = np.array([1.0, -3.0, 3.0, 2.0, -3.0, 0.5], np.float32)
    count, _, loc, _, _ = threshold(s, 2, 0.0)
    assert count == 2 and loc.tolist() == [1, 2]


def test_choose_dictionary_rule():
    counts = np.array([[5, 3, 3], [9, 9, 9], [9, 9, 9], [4, 4, 2]])
    tails = np.array([[0.1, 0.5, 0.2], [3.0, 1.0, 2.0], [1.0, 1.0 + 1e-9, 0.5 + 1.0], [0, 0, 9]])
    assert choose_dictionary(counts, tails, 9).tolist() == [2, 1, 0, 2]


def test_lossless_round_trip_to_float16(tmp_path, tiny_source, ens):
    st = ingest(tiny_source, tmp_path / "st", 4)
    n = int(np.prod(DIMS))
    compress(st, tmp_path / "a.sbtf", ens, Params.make(tau=(n, n, n), eps=0.0), NumpyBackend())
    dec = Decoder(tmp_path / "a.sbtf")
    ref = tiny_source.read_texels(0, 7, 0, 9)
    out = dec.read_texels(0, 7, 0, 9)
    assert np.abs(out - ref).max() <= 2**-10 * ref.max()
    np.testing.assert_allclose(dec.angular_image(5, 3), out[:, :, 5, 3], atol=1e-6)
    np.testing.assert_allclose(dec.angular_image(5, 3, crop=(2, 1, 5, 4)), out[1:5, 2:7, 5, 3], atol=1e-6)
    np.testing.assert_allclose(dec.texel(6, 8), out[6, 8], atol=1e-6)


def test_error_is_what_decodes(tmp_path, tiny_source, ens):
    st = ingest(tiny_source, tmp_path / "st", 4)
    compress(st, tmp_path / "a.sbtf", ens, Params.make(tau=(60, 10, 10), eps=0.0, allocate="patch"), NumpyBackend())
    arc = Archive(tmp_path / "a.sbtf")
    assert all(int(arc.counts[c].max()) == t for c, t in zip("YUV", (60, 10, 10)))
    # the coefficient MSE of the chosen dictionaries equals the decoded YUV error within float16 effects
    from sparsebtf.compress import to_yuv

    dec = Decoder(arc, clamp=False, deblock=False)  # the coefficients' error, before clamping and filtering
    err_y = (
        (to_yuv(dec.patches(np.arange(st.n_patches)))[0] - to_yuv(st.read_patches(0, st.n_patches))[0]) ** 2
    ).mean()
    assert np.isclose(err_y, arc.header["encode"]["coefficient_mse"]["Y"], rtol=0.02)


@pytest.mark.parametrize("interp", ["nearest", "bilinear", "gaussian"])
def test_interpolation_exact_at_samples_and_convex(tmp_path, tiny_source, ens, interp):
    st = ingest(tiny_source, tmp_path / "st", 4)
    compress(st, tmp_path / "a.sbtf", ens, Params.make(tau=(80, 20, 20), eps=0.0), NumpyBackend())
    dec = Decoder(tmp_path / "a.sbtf", clamp=False)  # the linear map: clamping comes after the mix
    L, V = dec.meta.light, dec.meta.view
    for li, vi in [(0, 0), (7, 4)]:
        img = dec.interpolated_image(L.theta_deg[li], L.phi_deg[li], V.theta_deg[vi], V.phi_deg[vi], interp)
        np.testing.assert_allclose(img, dec.angular_image(li, vi), atol=1e-6)
    # between samples: the coefficient-space result equals the same mix of decoded images
    li, lw = L.weights(40.0, 20.0, interp)
    vi, vw = V.weights(20.0, 100.0, interp)
    mix = sum(a * b * dec.angular_image(int(i), int(j)) for i, a in zip(li[0], lw[0]) for j, b in zip(vi[0], vw[0]))
    np.testing.assert_allclose(dec.interpolated_image(40.0, 20.0, 20.0, 100.0, interp), mix, rtol=1e-4, atol=1e-6)


def test_normalised_archive(tmp_path, tiny_source, ens):
    st = ingest(tiny_source, tmp_path / "st", 4)
    n = int(np.prod(DIMS))
    compress(st, tmp_path / "n.sbtf", ens, Params.make(tau=(n, n, n), eps=0.0, normalise=True), NumpyBackend())
    dec = Decoder(tmp_path / "n.sbtf")
    ref = tiny_source.read_texels(0, 7, 0, 9)
    assert np.abs(dec.read_texels(0, 7, 0, 9) - ref).max() <= 2**-9 * ref.max()
    assert Archive(tmp_path / "n.sbtf").storage()["normalisation_bytes"] == 2 * 3 * 11 * 6 * 4


@pytest.mark.parametrize("normalise", [False, True])
def test_texel_table_equals_patch_decode(tmp_path, tiny_source, ens, normalise):
    """The texel path (one (L x n)(n x V) product per channel) agrees with decoding the whole patch."""
    st = ingest(tiny_source, tmp_path / "st", 4)
    compress(st, tmp_path / "t.sbtf", ens, Params.make(tau=(25, 5, 5), normalise=normalise), NumpyBackend())
    dec = Decoder(tmp_path / "t.sbtf")
    full = dec.read_texels(0, 7, 0, 9)
    for y, x in [(0, 0), (3, 5), (6, 8)]:
        np.testing.assert_allclose(dec.texel(y, x), full[y, x], rtol=1e-5, atol=1e-6 * np.abs(full).max())


def test_paper_storage_formula_to_the_byte(tmp_path):
    """400 x 400 texels, 10 x 10 patches, K = 8, every patch at its tau: the seed's layout takes
    8000 sum(tau) + 2212896 bytes (``paper_bytes``); the coded archive stores the same
    coefficients in less."""
    from sparsebtf.btf import BTFMeta
    from sparsebtf.directions import builtin

    rng = np.random.default_rng(0)
    dims = (10, 10, 151, 151)
    e = Ensemble(tuple(np.zeros((8, n, n), np.float32) for n in dims))
    ds = builtin("ubo2014")
    for preset, tau in PRESETS.items():
        if preset > 32:
            break
        chans = {}
        for c, t in zip("YUV", tau):
            counts = np.full(1600, t)
            # distinct locations spread over every column of the data point
            spread = np.arange(t) * (2280100 // t) + rng.integers(0, 2280100 // t, (1600, t))
            chans[c] = ChannelData(
                rng.integers(0, 8, 1600), counts, spread.reshape(-1), rng.standard_normal(1600 * t).astype(np.float32)
            )
        header = {
            "meta": BTFMeta(400, 400, ds, ds).to_dict(),
            "patch": 10,
            "rows": 40,
            "cols": 40,
            "data_point": list(dims),
            "params": {"tau": list(tau)},
        }
        st = Archive(write_archive(tmp_path / "p.sbtf", header, {c: e for c in "YUV"}, chans)).storage()
        # the locations use every dictionary column, so all are shipped, plus one bit per column
        # saying so: 3 channels x (8 x 10 + 8 x 10 + 8 x 151 + 8 x 151) / 8 bytes
        assert st["paper_bytes"] == 8000 * sum(tau) + 2212896 + 3 * (10 + 10 + 151 + 151)
        assert st["coefficients"] == 1600 * sum(tau)
        assert st["payload_bytes"] < st["paper_bytes"] - 1600 * sum(tau)  # at least a byte a coefficient less
        assert st["scales_bytes"] == 3 * 4 * 1600  # a float32 step per patch and channel


def test_parameters_rejected():
    with pytest.raises(ParameterError, match="preset = 17: must be one of"):
        Params.make(preset=17)
    with pytest.raises(ParameterError, match="larger than the data point"):
        Params.make(tau=(500, 1, 1)).check(100)
    with pytest.raises(ParameterError, match="eps"):
        Params.make(preset=16, eps=float("nan"))


@pytest.mark.parametrize(
    "normalise,deblock,dense", [(False, False, False), (True, False, False), (False, True, False), (False, False, True)]
)
def test_subset_is_bit_identical_and_smaller(tmp_path, ens, normalise, deblock, dense):
    """With the border filter, the subset also keeps the neighbouring patches it reads (here a
    column either side and a row below: the rect reaches within its depth of those borders).
    ``dense``: 31 x 17 directions, whose dictionary columns the archive entropy-codes (its rows of
    the kept directions coded again in the subset), where 11 x 6 keeps them as float16."""
    from sparsebtf.directions import ring_set
    from sparsebtf.subset import subset
    from sparsebtf.synth import SynthSource

    light = ring_set("l", [0, 30, 60], [1, 12, 18] if dense else [1, 4, 6])
    src = SynthSource("leather", (13, 17), light, ring_set("v", [0, 45], [1, 16] if dense else [1, 5]), seed=3)
    st = ingest(src, tmp_path / "st", 4)
    if dense:
        ens = {c: random_orthonormal(np.random.default_rng(2), 3, (4, 4, 31, 17)) for c in "YUV"}
    params = replace(Params.make(tau=(80, 20, 20), eps=0.0, normalise=normalise), deblock=deblock)
    compress(st, tmp_path / "a.sbtf", ens, params, NumpyBackend())
    assert ("deblock" in Archive(tmp_path / "a.sbtf").header) == deblock
    assert ("Y.U.prefix" in Archive(tmp_path / "a.sbtf").header["sections"]) == dense
    scene = {
        "rect": [5, 2, 7, 6],
        "interp": "gaussian",
        "lights": [[40, 20]],
        "light_indices": [2],
        "views": [[20, 100]],
    }
    subset(tmp_path / "a.sbtf", scene, tmp_path / "s.sbtf")
    full, sub = Decoder(tmp_path / "a.sbtf"), Decoder(tmp_path / "s.sbtf")
    box = (5, 2, 7, 6)
    assert np.array_equal(
        full.interpolated_image(40, 20, 20, 100, "gaussian", box),
        sub.interpolated_image(40, 20, 20, 100, "gaussian", box),
    )
    vi = int(full.meta.view.weights(20, 100, "gaussian")[0][0][0])
    assert np.array_equal(full.angular_image(2, vi, box), sub.angular_image(2, vi, box))
    sizes = Archive(tmp_path / "s.sbtf").storage(), Archive(tmp_path / "a.sbtf").storage()
    grid = sub.archive.subset["patch_grid"]
    assert sub.archive.subset["scene_patch_grid"] == [2, 2] and grid == ([3, 4] if deblock else [2, 2])
    # the payload: at this size the JSON header (directions, the filter) is most of the file
    assert sizes[0]["payload_bytes"] < (0.8 if deblock else 0.5) * sizes[1]["payload_bytes"]
    if normalise:  # the kept (light, view) pairs only
        kept = len(sub.archive.subset["light_rows"]) * len(sub.archive.subset["view_rows"])
        assert sizes[0]["normalisation_bytes"] == 2 * 3 * kept * 4 < sizes[1]["normalisation_bytes"]
    with pytest.raises(ParameterError, match="not in this subset"):
        sub.angular_image(0, 0)
    with pytest.raises(ParameterError, match="not in this subset"):
        sub.angular_image(2, vi, (0, 10, 3, 3))


def test_one_decoder_serves_concurrent_threads(tmp_path, tiny_source, ens):
    """The service shares a decoder between request threads: results equal sequential decoding."""
    from concurrent.futures import ThreadPoolExecutor

    st = ingest(tiny_source, tmp_path / "st", 4)
    compress(st, tmp_path / "c.sbtf", ens, Params.make(tau=(25, 5, 5)), NumpyBackend())
    jobs = [(li, vi, (x, 0, 4, 4)) for li in range(0, 11, 2) for vi in range(6) for x in (0, 4)]
    want = [Decoder(tmp_path / "c.sbtf").angular_image(*j) for j in jobs]
    shared = Decoder(tmp_path / "c.sbtf")
    with ThreadPoolExecutor(8) as pool:
        got = list(pool.map(lambda j: shared.angular_image(*j), jobs))
    assert all(np.array_equal(a, b) for a, b in zip(got, want))
