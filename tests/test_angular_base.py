"""The shared angular base: base + residual is the input, every decode path adds it back, a subset
keeps it, a damaged one is refused, and at equal storage it lowers the error where the material's
texels share their angular behaviour."""

import shutil

import numpy as np
import pytest

from sparsebtf.angular_base import ResidualStore, fit_base
from sparsebtf.archive import Archive, rewrite_header
from sparsebtf.backends import Mixes, NumpyBackend, get_backend
from sparsebtf.color import yuv_to_rgb
from sparsebtf.compress import Params, compress
from sparsebtf.decode import Decoder
from sparsebtf.directions import ring_set
from sparsebtf.errors import CorruptFileError, ParameterError
from sparsebtf.metrics import linear_mse
from sparsebtf.store import ingest
from sparsebtf.subset import subset
from sparsebtf.synth import SynthSource
from sparsebtf.train import TrainConfig, sample_points, train

TAU = (40, 8, 8)


@pytest.fixture(scope="module")
def case(tmp_path_factory):
    """A 14 x 14 leather (patches of 4, the last row and column padded; 11 x 6 directions), its
    base of two components, and an ensemble trained on its residual."""
    d = tmp_path_factory.mktemp("base")
    light, view = ring_set("l", [0, 30, 60], [1, 4, 6]), ring_set("v", [0, 45], [1, 5])
    st = ingest(SynthSource("leather", 14, light, view, seed=1), d / "st", 4)
    base = fit_base(st, 2)
    res = ResidualStore(st.path, base)
    pts = sample_points([res], 8, 0)
    ens = {c: train(pts[c], TrainConfig(k=3, sparsity=40, max_outer=2, init="hosvd")).ensemble for c in "YUV"}
    path, _ = compress(st, d / "b.sbtf", ens, Params(TAU, budget_bytes=9000), NumpyBackend(), base=base)
    yield d, st, base, ens, path
    res.close()
    st.close()


@pytest.fixture(scope="module")
def wide(case):
    """An 8 x 36 leather with its own two-component base, coded with the case's ensemble: its
    patches lie wholly inside the texture, eight to a group of the device's lanes but for the last
    two (written with tests per texel, the others without)."""
    d, st, _, ens, _ = case
    wst = ingest(SynthSource("leather", (8, 36), st.meta.light, st.meta.view, seed=2), d / "wide", 4)
    path, _ = compress(wst, d / "w.sbtf", ens, Params(TAU, budget_bytes=10000), NumpyBackend(), base=fit_base(wst, 2))
    yield path
    wst.close()


def test_base_plus_residual_is_the_input(case):
    """The residual view's patches (padding included) and angular images plus the base give back
    the store's values; the base holds most of the energy."""
    _, st, base, _, _ = case
    res = ResidualStore(st.path, base)
    m = st.meta
    orig = st.read_patches(0, st.n_patches).astype(np.float64)
    resid = res.read_patches(0, st.n_patches).astype(np.float64)
    added = yuv_to_rgb(base.patches(np.arange(st.n_patches), st.patch, st.cols, m.n_light, m.n_view), axis=0)
    np.testing.assert_allclose(resid + np.moveaxis(added, 0, 1), orig, atol=2e-6 * np.abs(orig).max())
    assert (resid**2).sum() < 0.2 * (orig**2).sum()
    img = res.angular_image(3, 2).astype(np.float64)
    P = st.patch
    tiles = resid[..., 3, 2].reshape(st.rows, st.cols, 3, P, P).transpose(0, 3, 1, 4, 2)
    np.testing.assert_allclose(img, tiles.reshape(st.rows * P, st.cols * P, 3)[: m.height, : m.width], atol=1e-5)
    res.close()


