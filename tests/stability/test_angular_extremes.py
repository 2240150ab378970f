"""Interpolation at the pole, at phi = +-180, below the lowest ring and at sampled directions."""

import numpy as np
import pytest

from sparsebtf.backends import NumpyBackend
from sparsebtf.compress import Params, compress
from sparsebtf.decode import Decoder
from sparsebtf.directions import builtin
from sparsebtf.ensemble import random_orthonormal
from sparsebtf.store import ingest
from sparsebtf.synth import SynthSource


@pytest.fixture(scope="module")
def decoder(tmp_path_factory):
    d = tmp_path_factory.mktemp("ang")
    ds = builtin("ubo2003")
    st = ingest(SynthSource("leather", 4, ds, seed=0), d / "st", 4)
    ens = {c: random_orthonormal(np.random.default_rng(1), 1, (4, 4, 81, 81)) for c in "YUV"}
    compress(st, d / "a.sbtf", ens, Params.make(tau=(400, 60, 60), eps=0.0), NumpyBackend())
    # unclamped: interpolation in coefficient space is then exactly the mix of decoded samples
    return Decoder(d / "a.sbtf", clamp=False)


def _mix64(dec, tl, pl, tv, pv, interp):
    li, lw = dec.meta.light.weights(tl, pl, interp)
    vi, vw = dec.meta.view.weights(tv, pv, interp)
    return sum(
        a * b * dec.angular_image(int(i), int(j)).astype(np.float64)
        for i, a in zip(li[0], lw[0])
        for j, b in zip(vi[0], vw[0])
    )


@pytest.mark.parametrize("interp", ["nearest", "bilinear", "gaussian"])
@pytest.mark.parametrize(
    "light", [(0.0, 0.0), (0.0, 137.0), (30.0, 180.0), (30.0, -180.0), (30.0, 179.99), (88.0, 10.0), (76.0, -90.0)]
)
def test_extreme_directions(decoder, interp, light):
    img = decoder.interpolated_image(*light, 45.0, -180.0, interp)
    assert np.all(np.isfinite(img))
    ref = _mix64(decoder, *light, 45.0, -180.0, interp)
    assert np.abs(img - ref).max() <= 1e-5 * max(1e-6, np.abs(ref).max())


def test_clamped_interpolation_is_the_clamped_mix(decoder):
    clamped = Decoder(decoder.archive).interpolated_image(30.0, 179.99, 45.0, -180.0, "gaussian")
    np.testing.assert_array_equal(
        clamped, np.maximum(decoder.interpolated_image(30.0, 179.99, 45.0, -180.0, "gaussian"), 0)
    )


def test_pole_and_seam_are_single_directions(decoder):
    a = decoder.interpolated_image(0.0, 0.0, 30.0, 180.0, "gaussian")
    b = decoder.interpolated_image(0.0, 123.0, 30.0, -180.0, "gaussian")
    np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-9)


@pytest.mark.parametrize("interp", ["nearest", "bilinear", "gaussian"])
def test_sampled_directions_are_exact(decoder, interp):
    ds = decoder.meta.light
    for i, j in [(0, 0), (6, 20), (80, 57)]:
        img = decoder.interpolated_image(ds.theta_deg[i], ds.phi_deg[i], ds.theta_deg[j], ds.phi_deg[j], interp)
        assert np.array_equal(img, decoder.angular_image(i, j))
