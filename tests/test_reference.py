"""The original implementation's released dictionaries and encoded materials (../shared)."""

import json
import subprocess
import sys

import numpy as np
import pytest

from sparsebtf.color import RGB_TO_YUV
from sparsebtf.decode import Decoder
from sparsebtf.ensemble import import_reference_bin, import_reference_mat
from sparsebtf.reference import import_encoded, read_coeffs, read_mean_std

MATERIALS = ("felt05", "carpet07")
#: angular images (light, view) the coherence test decodes: top light and view, grazing, mixed
ANGLES = ((0, 0), (75, 0), (0, 75))


def test_reference_dictionaries_orthonormal_and_agree(reference_dir):
    for c in "YUV":
        m = import_reference_mat(reference_dir / f"DictEnsOrth4D{c}.mat")
        b = import_reference_bin(reference_dir / f"DictEnsOrth4D{c}.bin")
        assert m.k == 8 and m.dims == (10, 10, 151, 151)
        assert m.orthonormality_error() < 1e-6
        assert b.orthonormality_error() < 1e-3
        assert max(float(np.abs(x - y).max()) for x, y in zip(m.factors, b.factors)) < 5e-4


def test_reference_coefficients_read(reference_dir):
    for mat in ("felt05", "carpet07"):
        for c in "UV":
            ch = read_coeffs(reference_dir / f"Coeffs_BTF_{mat}_1e-05_{c}.bin")
            d = ch.data
            assert ch.dims == (10, 10, 151, 151)
            assert d.counts.sum() == d.values.size == 102400 and d.counts.max() == 64
            assert d.dictionary.min() >= 0 and d.dictionary.max() < 8
            assert np.isfinite(d.values).all()
        ms = read_mean_std(reference_dir / f"{mat}_mean_std.bin")
        assert ms.shape == (2, 151, 151) and np.isfinite(ms).all() and (ms[1] >= 0).all()


def test_mean_std_files_are_view_major(reference_dir):
    """Only light carries the cos(theta_l) irradiance factor: the index whose average rises with
    cos(theta) is the light, and in the files it is the fastest-varying one (view-major)."""
    from sparsebtf.directions import builtin

    cos = np.cos(np.radians(builtin("ubo2014").theta_deg))
    for mat in ("felt05", "carpet07"):
        raw = np.fromfile(reference_dir / f"{mat}_mean_std.bin", "<f8")
        mean = raw[:22801].reshape(151, 151)  # [first index, second index]
        second = np.corrcoef(mean.mean(axis=0), cos)[0, 1]
        first = np.corrcoef(mean.mean(axis=1), cos)[0, 1]
        assert second > 0.8 and first < -0.8
        ms = read_mean_std(reference_dir / f"{mat}_mean_std.bin")  # (2, light, view)
        assert np.corrcoef(ms[0].mean(axis=1), cos)[0, 1] > 0.8


def test_dictionary_indices_are_zero_based(reference_dir):
    """Index 0 occurs on patches that do have coefficients, so the indices cannot be 1-based."""
    zeros_with_coefficients = 0
    for mat in MATERIALS:
        for c in "UV":
            raw = (reference_dir / f"Coeffs_BTF_{mat}_1e-05_{c}.bin").read_bytes()
            memb = np.frombuffer(raw, "<i2", 1600, 8 + 8 * 102400)
            count = np.frombuffer(raw, "<i2", 1600, 8 + 8 * 102400 + 3200)
            assert memb.min() >= 0 and memb.max() < 8
            zeros_with_coefficients += int(((memb == 0) & (count > 0)).sum())
    assert zeros_with_coefficients > 0


def _channel_image(ch, ens, light, view, rows=40, cols=40):
    """Direct float64 decode of one channel's angular image from (row-major) reference patches."""
    d, (P, _, _, _) = ch.data, ch.dims
    l1, l2, l3, l4 = np.unravel_index(d.locations, ch.dims)
    k = np.repeat(d.dictionary, d.counts)
    U = [f.astype(np.float64) for f in ens.factors]
    w = d.values * U[2][k, light, l3] * U[3][k, view, l4]
    a, b = U[0][k, :, l1] * w[:, None], U[1][k, :, l2]
    owner = np.repeat(np.arange(rows * cols), d.counts)
    blocks = np.zeros((rows * cols, P * P))
    np.add.at(blocks, owner, (a[:, :, None] * b[:, None, :]).reshape(len(k), P * P))
    return blocks.reshape(rows, cols, P, P).transpose(0, 2, 1, 3).reshape(rows * P, cols * P)


def _border_jump(img, P=10):
    dr, dc = np.abs(np.diff(img, axis=0)), np.abs(np.diff(img, axis=1))
    edge = np.arange(img.shape[0] - 1) % P == P - 1
    return float(np.median(np.concatenate([dr[edge].ravel(), dc[:, edge].ravel()])))


