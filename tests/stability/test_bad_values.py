"""NaN, Inf and negative radiance are rejected with their location; nothing yields NaN silently."""

import json

import numpy as np
import pytest

from sparsebtf.directions import ring_set
from sparsebtf.errors import InvalidDataError
from sparsebtf.formats import open_source
from sparsebtf.formats.images import write_exr
from sparsebtf.store import ingest


@pytest.mark.parametrize(
    "value,word", [(np.nan, "non-finite"), (np.inf, "non-finite"), (-np.inf, "non-finite"), (-1e-3, "negative")]
)
def test_npy_bad_values_located(tmp_path, value, word):
    ls, vs = ring_set("l", [0, 40], [1, 3]), ring_set("v", [0], [1])
    a = np.ones((5, 6, 4, 1, 3), np.float32)
    a[4, 5, 3, 0, 2] = value
    np.save(tmp_path / "x.npy", a)
    (tmp_path / "x.json").write_text(json.dumps({"light": ls.to_dict(), "view": vs.to_dict()}))
    with pytest.raises(InvalidDataError, match=rf"{word} .*light 3, view 0.*y 4, x 5.*channel B"):
        ingest(open_source(tmp_path / "x.npy"), tmp_path / "st", 4)


def test_exr_bad_values_located(tmp_path):
    from sparsebtf.btf import BTFMeta
    from sparsebtf.formats.images import image_name

    ls, vs = ring_set("l", [0, 40], [1, 3]), ring_set("v", [0], [1])
    meta = BTFMeta(3, 4, ls, vs)
    for l in range(4):
        img = np.ones((3, 4, 3), np.float32)
        if l == 2:
            img[1, 3, 0] = np.nan
        write_exr(tmp_path / image_name(meta, l, 0, "exr"), img)
    src = open_source(tmp_path)
    with pytest.raises(InvalidDataError, match=r"non-finite .*light 2, view 0.*y 1, x 3.*channel R"):
        src.angular_image(2, 0)


def test_nothing_downstream_makes_nan(tmp_path):
    """All-zero and constant inputs through compress, decode and report stay finite."""
    from sparsebtf.backends import NumpyBackend
    from sparsebtf.compress import Params, compress
    from sparsebtf.decode import Decoder
    from sparsebtf.ensemble import random_orthonormal
    from sparsebtf.metrics import evaluate

    ls, vs = ring_set("l", [0, 40], [1, 3]), ring_set("v", [0], [1])
    a = np.zeros((8, 8, 4, 1, 3), np.float32)
    a[4:, 4:] = 0.25
    np.save(tmp_path / "z.npy", a)
    (tmp_path / "z.json").write_text(json.dumps({"light": ls.to_dict(), "view": vs.to_dict()}))
    st = ingest(open_source(tmp_path / "z.npy"), tmp_path / "st", 4)
    ens = {c: random_orthonormal(np.random.default_rng(0), 2, (4, 4, 4, 1)) for c in "YUV"}
    compress(st, tmp_path / "a.sbtf", ens, Params.make(tau=(5, 2, 2), eps=1e-9, normalise=True), NumpyBackend())
    dec = Decoder(tmp_path / "a.sbtf")
    assert np.all(np.isfinite(dec.read_texels(0, 8, 0, 8)))
    assert np.all(np.isfinite(dec.interpolated_image(20, 10, 0, 0, "gaussian")))
    rep = evaluate(dec, st, pca=True)
    assert all(np.isfinite(rep[k]) or rep[k] == np.inf for k in ("mse", "psnr", "pu2_psnr", "log_mse"))
