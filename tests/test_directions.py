import numpy as np
import pytest

from sparsebtf.directions import DirectionSet, builtin, coincident, ring_set, unit_vectors
from sparsebtf.errors import ParameterError


def test_ubo2014_rings():
    ds = builtin("ubo2014")
    assert len(ds) == 151
    thetas, counts = np.unique(ds.theta_deg, return_counts=True)
    assert thetas.tolist() == [0, 11, 23.5, 30, 37.5, 45, 52.5, 60, 67.5, 75]
    assert counts.tolist() == [1, 6, 12, 12, 12, 18, 18, 24, 24, 24]


def test_ubo2003_rings():
    ds = builtin("ubo2003")
    assert len(ds) == 81
    assert np.unique(ds.theta_deg, return_counts=True)[1].tolist() == [1, 6, 12, 18, 20, 24]


@pytest.mark.parametrize("method", ["nearest", "bilinear", "gaussian"])
def test_weights_exact_at_samples(method):
    ds = builtin("ubo2014")
    for i in (0, 5, 77, 150):
        idx, w = ds.weights(ds.theta_deg[i], ds.phi_deg[i], method)
        assert idx[0, 0] == i and w[0, 0] == 1.0 and np.all(w[0, 1:] == 0)


@pytest.mark.parametrize("method", ["bilinear", "gaussian"])
def test_weights_sum_to_one_and_extremes(method):
    ds = builtin("ubo2014")
    # pole with any phi, the +-180 seam, and grazing below the last ring
    for theta, phi in [(0.0, 123.0), (23.5, 179.999), (23.5, -180.0), (89.0, 7.0), (5.0, 0.0)]:
        idx, w = ds.weights(theta, phi, method)
        assert np.isclose(w.sum(), 1.0) and np.all(w >= 0)

    # phi = 180 and phi = -180 are the same direction
    def dense(theta, phi):
        idx, w = ds.weights(theta, phi, method)
        out = np.zeros(len(ds))
        np.add.at(out, idx[0], w[0])
        return out

    for theta in (37.5, 41.0):
        assert np.allclose(dense(theta, 180.0), dense(theta, -180.0), atol=1e-9)
    # the pole is reached from every azimuth alike
    assert ds.weights(0.0, 10.0, method)[0][0, 0] == ds.weights(0.0, -170.0, method)[0][0, 0] == 0
    # below the last ring the neighbours are on the last ring
    idx, _ = ds.weights(88.0, 0.0, method)
    assert np.all(ds.theta_deg[idx[0]] == 75)


def test_bad_sets():
    with pytest.raises(ParameterError, match="theta"):
        DirectionSet("x", np.array([0, 95.0]), np.array([0, 0.0]))
    with pytest.raises(ParameterError, match=r"2 ring angles and 3 counts \[1, 5, 7\]"):
        ring_set("r", [0, 40], [1, 5, 7])
    with pytest.raises(ParameterError, match="a count of 1 or more"):
        ring_set("r", [0, 40], [1, 0])
    with pytest.raises(ParameterError, match="unknown direction set"):
        builtin("nope")
    with pytest.raises(ParameterError, match="interp = .cubic.: must be one of"):
        builtin("ubo2003").weights(0, 0, "cubic")


def test_two_samples_of_one_direction_are_refused():
    """Gaussian weights would divide by the set's spacing, zero, and images named by angle would
    overwrite each other."""
    with pytest.raises(
        ParameterError, match=r"directions 0 \(theta 30, phi 0\) and 3 \(theta 30, phi 0\) are the same"
    ):
        ring_set("twice", [30, 30], [3, 3])
    with pytest.raises(ParameterError, match=r"directions 1 .* and 2 \(theta 40, phi 360\)"):
        DirectionSet("wrap", np.array([0.0, 40.0, 40.0]), np.array([0.0, 0.0, 360.0]))
    # Found across the chunks the check is made in, and not among distinct directions.
    rng = np.random.default_rng(0)
    theta, phi = rng.uniform(0, 90, 1500), rng.uniform(-180, 180, 1500)
    assert coincident(unit_vectors(theta, phi), rows=256) is None
    v = unit_vectors(np.append(theta, [theta[700], theta[3]]), np.append(phi, [phi[700], phi[3] + 360]))
    assert coincident(v, rows=256) == (3, 1501)
    assert coincident(v[4:], rows=256) == (696, 1496)
    dense = DirectionSet("dense", theta, phi)
    # The spacing, a block of rows at a time, is the mean great-circle distance to the nearest other.
    d = np.arccos(np.clip(dense.vectors @ dense.vectors.T, -1, 1))
    np.fill_diagonal(d, np.inf)
    assert np.isclose(dense.spacing_rad(), d.min(axis=1).mean(), rtol=1e-6)
    with pytest.raises(ParameterError, match="16385 directions, more than the 16384 a set may hold"):
        DirectionSet("huge", np.zeros(16385), np.zeros(16385))
