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