def test_every_decode_path_adds_the_base(case):
    """Patches, sampled and interpolated images, crops and texels of an archive with a base agree
    with its coefficients' decode plus the base, and the OpenCL images with numpy's."""
    _, st, base, _, path = case
    m = st.meta
    dec, raw = Decoder(path, NumpyBackend()), Decoder(path, NumpyBackend(), clamp=False, base=False)
    assert dec.archive.base.n == 2 and dec.storage()["sections"]["base"] == base.nbytes
    ids = np.arange(st.n_patches)
    yuv = raw.channels(ids) + base.patches(ids, st.patch, st.cols, m.n_light, m.n_view)
    want = np.maximum(np.moveaxis(yuv_to_rgb(yuv, axis=0), 0, 1), 0)
    np.testing.assert_allclose(dec.patches(ids), want, atol=1e-5)
    texels = dec.read_texels(0, m.height, 0, m.width)  # (h, w, L, V, 3)
    np.testing.assert_allclose(dec.angular_image(4, 3), texels[:, :, 4, 3], atol=1e-5)
    np.testing.assert_allclose(dec.angular_image(4, 3, crop=(5, 2, 6, 9)), texels[2:11, 5:11, 4, 3], atol=1e-5)
    np.testing.assert_allclose(dec.texel(13, 6), texels[13, 6], atol=1e-5)
    unclamped = Decoder(path, NumpyBackend(), clamp=False)
    li, lw = m.light.weights(np.array([20.0]), np.array([40.0]), "bilinear")
    vi, vw = m.view.weights(np.array([30.0]), np.array([100.0]), "bilinear")
    mixed = sum(
        lw[0, i] * vw[0, j] * unclamped.angular_image(int(li[0, i]), int(vi[0, j]))
        for i in range(li.shape[1])
        for j in range(vi.shape[1])
    )
    np.testing.assert_allclose(unclamped.interpolated_image(20, 40, 30, 100, "bilinear"), mixed, atol=1e-5)
    cl = Decoder(path, get_backend("opencl"))
    np.testing.assert_allclose(cl.angular_image(4, 3), dec.angular_image(4, 3), rtol=1e-4, atol=1e-5)


@pytest.mark.parametrize("archive, crop", [("padded", (3, 5, 9, 6)), ("wide", (5, 2, 20, 5))])
@pytest.mark.parametrize("n_mix", [1, 9])
@pytest.mark.parametrize("deblock", [False, True])
def test_the_device_finishes_images_as_numpy_does(case, wide, archive, crop, n_mix, deblock):
    """Images of an archive with a base (the case's, its last patches padded, or the wide one),
    with and without a border filter (the device's second pass, or the base folded into the decode
    kernels), whole and cropped, clamped and not, one mix (patches in the lanes) and nine (mixes in
    the lanes): OpenCL within 1e-5 of numpy, and no call handed to numpy."""
    d, st, _, _, path = case
    path = wide if archive == "wide" else path
    weights = (0.3 * np.random.default_rng(5).standard_normal((2, 3, 2))).tolist()
    entry = {"depth": 2, "weights": weights} if deblock else None
    path = rewrite_header(shutil.copy(path, d / f"{archive}-deblock-{deblock}.sbtf"), deblock=entry)
    m, rng = st.meta, np.random.default_rng(n_mix)
    li, vi = rng.integers(0, m.n_light, (n_mix, 2)), rng.integers(0, m.n_view, (n_mix, 3))
    lw, vw = rng.random((n_mix, 2)), rng.random((n_mix, 3))
    mixes = Mixes(li, lw / lw.sum(1, keepdims=True), vi, vw / vw.sum(1, keepdims=True))
    for clamp in (True, False):
        ref, dev = Decoder(path, NumpyBackend(), clamp=clamp), Decoder(path, get_backend("opencl"), clamp=clamp)
        for window in (None, crop):
            b = ref.mixed_images(mixes, window)
            a = dev.mixed_images(mixes, window)
            assert a.shape == b.shape and np.abs(a - b).max() <= 1e-5 * np.abs(b).max()
        assert not dev.backend.fallbacks


def test_subset_keeps_the_base(case):
    """A scene's subset decodes its directions and texels as the full archive does, base included,
    and ships only the base's rows and texel weights the scene needs."""
    d, st, _, _, path = case
    out = subset(path, {"rect": [4, 4, 5, 6], "light_indices": [2], "view_indices": [1]}, d / "s.sbtf")
    full, part = Decoder(path, NumpyBackend()), Decoder(out, NumpyBackend())
    np.testing.assert_allclose(
        part.angular_image(2, 1, crop=(4, 4, 5, 6)), full.angular_image(2, 1, crop=(4, 4, 5, 6)), atol=1e-6
    )
    np.testing.assert_allclose(part.texel(6, 7)[2, 1], full.texel(6, 7)[2, 1], atol=1e-6)
    assert part.storage()["sections"]["base"] < full.storage()["sections"]["base"]


