import numpy as np
import pytest

from sparsebtf.directions import builtin
from sparsebtf.synth import MATERIALS, SynthSource


@pytest.mark.parametrize("material", sorted(MATERIALS))
def test_materials_plausible_and_deterministic(material, small_light, small_view):
    a = SynthSource(material, 12, small_light, small_view, seed=5).read_texels(0, 12, 0, 12)
    b = SynthSource(material, 12, small_light, small_view, seed=5).read_texels(0, 12, 0, 12)
    c = SynthSource(material, 12, small_light, small_view, seed=6).read_texels(0, 12, 0, 12)
    assert np.array_equal(a, b) and not np.array_equal(a, c)
    assert np.all(np.isfinite(a)) and np.all(a >= 0)
    # reciprocity is not expected (parallax, shadowing), but the normal-incidence image is lit
    assert a[:, :, 0, 0].mean() > 0


def test_metal_is_high_dynamic_range():
    ds = builtin("ubo2003")
    a = SynthSource("metal", 10, ds, seed=0).read_texels(0, 10, 0, 10)
    lit = a[a > 0]
    assert lit.max() / np.median(lit) > 1e3


def test_angular_image_matches_texels(small_light, small_view):
    s = SynthSource("fabric", (6, 8), small_light, small_view, seed=1)
    np.testing.assert_allclose(s.angular_image(4, 3), s.read_texels(0, 6, 0, 8)[:, :, 4, 3], rtol=1e-6)
