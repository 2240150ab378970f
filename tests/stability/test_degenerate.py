"""Degenerate data and parameters, numpy and OpenCL alike."""

import numpy as np
import pytest

from sparsebtf.backends import NumpyBackend
from sparsebtf.ensemble import random_orthonormal
from sparsebtf.train import TrainConfig, train

DIMS = (3, 3, 7, 5)
N = int(np.prod(DIMS))


@pytest.fixture
def ens():
    return random_orthonormal(np.random.default_rng(3), 3, DIMS)


def data():
    rng = np.random.default_rng(4)
    x = np.zeros((6,) + DIMS, np.float32)
    x[1] = 0.7  # constant patch
    x[2, 1, 1, 3, 2] = 1e3  # a single bright sample
    x[3, :, :, 2, :] = 50.0  # one angular image saturated
    x[4] = rng.random(DIMS)
    x[5] = x[4]  # identical to the previous one
    return x


@pytest.mark.parametrize("tau,eps", [(1, 0.0), (N, 0.0), (20, 0.0), (20, 1e-3), (20, 1e9)])
def test_degenerate_points_agree_with_numpy(backend, ens, tau, eps):
    x = data()
    got, ref = backend.encode(x, ens, tau, eps), NumpyBackend().encode(x, ens, tau, eps)
    assert np.array_equal(got.counts, ref.counts) and np.array_equal(got.dictionary, ref.dictionary)
    assert np.array_equal(got.locations, ref.locations)
    np.testing.assert_allclose(got.values, ref.values, rtol=1e-4, atol=1e-6)
    assert got.counts[0] == 0  # all-zero patch: nothing to keep
    if eps >= 1e9:
        assert np.all(got.counts == 0)  # eps above the data's energy
    if eps == 0.0:
        assert np.all(got.counts[1:] == tau)  # eps = 0 keeps tau
    assert np.array_equal(got.counts[4], got.counts[5]) and got.dictionary[4] == got.dictionary[5]
    rec = backend.reconstruct(got.dictionary, got.counts, got.locations, got.values, ens)
    assert np.all(np.isfinite(rec))
    if tau == N:
        assert np.abs(rec - x).max() <= 1e-5 * 1e3


def test_single_dictionary(backend):
    ens = random_orthonormal(np.random.default_rng(5), 1, DIMS)
    enc = backend.encode(data(), ens, 10, 0.0)
    assert np.all(enc.dictionary == 0)


def test_training_with_fewer_points_than_dimensions_and_duplicates():
    x = data()[[1, 4, 4, 5]]  # 4 points, 315 dimensions, duplicates
    res = train(x, TrainConfig(k=3, sparsity=5, max_outer=8, seed=0))
    assert res.ensemble.orthonormality_error() < 1e-6
    assert np.all(np.isfinite(res.memberships)) and np.allclose(res.memberships.sum(1), 1)
    labels = res.memberships.argmax(1)
    assert labels[1] == labels[2] == labels[3]  # identical points share a dictionary
    assert all(np.isfinite(r["objective"]) for r in res.trace)
