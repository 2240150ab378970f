"""Error figures and the PCA baseline, against direct float64 computations."""

import numpy as np
import pytest

from sparsebtf.backends import NumpyBackend
from sparsebtf.color import RGB_TO_YUV, YUV_TO_RGB
from sparsebtf.compress import Params, compress
from sparsebtf.decode import Decoder
from sparsebtf.ensemble import random_orthonormal
from sparsebtf.metrics import evaluate, pca_baseline, pca_baselines
from sparsebtf.store import ingest


def dense_pca_mse(full: np.ndarray, n: int) -> float:
    """Truncated SVD per YUV channel of the (T, A, 3) matrix, factors rounded to float16."""
    f16 = lambda x: x.astype(np.float16).astype(np.float64)  # noqa: E731
    yuv = full @ RGB_TO_YUV.T
    rec = np.empty_like(yuv)
    for c in range(3):
        _, _, vt = np.linalg.svd(yuv[:, :, c], full_matrices=False)
        basis = f16(vt[:n].T)
        rec[:, :, c] = f16(yuv[:, :, c] @ basis) @ basis.T
    return float(((rec @ YUV_TO_RGB.T - full) ** 2).mean())


@pytest.mark.parametrize("n", [1, 3, 10])  # subspaces 11-20 wide, far narrower than the 63 x 66 matrix
def test_pca_baseline_matches_dense_svd(tmp_path, tiny_source, n):
    st = ingest(tiny_source, tmp_path / "st", 4)
    m = st.meta
    T, A = m.height * m.width, m.n_light * m.n_view
    full = st.read_texels(0, m.height, 0, m.width).reshape(T, A, 3).astype(np.float64)
    got = pca_baseline(st, 3 * 2 * n * (T + A))
    assert got["components"] == n and got["bytes"] == 3 * 2 * n * (T + A)
    want = dense_pca_mse(full, n)
    assert got["mse"] == pytest.approx(want, rel=1e-6)


def test_pca_baselines_share_their_passes(tmp_path, tiny_source):
    """Two budgets (the report's: with and without the dictionaries' bytes) cost the passes of
    one: the subspace at the larger budget's rank and one final pass, counted through the store's
    own per-batch hook; each still matches its dense SVD."""
    st = ingest(tiny_source, tmp_path / "st", 4)
    m = st.meta
    T, A = m.height * m.width, m.n_light * m.n_view
    full = st.read_texels(0, m.height, 0, m.width).reshape(T, A, 3).astype(np.float64)
    reads = []
    st.before_batch = lambda: reads.append(1)
    got = pca_baselines(st, [3 * 2 * 3 * (T + A), 3 * 2 * 1 * (T + A)], power_iterations=3)
    assert len(reads) == (3 + 2) * st.n_patches
    assert [g["components"] for g in got] == [3, 1]
    for g, n in zip(got, (3, 1)):
        assert g["mse"] == pytest.approx(dense_pca_mse(full, n), rel=1e-6)


def test_evaluate_matches_direct_error(tmp_path, tiny_source, rng):
    st = ingest(tiny_source, tmp_path / "st", 4)
    ens = {c: random_orthonormal(rng, 2, (4, 4, st.meta.n_light, st.meta.n_view)) for c in "YUV"}
    arc, _ = compress(st, tmp_path / "a.sbtf", ens, Params.make(tau=(40, 8, 8)), NumpyBackend())
    dec = Decoder(arc)
    m = st.meta
    ref = st.read_texels(0, m.height, 0, m.width).astype(np.float64)
    got = dec.read_texels(0, m.height, 0, m.width).astype(np.float64)
    mse = float(((got - ref) ** 2).mean())
    rep = evaluate(dec, st, batch=2)
    assert rep["mse"] == pytest.approx(mse, rel=1e-6)
    assert rep["psnr"] == pytest.approx(10 * np.log10(ref.max() ** 2 / mse), rel=1e-6)
    assert rep["sigma_pca"] == pytest.approx(mse / rep["pca"]["mse"], rel=1e-6)
    s = dec.archive.storage()
    assert rep["pca"]["bytes"] <= s["payload_bytes"] + s["scales_bytes"] + s["normalisation_bytes"]


def test_pu2_encoding_against_direct_integration():
    """PU2 = JND steps integrated from the HDR-VDP-2 CSF; check against a fine midpoint-rule integral
    and its anchors (0.8 and 80 cd/m^2 -> 0 and 255), and that it is monotone."""
    from sparsebtf.metrics import pu2_encode

    p = (30.162, 4.0627, 1.6596, 0.2712)

    def jnd(lum: float) -> float:  # integral from 1e-5 cd/m^2 of S ln 10 d(log10 L), 200k midpoints
        edges = np.linspace(-5.0, np.log10(lum), 200001)
        mid = 0.5 * (edges[1:] + edges[:-1])
        s = p[0] * ((p[1] / 10.0**mid) ** p[2] + 1.0) ** -p[3] * np.log(10.0)
        return float((s * np.diff(edges)).sum())

    lo, hi = jnd(0.8), jnd(80.0)
    lum = np.array([0.01, 0.8, 5.0, 80.0, 100.0, 2000.0, 10000.0])
    want = 255 * (np.array([jnd(v) for v in lum]) - lo) / (hi - lo)
    got = pu2_encode(lum)
    np.testing.assert_allclose(got, want, atol=0.05)
    assert abs(got[1]) < 1e-6 and abs(got[3] - 255) < 1e-6
    assert np.all(np.diff(pu2_encode(np.logspace(-6, 11, 500))) >= 0)
