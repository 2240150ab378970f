"""The fitted border filter: the least-squares fit against a float64 reference, every decoding
path giving the same deblocked values on both backends, lower error and seams at the same
storage, nothing stored where it does not pay, and subsets."""

import json
import subprocess
import sys

import numpy as np
import pytest

from sparsebtf import deblock
from sparsebtf.archive import Archive, rewrite_header
from sparsebtf.backends import get_backend
from sparsebtf.deblock import apply, borders, fit
from sparsebtf.decode import Decoder
from sparsebtf.directions import ring_set
from sparsebtf.errors import CorruptFileError
from sparsebtf.formats import write
from sparsebtf.metrics import linear_mse, seam_visibility
from sparsebtf.pipeline import run
from sparsebtf.spec import Job
from sparsebtf.store import BTFStore
from sparsebtf.subset import subset
from sparsebtf.synth import SynthSource

LIGHT, VIEW = ring_set("l", [0, 30, 60], [1, 4, 6]), ring_set("v", [0, 45], [1, 5])
SIZE, P = 26, 6  # 5 x 5 patches, the last ones 2 texels wide: padding and short patches too


def _job(tmp, path, name, **extra):
    return Job.from_json(
        {
            "inputs": [str(path)],
            "output": str(tmp / f"{name}.sbtf"),
            "tau": [40, 8, 8],
            "patch": P,
            "dictionaries": 4,
            "samples": 16,
            "max_outer": 2,
            "max_inner": 1,
            "normalise": "off",
            "domain": "linear",
            "base": 0,  # the filter on its own (with a base it corrects the residual's coefficients alike)
            "backend": "numpy",
            **extra,
        }
    )


@pytest.fixture(scope="module")
def leather(tmp_path_factory):
    """Leather encoded with the filter and without it (same coefficients: the filter is decode-side)."""
    d = tmp_path_factory.mktemp("deblock")
    path = write(SynthSource("leather", SIZE, LIGHT, VIEW, seed=2), d / "m.npy")
    on = run(_job(d, path, "on", report=str(d / "on.json")), checkpoint=d / "ck-on").output
    off = run(_job(d, path, "off", deblock="off", report=str(d / "off.json")), checkpoint=d / "ck-off").output
    return on, off, BTFStore(d / "ck-on" / "store"), d


def test_fit_equals_the_float64_least_squares_solution(monkeypatch):
    """The normal equations, accumulated a light row at a time, give the weights a dense float64
    lstsq over the filter's unit fields gives."""
    monkeypatch.setattr(deblock, "CHUNK", 7)  # one light (5 views) per step
    rng = np.random.default_rng(3)
    orig = rng.random((9, 3, 4, 4, 3, 5)).astype(np.float32)  # 3 x 3 patches of 4 texels, 15 angular samples
    dec = (orig + 0.2 * rng.standard_normal(orig.shape) * (np.arange(9) % 2)[:, None, None, None, None, None]).astype(
        np.float32
    )
    got = fit(lambda i: dec[i], lambda i: orig[i], (3, 3), 4, (12, 12), blocks=99, min_gain=-1.0)
    # The float64 reference: every 2 x 2 block, its unit fields materialised, one lstsq per channel.
    tex = lambda p, ids: p[ids].reshape(2, 2, 3, 4, 4, 15).transpose(0, 3, 1, 4, 2, 5).reshape(8, 8, 3, 15)  # noqa: E731
    fields, errs = [], []
    for py in range(2):
        for px in range(2):
            ids = np.array([py * 3 + px, py * 3 + px + 1, py * 3 + px + 3, py * 3 + px + 4])
            d, e = tex(dec, ids).astype(np.float64), (tex(dec, ids) - tex(orig, ids)).astype(np.float64)
            units = np.eye(4).reshape(4, 2, 1, 2).repeat(3, axis=2)
            fields.append(np.stack([apply(d, u, (np.array([4]), np.array([4]))) - d for u in units]))
            errs.append(e)
    g, e = np.concatenate(fields, axis=1), np.concatenate(errs, axis=0)
    for c in range(3):
        a = g[:, :, :, c].reshape(4, -1).T
        ref = np.linalg.lstsq(a, -e[:, :, c].reshape(-1), rcond=None)[0]
        np.testing.assert_allclose(np.asarray(got["weights"])[:, c].reshape(-1), ref, rtol=1e-6, atol=1e-9)
    assert 0 < got["sample_error_left"] < 1


def test_fit_stores_nothing_where_it_does_not_pay():
    """Real edges on the patch borders, decoded exactly, with errors only inside the patches
    (beyond the filter's reach): any weight would add error, so nothing is stored."""
    rng = np.random.default_rng(4)
    orig = rng.random((16, 3, 8, 8, 2, 2)).astype(np.float32)
    noise = 0.05 * rng.standard_normal(orig.shape).astype(np.float32)
    inside = np.zeros(8, bool)
    inside[2:6] = True
    dec = orig + noise * (inside[:, None] & inside[None, :])[None, None, :, :, None, None]
    assert fit(lambda i: dec[i], lambda i: orig[i], (4, 4), 8, (32, 32)) is None
    assert fit(lambda i: dec[i], lambda i: orig[i], (4, 4), 8, (32, 32), min_gain=-1.0)["sample_error_left"] >= 1
    assert fit(lambda i: dec[i], lambda i: orig[i], (1, 1), 8, (8, 8)) is None  # no border at all