def test_a_damaged_base_is_refused(case):
    """A base whose texel weights do not match the archive's texture is a corrupt archive, named."""
    d, _, _, _, path = case
    entry = Archive(path).header["base"]
    bad = rewrite_header(shutil.copy(path, d / "bad.sbtf"), base=dict(entry, origin=[4, 0]))
    with pytest.raises(CorruptFileError, match="the base holds 66 angular rows and 14 x 14 texel weights"):
        Archive(bad)
    bad = rewrite_header(bad, base=dict(entry, origin=[0, 0], channels=[0, 3]))
    with pytest.raises(CorruptFileError, match="the base's sections do not hold its 2 components"):
        Archive(bad)


def test_base_lowers_error_at_equal_storage(case, tmp_path):
    """Same budget, each ensemble trained on what it codes: on this leather the residual of a
    one-component base codes to a lower error (by more than 20 %) than the input itself, and the
    archive (base included) stays within the budget."""
    _, st, _, _, _ = case
    out = {}
    for n in (0, 1):
        base = fit_base(st, n)
        src = ResidualStore(st.path, base) if base is not None else st
        pts = sample_points([src], 8, 0)
        ens = {c: train(pts[c], TrainConfig(k=3, sparsity=40, max_outer=2, init="hosvd")).ensemble for c in "YUV"}
        out[n], _ = compress(st, tmp_path / f"{n}.sbtf", ens, Params(TAU, budget_bytes=9000), NumpyBackend(), base=base)
        assert Archive(out[n]).storage()["allocated_bytes"] <= 9000
    assert linear_mse(Decoder(out[1]), st) < 0.8 * linear_mse(Decoder(out[0]), st)


def test_a_budget_that_cannot_hold_the_base_is_refused(case, tmp_path):
    _, st, base, ens, _ = case
    with pytest.raises(ParameterError, match=f"shared base \\({base.nbytes:,} bytes\\)"):
        compress(st, tmp_path / "x.sbtf", ens, Params(TAU, budget_bytes=base.nbytes), NumpyBackend(), base=base)


def test_auto_base_is_chosen_by_the_trial_and_reported(case, tmp_path):
    """``base = auto`` puts 0, 1 and 3 components to the trial at equal storage; the archive
    stores the chosen base, the report and ``settings`` say so, and its error is measured with it."""
    import json

    from sparsebtf.pipeline import run
    from sparsebtf.spec import Job

    _, st, _, _, _ = case
    job = Job.from_json(
        {
            "inputs": [str(st.path)],
            "output": str(tmp_path / "a.sbtf"),
            "report": str(tmp_path / "r.json"),
            "tau": list(TAU),
            "patch": 4,
            "dictionaries": 2,
            "samples": 4,
            "max_outer": 1,
            "normalise": "off",
            "domain": "linear",
            "backend": "numpy",
        }
    )
    res = run(job)
    rows = res.settings["trial"]
    assert [r["base"] for r in rows] == [0, 1, 3]
    best = min((r for r in rows if r["mse"] is not None), key=lambda r: r["mse"])
    assert res.settings["chosen"]["base"] == best["base"]
    arc = Archive(res.output)
    assert (arc.base.n if arc.base is not None else 0) == best["base"]
    report = json.loads((tmp_path / "r.json").read_text())
    assert report["base"]["applied"] == (best["base"] > 0)
    assert report["mse"] == pytest.approx(linear_mse(Decoder(res.output), st), rel=1e-6)


def test_a_base_is_left_out_where_the_settings_cannot_take_one(case, tmp_path):
    """Normalised (chosen or given), the job stores no base and the report says why."""
    import json

    from sparsebtf.pipeline import run
    from sparsebtf.spec import Job

    _, st, _, _, _ = case
    paths = {"inputs": [str(st.path)], "output": str(tmp_path / "a.sbtf"), "report": str(tmp_path / "r.json")}
    small = {"tau": list(TAU), "patch": 4, "dictionaries": 2, "samples": 4, "max_outer": 1, "backend": "numpy"}
    res = run(Job.from_json({**paths, **small, "normalise": "on", "domain": "linear"}))
    assert Archive(res.output).base is None
    assert "a base needs linear, unnormalised" in json.loads((tmp_path / "r.json").read_text())["base"]["why_not"]