def _coherence(img, P=10, seed=0):
    """Median jump across patch borders relative to the same patches placed at random: ~1 for
    patches that do not belong together, well under 1 for a spatially coherent image."""
    g = img.shape[0] // P
    blocks = img.reshape(g, P, g, P).transpose(0, 2, 1, 3).reshape(g * g, P, P)
    shuffled = blocks[np.random.default_rng(seed).permutation(g * g)]
    return _border_jump(img, P) / _border_jump(
        shuffled.reshape(g, g, P, P).transpose(0, 2, 1, 3).reshape(g * P, g * P), P
    )


@pytest.mark.parametrize("mat", MATERIALS)
def test_released_materials_decode_coherently(reference_dir, mat, tmp_path):
    """Column-major patch grid with l1 = texel row (the release's im2col) joins patch borders;
    the row-major alternative does not. Also: the imported archive decodes to the same chroma."""
    ens = {c: import_reference_bin(reference_dir / f"DictEnsOrth4D{c}.bin") for c in "YUV"}
    coeffs = {c: reference_dir / f"Coeffs_BTF_{mat}_1e-05_{c}.bin" for c in "UV"}
    ms = read_mean_std(reference_dir / f"{mat}_mean_std.bin")
    arc = Decoder(
        import_encoded(coeffs, reference_dir / f"{mat}_mean_std.bin", ens, tmp_path / "m.sbtf"), clamp=False
    )  # Y absent: signed RGB
    assert arc.archive.meta.extra["absent_channels"] == ["Y"]
    for ci, c in ((1, "U"), (2, "V")):
        settled = read_coeffs(coeffs[c])
        row_major = read_coeffs(coeffs[c], grid_order="row")
        for light, view in ANGLES:
            img = _channel_image(settled, ens[c], light, view)
            good, bad = _coherence(img), _coherence(_channel_image(row_major, ens[c], light, view))
            assert good < 0.6 and bad > 1.3 * good, (mat, c, light, view, good, bad)
            yuv = np.tensordot(arc.angular_image(light, view), RGB_TO_YUV[ci], axes=([2], [0]))
            expect = img * ms[1, light, view] + ms[0, light, view]
            assert np.abs(yuv - expect).max() < 1e-3 * np.abs(expect).max()


def test_import_reference_cli_writes_decodable_archive(reference_dir, tmp_path):
    r = reference_dir
    out = tmp_path / "felt05.sbtf"
    cmd = [
        sys.executable,
        "-m",
        "sparsebtf.cli",
        "import-reference",
        *(str(r / f"DictEnsOrth4D{c}.bin") for c in "YUV"),
        "--coeffs",
        str(r / "Coeffs_BTF_felt05_1e-05_U.bin"),
        f"V={r / 'Coeffs_BTF_felt05_1e-05_V.bin'}",
        "--mean-std",
        str(r / "felt05_mean_std.bin"),
        "-o",
        str(out),
        "--json",
    ]
    done = subprocess.run(cmd, capture_output=True, text=True, check=True)
    assert json.loads(done.stdout)["absent_channels"] == ["Y"]
    info = json.loads(
        subprocess.run(
            [sys.executable, "-m", "sparsebtf.cli", "info", str(out), "--json"],
            capture_output=True,
            text=True,
            check=True,
        ).stdout
    )
    # the seed's payload formula at tau = (0, 64, 64): every patch of U and V holds 64 coefficients,
    # 3 bytes per patch and channel index them; of the 2198496 bytes of dictionaries only the columns
    # some coefficient uses are shipped (none of Y's)
    s = info["storage"]
    assert s["paper_bytes"] == 8000 * 128 + 3 * 3 * 1600 + s["sections"]["dictionaries"]
    assert s["payload_bytes"] < s["paper_bytes"]  # the coded layout, at float16's precision still
    assert s["sections"]["dictionaries"] < 2198496 * 2 / 3
    png = tmp_path / "v.png"
    subprocess.run(
        [
            sys.executable,
            "-m",
            "sparsebtf.cli",
            "decompress",
            str(out),
            "--light",
            "3",
            "--view",
            "5",
            "--channel",
            "V",
            "-o",
            str(png),
        ],
        capture_output=True,
        text=True,
        check=True,
    )
    from PIL import Image

    assert np.asarray(Image.open(png)).std() > 10  # a real picture, not a flat one
    bad = subprocess.run(cmd[:-5] + ["-o", str(tmp_path / "x.sbtf")], capture_output=True, text=True)
    assert bad.returncode != 0 and "--mean-std" in bad.stderr and "Traceback" not in bad.stderr
