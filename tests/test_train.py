import numpy as np
import pytest

from sparsebtf.backends.numpy_backend import mode_products
from sparsebtf.ensemble import random_orthonormal
from sparsebtf.errors import ParameterError
from sparsebtf.train import TrainConfig, hosvd_start, memberships, polar, train


def test_memberships_survive_huge_beta():
    err = np.array([[1e-3, 2e-3, 1e-3 + 1e-12], [5.0, 1.0, 3.0]])
    for beta in (1e2, 1e30, 1e300):
        m = memberships(err, beta)
        assert np.all(np.isfinite(m)) and np.allclose(m.sum(axis=1), 1)
        assert m[1].argmax() == 1
    assert np.allclose(memberships(err, 1e30)[1], [0, 1, 0])


def test_polar_of_singular_and_ill_conditioned():
    rng = np.random.default_rng(0)
    z = rng.standard_normal((6, 3)) @ rng.standard_normal((3, 6))  # rank 3: Z^T Z singular
    u = polar(z)
    assert np.allclose(u.T @ u, np.eye(6), atol=1e-12)
    q, _ = np.linalg.qr(rng.standard_normal((6, 6)))
    z = q @ np.diag(np.logspace(0, -13, 6))  # condition number 1e13
    u = polar(z)
    assert np.allclose(u.T @ u, np.eye(6), atol=1e-12) and np.allclose(u, q, atol=1e-8)


def test_training_recovers_two_clusters_deterministically():
    rng = np.random.default_rng(1)
    true = random_orthonormal(rng, 2, (3, 3, 5, 5))
    pts = []
    for i in range(24):
        s = np.zeros((3, 3, 5, 5), np.float32)
        s.reshape(-1)[rng.choice(225, 6, replace=False)] = rng.standard_normal(6) * 3
        pts.append(mode_products(s[None], tuple(f[i % 2] for f in true.factors), transpose=False)[0])
    pts = np.stack(pts)
    cfg = TrainConfig(k=2, sparsity=6, max_outer=25, max_inner=10, seed=0)
    a, b = train(pts, cfg), train(pts, cfg)
    labels = a.memberships.argmax(1)
    assert set(labels[::2]) != set(labels[1::2]) and len(set(labels[::2])) == 1
    assert a.trace[-1]["objective"] < 1e-2 * a.trace[0]["objective"]
    assert a.ensemble.orthonormality_error() < 1e-6
    assert all(np.array_equal(x, y) for x, y in zip(a.ensemble.factors, b.ensemble.factors))
    assert a.stopped == "binary"


def test_training_time_budget_and_empty_cluster():
    rng = np.random.default_rng(2)
    pts = rng.standard_normal((3, 2, 2, 3, 3)).astype(np.float32)
    res = train(pts, TrainConfig(k=5, sparsity=4, max_outer=40, max_inner=10, seed=1))  # more dictionaries than points
    assert res.ensemble.orthonormality_error() < 1e-6 and np.all(np.isfinite(res.memberships))
    res = train(pts, TrainConfig(k=2, sparsity=4, time_budget=0.0, seed=1))  # the first update is dropped
    start = hosvd_start(pts, 2, np.random.default_rng(1))  # the default start
    assert res.stopped == "time_budget" and res.trace == []
    assert all(np.array_equal(a, b) for a, b in zip(res.ensemble.factors, start.factors))