def test_an_ensemble_trained_less_a_base_brings_it_along(case, tmp_path):
    """A train job with base 2 trains on each input less its own base and records it; a compress
    with that ensemble and base = auto codes against the material's own 2-component base, at a
    lower error than whole-patch dictionaries give at the same budget. An ensemble trained on
    whole patches records no base, and a compress with it puts bases to the trial."""
    from sparsebtf.ensemble import ensemble_settings
    from sparsebtf.pipeline import run
    from sparsebtf.spec import Job

    _, st, _, _, _ = case
    common = {"inputs": [str(st.path)], "patch": 4, "backend": "numpy", "normalise": "off", "domain": "linear"}
    training = {**common, "kind": "train", "dictionaries": 3, "samples": 8, "max_outer": 2, "train_sparsity": TAU[0]}
    mse = {}
    for b in (0, 2):
        ens = tmp_path / f"e{b}.sbens"
        run(Job.from_json({**training, "output": str(ens), "base": b}))
        assert ensemble_settings(ens).get("base") == (b or None)
        res = run(
            Job.from_json(
                {**common, "output": str(tmp_path / f"a{b}.sbtf"), "ensemble": str(ens), "tau": list(TAU)}
                | {"budget_bytes": 9000}
            )
        )
        arc = Archive(res.output)
        if b:
            assert res.settings is None and arc.base.n == 2
            np.testing.assert_allclose(arc.base.angular, fit_base(st, 2).angular, rtol=2e-3, atol=1e-3)
        else:
            assert [r["base"] for r in res.settings["trial"]] == [0, 1, 3]
        mse[b] = linear_mse(Decoder(res.output), st)
    assert mse[2] < 0.85 * mse[0]  # 0.77 measured


@pytest.fixture(scope="module")
def other(case):
    """A second input for training: an 8 x 8 fabric on the case's directions (2 x 2 patches of 4)."""
    d, st, *_ = case
    ost = ingest(SynthSource("fabric", 8, st.meta.light, st.meta.view, seed=3), d / "other", 4)
    yield ost
    ost.close()


def test_the_trial_gives_each_sampled_patch_its_own_inputs_base(case, other, tmp_path):
    """The trial of several inputs samples the same patches of each input less its base, and its
    gathered base (two inputs, two bases of their own) adds back to the sampled input exactly."""
    from sparsebtf.angular_base import gathered
    from sparsebtf.color import YUV_TO_RGB
    from sparsebtf.pipeline import _trial_store

    _, st, _, _, _ = case
    stores, bases = [st, other], [fit_base(st, 2), fit_base(other, 1)]
    trial, picks = _trial_store(stores, tmp_path / "t", 4, 0)
    residuals = [ResidualStore(s.path, b) for s, b in zip(stores, bases)]
    rtrial, rpicks = _trial_store(residuals, tmp_path / "r", 4, 0)
    assert rpicks == picks and {i for i, _ in picks} == {0, 1}
    g = gathered(bases, picks, 4, [s.cols for s in stores])
    n, (light, view) = len(picks), (st.meta.n_light, st.meta.n_view)
    rgb = np.moveaxis(np.tensordot(YUV_TO_RGB, g.patches(np.arange(n), 4, n, light, view), axes=([1], [0])), 0, 1)
    want = trial.read_patches(0, n).astype(np.float64)
    np.testing.assert_allclose(rtrial.read_patches(0, n) + rgb, want, atol=1e-5 * np.abs(want).max())
    assert np.abs(rgb).max() > 0.1 * np.abs(want).max()  # the bases are not nothing
    for s in (trial, rtrial, *residuals):
        s.close()


def test_a_train_jobs_auto_base_is_chosen_by_its_trial_and_recorded(case, other, tmp_path):
    """A train job's ``base = auto`` (two inputs) puts 0, 1 and 3 components to its trial, whose
    dictionaries train on what is left, and trains and records the one with the lowest error."""
    from sparsebtf.ensemble import ensemble_settings
    from sparsebtf.pipeline import run
    from sparsebtf.spec import Job

    _, st, _, _, _ = case
    job = {"kind": "train", "inputs": [str(st.path), str(other.path)], "output": str(tmp_path / "e.sbens")}
    small = {"patch": 4, "dictionaries": 2, "samples": 8, "max_outer": 1, "train_sparsity": TAU[0]}
    res = run(Job.from_json({**job, **small, "normalise": "off", "domain": "linear", "backend": "numpy"}))
    rows = res.settings["trial"]
    assert [r["base"] for r in rows] == [0, 1, 3] and all(r["mse"] > 0 for r in rows)
    best = min(rows, key=lambda r: r["mse"])
    assert res.settings["chosen"]["base"] == best["base"]
    assert ensemble_settings(res.output).get("base") == (best["base"] or None)
