"""Orthonormalisation of singular and ill-conditioned Z, huge beta, and exact ties."""

import numpy as np

from sparsebtf.backends import NumpyBackend
from sparsebtf.ensemble import Ensemble, random_orthonormal
from sparsebtf.train import memberships, polar


def test_polar_when_ztz_is_singular_or_cond_above_1e12():
    rng = np.random.default_rng(0)
    for rank in (1, 3, 9):
        z = rng.standard_normal((10, rank)) @ rng.standard_normal((rank, 10))
        u = polar(z)
        assert np.abs(u.T @ u - np.eye(10)).max() < 1e-12
    q1, _ = np.linalg.qr(rng.standard_normal((10, 10)))
    q2, _ = np.linalg.qr(rng.standard_normal((10, 10)))
    z = q1 @ np.diag(np.logspace(0, -7, 10)) @ q2.T  # cond(Z^T Z) = 1e14
    assert np.linalg.cond(z.T @ z) > 1e12
    u = polar(z)
    assert np.abs(u.T @ u - np.eye(10)).max() < 1e-12
    assert np.allclose(u, q1 @ q2.T, atol=1e-8)  # the polar factor is unique for full rank
    # the literal Z (Z^T Z)^(-1/2) is not even orthonormal here
    w, v = np.linalg.eigh(z.T @ z)
    literal = z @ (v @ np.diag(np.abs(w) ** -0.5) @ v.T)
    assert np.abs(literal.T @ literal - np.eye(10)).max() > 1e-6


def test_memberships_beyond_beta_1e30():
    err = np.array([[1e-12, 2e-12], [3.0, 3.0], [1.0, 0.0]])
    for beta in (1e30, 1e100, 1e300):
        m = memberships(err, beta)
        assert np.all(np.isfinite(m))
        assert np.allclose(m[0], [1, 0]) and np.allclose(m[1], [0.5, 0.5]) and np.allclose(m[2], [0, 1])


def test_tied_dictionaries_break_to_lower_index_on_both_backends(backend):
    rng = np.random.default_rng(1)
    base = random_orthonormal(rng, 2, (3, 3, 7, 5))
    twin = Ensemble(tuple(np.concatenate([f[1:2], f[1:2], f[0:1]]) for f in base.factors))  # dictionaries 0 and 1 equal
    x = rng.standard_normal((4, 3, 3, 7, 5)).astype(np.float32)
    for tau, eps in ((30, 0.0), (30, 1e-2)):
        got, ref = backend.encode(x, twin, tau, eps), NumpyBackend().encode(x, twin, tau, eps)
        assert np.array_equal(got.dictionary, ref.dictionary)
        assert np.all(got.dictionary != 1)  # never the second of two equal dictionaries
        assert np.array_equal(got.all_counts[:, 0], got.all_counts[:, 1])
