"""The original implementation's released dictionaries and encoded materials (../shared)."""
import numpy as np

from sparsebtf.ensemble import import_reference_bin, import_reference_mat
from sparsebtf.reference import read_coeffs, read_mean_std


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
