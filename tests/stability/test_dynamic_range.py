"""Radiance from 1e-6 to 1e5 in one BTF, and values near float16's limits."""

import numpy as np

from sparsebtf.coding import STEP_FRACTION, decode, encode, quantisation_steps
from sparsebtf.ensemble import random_orthonormal

from .conftest import project64

DIMS = (4, 4, 9, 8)


def test_projection_relative_error_over_eleven_decades(backend):
    rng = np.random.default_rng(0)
    ens = random_orthonormal(rng, 2, DIMS)
    x = np.full((2,) + DIMS, 1e-6, np.float32)
    x[0, 1, 2, 3, 4] = 1e5  # a tight specular highlight beside deep shadow
    x[1] = np.exp(rng.uniform(np.log(1e-6), np.log(1e5), DIMS)).astype(np.float32)
    s = backend.project(x, ens)
    for b in range(2):
        for k in range(2):
            ref = project64(x[b], ens, k)
            # float32 products: error relative to the tensor's peak, not to each coefficient
            assert np.abs(s[b, k] - ref).max() <= 1e-6 * np.abs(ref).max()
    enc = backend.encode(x, ens, int(np.prod(DIMS)), 0.0)
    rec = backend.reconstruct(enc.dictionary, enc.counts, enc.locations, enc.values, ens)
    assert np.all(np.isfinite(rec))
    assert np.abs(rec - x).max() <= 1e-6 * 1e5


def test_quantisation_bounds_the_error_per_patch_over_sixty_decades():
    """Each patch's values come back within half its step, the step at most half its smallest
    magnitude, whatever their range (1e-30 .. 1e30), with nothing overflowing."""
    rng = np.random.default_rng(1)
    counts = np.array([50, 50, 50, 50, 2])
    scales = np.array([1e-30, 1e-6, 1e5, 1e30])
    vals = np.concatenate([rng.standard_normal(50) * s for s in scales] + [np.array([3e30, -1e-30])])
    vals = vals.astype(np.float32)
    steps = quantisation_steps(vals, counts)
    assert np.all(np.isfinite(steps)) and np.all(steps > 0)
    loc, back = decode(encode(np.arange(vals.size) % 60, vals, counts, steps), counts, steps, np.arange(5))
    assert np.all(np.isfinite(back))
    order = np.concatenate(
        [np.arange(50 * i, 50 * i + 50)[np.argsort(np.arange(50 * i, 50 * i + 50) % 60)] for i in range(4)]
        + [np.array([200, 201])]
    )
    orig = vals[order].astype(np.float64)
    err = np.abs(back - orig)
    for i in range(4):
        sl = slice(50 * i, 50 * i + 50)
        assert steps[i] <= STEP_FRACTION * np.abs(orig[sl]).min() * (1 + 2**-20)
        assert np.all(err[sl] <= 0.5 * steps[i] + 2**-23 * np.abs(orig[sl]))
    # sixty decades in one patch: the smallest rounds to zero, 2^-40 of the largest at most
    assert steps[4] == np.float32(3e30 * 2.0**-40)
    assert abs(float(back[-2]) - 3e30) <= 0.5 * steps[4] + 2**-23 * 3e30 and abs(float(back[-1])) <= 0.5 * steps[4]


def test_decoded_output_near_float16_limits(tmp_path):
    from sparsebtf.backends import NumpyBackend
    from sparsebtf.compress import Params, compress
    from sparsebtf.decode import Decoder
    from sparsebtf.directions import ring_set
    from sparsebtf.formats.npyfmt import NpySource
    from sparsebtf.store import ingest

    rng = np.random.default_rng(2)
    ls, vs = ring_set("l", [0, 40], [1, 8]), ring_set("v", [0, 40], [1, 7])
    x = np.exp(rng.uniform(np.log(1e-5), np.log(6e4), (4, 4, 9, 8, 3))).astype(np.float32)
    x[0, 0, 0, 0] = 70000.0  # beyond float16's max
    import json

    np.save(tmp_path / "x.npy", x)
    (tmp_path / "x.json").write_text(json.dumps({"light": ls.to_dict(), "view": vs.to_dict()}))
    st = ingest(NpySource(tmp_path / "x.npy"), tmp_path / "st", 4)
    ens = {c: random_orthonormal(rng, 2, DIMS) for c in "YUV"}
    n = int(np.prod(DIMS))
    compress(st, tmp_path / "a.sbtf", ens, Params.make(tau=(n, n, n), eps=0.0), NumpyBackend())
    out = Decoder(tmp_path / "a.sbtf").read_texels(0, 4, 0, 4)
    assert np.all(np.isfinite(out))
    # lossless up to float16: relative to the patch's peak (the scale is per patch and channel)
    assert np.abs(out - x).max() <= 2**-10 * x.max()