def test_hosvd_start_finds_the_datas_axes():
    """Points in a 2 x 2 x 2 x 2 Tucker subspace: the HOSVD start represents them exactly with 16
    coefficients from the first iteration on, where the seed's random start leaves most energy."""
    rng = np.random.default_rng(3)
    basis = tuple(f[0] for f in random_orthonormal(rng, 1, (4, 4, 6, 6)).factors)
    cores = np.zeros((6, 4, 4, 6, 6), np.float32)
    cores[:, :2, :2, :2, :2] = rng.standard_normal((6, 2, 2, 2, 2))
    pts = mode_products(cores, basis, transpose=False)
    energy = float(np.mean(pts.astype(np.float64) ** 2))
    cfg = dict(k=2, sparsity=16, max_outer=1, max_inner=1, seed=0)
    hos, rnd = train(pts, TrainConfig(init="hosvd", **cfg)), train(pts, TrainConfig(init="random", **cfg))
    assert hos.trace[0]["objective"] < 1e-9 * energy
    assert rnd.trace[0]["objective"] > 0.1 * energy
    start = hosvd_start(pts, 2, np.random.default_rng(0))
    again = hosvd_start(pts, 2, np.random.default_rng(0))
    assert start.orthonormality_error() < 1e-6
    assert all(np.array_equal(a, b) for a, b in zip(start.factors, again.factors))
    lead = np.take_along_axis(start.factors[2], np.abs(start.factors[2]).argmax(axis=1)[:, None, :], axis=1)
    assert np.all(lead > 0)  # the sign convention
    few = hosvd_start(pts[:1], 3, np.random.default_rng(0))  # fewer points than dictionaries
    assert few.k == 3 and few.orthonormality_error() < 1e-6
    with pytest.raises(ParameterError, match="training start"):
        train(pts, TrainConfig(init="pca", **cfg))


def test_ensemble_files_float32_and_float16(tmp_path):
    from sparsebtf.ensemble import load_ensembles, save_ensembles

    e = {c: random_orthonormal(np.random.default_rng(0), 2, (3, 3, 40, 40)) for c in "YUV"}
    save_ensembles(tmp_path / "a.sbens", e)
    save_ensembles(tmp_path / "h.sbens", e, "float16")
    a, h = load_ensembles(tmp_path / "a.sbens"), load_ensembles(tmp_path / "h.sbens")
    assert all(np.array_equal(x, y) for c in "YUV" for x, y in zip(a[c].factors, e[c].factors))
    assert all(
        np.array_equal(x, y.astype(np.float16).astype(np.float32))
        for c in "YUV"
        for x, y in zip(h[c].factors, e[c].factors)
    )
    assert (tmp_path / "h.sbens").stat().st_size < 0.7 * (tmp_path / "a.sbens").stat().st_size


def test_training_sample_normalised_per_store(tmp_path):
    """Patches drawn from several stores are normalised by their own store's angular images:
    with every patch drawn, each store's points have zero mean and unit std per channel and image."""
    from sparsebtf.compress import normalisation_stats
    from sparsebtf.directions import ring_set
    from sparsebtf.store import ingest
    from sparsebtf.synth import SynthSource
    from sparsebtf.train import sample_points

    ds = ring_set("rings", [0, 50], [1, 4])
    stores = [ingest(SynthSource(m, 8, ds, ds, seed=2), tmp_path / m, 4) for m in ("fabric", "metal")]
    norms = [normalisation_stats(st) for st in stores]
    pts = sample_points(stores, 8, 0, norms)
    raw = sample_points(stores, 8, 0)
    for si in range(2):
        for ci, c in enumerate("YUV"):
            x = pts[c][4 * si : 4 * si + 4].astype(np.float64)  # the pool is ordered store by store
            np.testing.assert_allclose(x.mean(axis=(0, 1, 2)), 0, atol=1e-5)
            np.testing.assert_allclose(x.std(axis=(0, 1, 2)), 1, rtol=1e-4)
            np.testing.assert_allclose(raw[c][4 * si : 4 * si + 4].mean(axis=(0, 1, 2)), norms[si][0, ci], rtol=1e-5)
    assert abs(norms[0][1, 0].mean() / norms[1][1, 0].mean() - 1) > 0.5  # the two stores' scales differ
    with pytest.raises(ParameterError, match="1 normalisations for 2 stores"):
        sample_points(stores, 8, 0, norms[:1])
    for st in stores:
        st.close()