def test_borders_stop_at_the_decoded_area():
    assert borders(0, 26, 6, 0, 26).tolist() == [6, 12, 18, 24]
    assert borders(7, 10, 6, 6, 18).tolist() == [5]  # texels 7..16 inside an area 6..17: the border at 12
    assert borders(0, 12, 6, 0, 6).tolist() == []  # 6 is the area's edge


def test_filter_lowers_error_and_seams_at_the_same_storage(leather):
    on, off, st, _ = leather
    a, b = Archive(on), Archive(off)
    assert a.header["deblock"]["depth"] == 2 and "deblock" not in b.header
    assert a.storage()["payload_bytes"] == b.storage()["payload_bytes"]
    on_mse, off_mse = linear_mse(Decoder(on), st), linear_mse(Decoder(off), st)
    assert on_mse < 0.95 * off_mse
    assert linear_mse(Decoder(on, deblock=False), st) == pytest.approx(off_mse, rel=1e-6)  # the same coefficients
    seams_on = np.median([seam_visibility(Decoder(on).angular_image(li, 0), P) for li in range(len(LIGHT))])
    seams_off = np.median([seam_visibility(Decoder(off).angular_image(li, 0), P) for li in range(len(LIGHT))])
    # (1.52 against 1.83 here with the coded archive, which keeps about 2.7 times the coefficients
    # of the seed's layout and so has fainter seams to begin with; 0.8 of them with the seed's)
    assert seams_on < 0.9 * seams_off
    # The reports say so: the filter's entry, and the seams both ways in the filtered one.
    _, _, _, d = leather
    rep_on, rep_off = (json.loads((d / f"{k}.json").read_text()) for k in ("on", "off"))
    assert rep_on["deblock"]["applied"] and rep_on["deblock"]["weights"] == a.header["deblock"]["weights"]
    assert rep_off["deblock"] == {"applied": False} and "without_filter" not in rep_off["seams"]["frontal"]
    assert rep_on["mse"] == pytest.approx(on_mse, rel=1e-9) and rep_off["mse"] == pytest.approx(off_mse, rel=1e-9)
    front = rep_on["seams"]["frontal"]
    assert front["without_filter"] == pytest.approx(rep_off["seams"]["frontal"]["decoded"], rel=1e-6)


@pytest.mark.parametrize("backend", ["numpy", "opencl"])
def test_every_path_decodes_the_same_deblocked_values(leather, backend):
    """Patches, texel rectangles, single texels, whole and cropped angular images and interpolated
    images agree, on both backends; interpolation mixes the filtered images."""
    on, *_ = leather
    dec = Decoder(on, get_backend(backend))
    full = dec.read_texels(0, SIZE, 0, SIZE)  # (H, W, L, V, 3) from the patch path
    tol = 1e-6 * float(np.abs(full).max())
    for li, vi in ((0, 0), (4, 3), (6, 5)):
        np.testing.assert_allclose(dec.angular_image(li, vi), full[:, :, li, vi], atol=tol)
    crop = dec.angular_image(4, 3, (P - 1, P + 1, 8, 11))  # starts one texel before a border, ends after two
    np.testing.assert_allclose(crop, full[P + 1 : P + 12, P - 1 : P + 7, 4, 3], atol=tol)
    for y, x in ((0, 0), (P - 1, P), (P, P + 1), (P + 1, 2 * P - 2), (3, 3), (SIZE - 1, SIZE - 1), (4 * P, 1)):
        np.testing.assert_allclose(dec.texel(y, x), full[y, x], atol=tol)
    li, lw = np.array([1, 2]), np.array([0.25, 0.75])
    vi, vw = np.array([0, 3]), np.array([0.5, 0.5])
    mixed = dec.mixed_image(li, lw, vi, vw, (2, 3, 14, 9))
    expect = sum(a * b * full[3:12, 2:16, i, j] for i, a in zip(li, lw) for j, b in zip(vi, vw))
    np.testing.assert_allclose(mixed, np.maximum(expect, 0), atol=tol)


def test_a_subset_filters_inside_itself(leather):
    """A subset archive keeps the filter; away from its own edge it decodes as the full archive."""
    on, _, _, d = leather
    scene = {"rect": [P, P, 2 * P, 2 * P], "light_indices": [2], "view_indices": [1]}
    sub = subset(on, scene, d / "sub.sbtf")
    full, part = Decoder(on), Decoder(sub)
    assert part.archive.header["deblock"] == full.archive.header["deblock"]
    np.testing.assert_allclose(
        part.angular_image(2, 1)[2:-2, 2:-2], full.angular_image(2, 1)[P + 2 : 3 * P - 2, P + 2 : 3 * P - 2], atol=1e-7
    )


def test_a_tampered_filter_is_a_corrupt_archive(leather):
    """A malformed ``deblock`` header entry is refused by name, by the library and the CLI alike."""
    on, _, _, d = leather
    bad = d / "bad.sbtf"
    bad.write_bytes(on.read_bytes())
    rewrite_header(bad, deblock={"depth": 2, "weights": [[[float("nan")] * 2] * 3] * 2})
    with pytest.raises(CorruptFileError, match="bad.sbtf: header entry deblock is not a filter"):
        Decoder(bad)
    assert Decoder(bad, deblock=False).angular_image(0, 0).shape == (SIZE, SIZE, 3)
    p = subprocess.run([sys.executable, "-m", "sparsebtf.cli", "info", str(bad)], capture_output=True, text=True)
    assert p.returncode != 0 and "header entry deblock is not a filter" in p.stderr
    assert len(p.stderr.strip().splitlines()) == 1 and "Traceback" not in p.stderr
