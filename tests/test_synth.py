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


def test_one_texel_material_compresses(tmp_path, small_light, small_view):
    """A one-texel side has no gradient to take (synthesis used to crash on it); a 1 x 1
    material then goes through the whole pipeline and decodes finite and non-negative."""
    from sparsebtf.decode import open_decoder
    from sparsebtf.formats import write
    from sparsebtf.pipeline import run
    from sparsebtf.spec import Job

    src = SynthSource("leather", 1, small_light, small_view, seed=1)
    t = src.read_texels(0, 1, 0, 1)
    assert (
        t.shape == (1, 1, len(small_light.theta_deg), len(small_view.theta_deg), 3)
        and np.all(np.isfinite(t))
        and t.min() >= 0
    )
    assert SynthSource("fabric", (1, 5), small_light, small_view, seed=1).read_texels(0, 1, 0, 5).shape[1] == 5
    path = write(src, tmp_path / "one.btf")
    job = Job.from_json(
        {
            "inputs": [str(path)],
            "output": str(tmp_path / "one.sbtf"),
            "tau": [8, 2, 2],
            "dictionaries": 2,
            "samples": 1,
            "max_outer": 1,
            "max_inner": 1,
            "normalise": "off",
            "domain": "linear",
            "backend": "numpy",
        }
    )
    img = open_decoder(run(job).output).angular_image(0, 0)
    assert img.shape == (1, 1, 3) and np.all(np.isfinite(img)) and img.min() >= 0


def test_brick_has_courses_and_joints(small_light, small_view):
    """Brick: mortar joints every 7 texels down the texture, offset by half a brick on every
    other course; the joints are grooves with the mortar's colour."""
    src = SynthSource("brick", 28, small_light, small_view, seed=3)
    red = src.albedo[..., 0] - src.albedo[..., 2]  # the brick face is red, the mortar grey
    joints = [y for y in range(28) if red[y].mean() < 0.15]
    assert joints and all(y % 7 in (0, 6) for y in joints), joints
    assert 0.15 < float((red < 0.1).mean()) < 0.5  # joints cover a fraction of the texture
    course = red[3] < 0.1  # vertical joints of one course sit half a brick from the next one's
    nxt = red[10] < 0.1
    assert course.any() and nxt.any() and not np.array_equal(course, nxt)
    assert src.height[red < 0.1].mean() < 0.5 * src.height[red > 0.25].mean()  # grooves
    img = src.angular_image(0, 0)
    assert np.all(np.isfinite(img)) and img.min() >= 0
    assert MATERIALS["brick"].bricks == 7.0
