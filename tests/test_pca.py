"""The PCA codec (``--codec pca``, ``--codec auto``): a truncated SVD per RGB channel written as a
DFMF .btf, checked against a float64 SVD, read back by the project's DFMF reader, and chosen by
measurement in ``auto``."""

import json
import subprocess
import sys

import numpy as np
import pytest

from sparsebtf.compress import _valid_mask
from sparsebtf.decode import FactorDecoder, open_decoder
from sparsebtf.directions import ring_set
from sparsebtf.errors import ParameterError
from sparsebtf.formats import open_source, write
from sparsebtf.formats.dfmf import DFMFSource
from sparsebtf.metrics import linear_mse
from sparsebtf.pca import choose_counts, compress_pca, subspace, texel_rows
from sparsebtf.pipeline import run
from sparsebtf.spec import Job
from sparsebtf.store import BTFStore, ingest
from sparsebtf.synth import SynthSource

LIGHT, VIEW = ring_set("l", [0, 30, 60], [1, 4, 6]), ring_set("v", [0, 45], [1, 5])


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    """13 x 11 leather texels (not a multiple of the 4-texel patch), 11 x 6 directions."""
    d = tmp_path_factory.mktemp("pca")
    st = ingest(SynthSource("leather", (13, 11), LIGHT, VIEW, seed=2), d / "st", 4)
    yield st
    st.close()


def _matrix(st: BTFStore, scale: float = 1.0) -> np.ndarray:
    """(3, T, A) float64: each RGB channel's texel x (light, view) matrix, texels in y * W + x order."""
    m = st.meta
    out = np.zeros((3, m.height * m.width, m.n_light * m.n_view))
    for idx, rows in texel_rows(st, _valid_mask(st), 4):
        out[:, idx] = rows * scale
    return out


def _reference_mse(x: np.ndarray, counts) -> float:
    """float64 SVD truncated to ``counts`` per channel: the exact optimum the codec approximates."""
    sq = 0.0
    for c, k in enumerate(counts):
        s = np.linalg.svd(x[c], compute_uv=False)
        sq += float((s[k:] ** 2).sum())
    return sq / x.size


def test_subspace_matches_the_svd(store):
    x = _matrix(store)
    sub = subspace(store, 6)
    for c in range(3):
        s = np.linalg.svd(x[c], compute_uv=False)
        np.testing.assert_allclose(sub.energy[c][:6], s[:6] ** 2, rtol=1e-8)
        b = sub.basis[c]
        np.testing.assert_allclose(b.T @ b, np.eye(b.shape[1]), atol=1e-12)
        # the tail is summed, not subtracted: it equals the float64 SVD's discarded energy
        assert sub.tail((6, 6, 6)) == pytest.approx(_reference_mse(x, (6, 6, 6)) * x.size, rel=1e-7)


def test_budget_mode_is_near_optimal_and_reads_back(store, tmp_path):
    m = store.meta
    T, A = m.height * m.width, m.n_light * m.n_view
    budget = 9 * 2 * (T + A + 1)
    res = compress_pca(store, tmp_path / "p.btf", budget_bytes=budget)
    assert sum(res.counts) == 9 and res.factor_bytes <= budget and res.scalar == (2, 2, 2)
    # components go where the energy is: the best split of 9 beats the equal one
    x = _matrix(store)
    best = min(_reference_mse(x, (a, b, 9 - a - b)) for a in range(1, 8) for b in range(1, 9 - a) if 9 - a - b >= 1)
    assert _reference_mse(x, res.counts) == pytest.approx(best, rel=1e-9)
    assert _reference_mse(x, res.counts) <= _reference_mse(x, (3, 3, 3))
    # measured on the written file (float16 factors, clamped): close to the float64 optimum
    assert res.measured_mse == pytest.approx(_reference_mse(x, res.counts), rel=0.02)
    # the project's DFMF reader reads the file the codec wrote, sample for sample as the decoder
    src, dec = DFMFSource(tmp_path / "p.btf"), FactorDecoder(tmp_path / "p.btf")
    assert (src.meta.height, src.meta.width, src.meta.n_light, src.meta.n_view) == (13, 11, 11, 6)
    assert [ch.k for ch in src._channels] == list(res.counts)
    np.testing.assert_array_equal(src.angular_image(3, 2), dec.angular_image(3, 2))
    t = src.read_texels(0, 13, 0, 11)  # (H, W, L, V, 3)
    np.testing.assert_allclose(dec.texel(5, 7), t[5, 7], rtol=1e-6)
    ref = store.read_texels(0, 13, 0, 11)
    assert float(((t.astype(np.float64) - ref) ** 2).mean()) == pytest.approx(res.measured_mse, rel=1e-6)
    assert linear_mse(dec, store) == pytest.approx(res.measured_mse, rel=1e-12)


def test_target_mode_is_the_smallest_that_meets_it(store, tmp_path):
    x = _matrix(store)
    target = _reference_mse(x, (4, 2, 2)) * 1.001
    res = compress_pca(store, tmp_path / "t.btf", target_mse=target)
    assert res.target_met and res.measured_mse <= target
    sub = subspace(store, sum(res.counts))
    fewer = choose_counts(sub, (1, 1, 1), budget_bytes=sum(res.counts) - 1)
    assert sub.tail(fewer) / x.size > target  # one component less would miss it


@pytest.mark.parametrize("scale", [1e6, 1e-7])
def test_extreme_ranges_switch_to_float32(tmp_path, scale):
    """HDR peaks past float16's range and very dark materials keep their relative accuracy."""
    src = SynthSource("leather", 8, LIGHT, VIEW, seed=4)
    base = ingest(src, tmp_path / "base", 4)
    scaled = write(_Scaled(src, scale), tmp_path / "s.npy")
    st = ingest(open_source(scaled), tmp_path / "st", 4)
    budget = 6 * 4 * (64 + 66 + 1)
    a = compress_pca(base, tmp_path / "a.btf", budget_bytes=budget)
    b = compress_pca(st, tmp_path / "b.btf", budget_bytes=budget)
    assert b.scalar == (4, 4, 4) and a.scalar == (2, 2, 2)
    assert sum(b.counts) == 6 and sum(a.counts) == 12  # float32 factors cost twice as much
    x = _matrix(base)
    # float32 factors: only clamping the negative ringing moves it off the float64 optimum (downwards)
    assert b.measured_mse / scale**2 == pytest.approx(_reference_mse(x, b.counts), rel=0.01)
    assert a.measured_mse == pytest.approx(_reference_mse(x, a.counts), rel=0.05)
    base.close()
    st.close()


class _Scaled:
    """A source with every sample multiplied by ``scale``."""

    def __init__(self, src, scale):
        self.src, self.scale, self.meta, self.name = src, scale, src.meta, "scaled"

    def read_texels(self, *box):
        return (self.src.read_texels(*box).astype(np.float64) * self.scale).astype(np.float32)

    def angular_image(self, light, view):
        return (self.src.angular_image(light, view).astype(np.float64) * self.scale).astype(np.float32)

    def close(self):
        pass


def test_too_small_a_budget_is_refused(store, tmp_path):
    with pytest.raises(ParameterError, match="one component per RGB channel"):
        compress_pca(store, tmp_path / "x.btf", budget_bytes=100)


def test_codec_auto_keeps_the_lower_measured_error(store, tmp_path):
    paths = {"inputs": [str(store.path)], "output": str(tmp_path / "out"), "report": str(tmp_path / "r.json")}
    common = {"tau": [30, 6, 6], "patch": 4, "dictionaries": 2, "samples": 3, "max_outer": 1, "max_inner": 1}
    res = run(Job.from_json({**paths, **common, "codec": "auto", "backend": "numpy"}))
    figures = res.codecs
    assert {"sparsebtf", "pca"} <= set(figures)
    winner = min(("sparsebtf", "pca"), key=lambda c: figures[c]["mse"])
    assert figures["chosen"] == winner
    dec = open_decoder(tmp_path / "out")
    assert isinstance(dec, FactorDecoder) == (winner == "pca")
    assert linear_mse(dec, store) == pytest.approx(figures[winner]["mse"], rel=1e-9)
    rep = json.loads((tmp_path / "r.json").read_text())
    assert rep["codecs"]["chosen"] == winner and rep["mse"] == pytest.approx(figures[winner]["mse"], rel=1e-9)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out", "r.json", "r.png"]  # the other one is gone


def test_codec_pca_through_the_cli(tmp_path):
    path = write(SynthSource("fabric", 12, LIGHT, VIEW, seed=5), tmp_path / "m.npy")

    def cli(*args):
        p = subprocess.run([sys.executable, "-m", "sparsebtf.cli", *args], capture_output=True, text=True, timeout=300)
        assert p.returncode == 0 and "Traceback" not in p.stderr, p.stderr
        return json.loads(p.stdout)

    out = cli("compress", str(path), "-o", str(tmp_path / "m.btf"), "--codec", "pca", "--patch", "4",
              "--bits-per-texel", "100", "--report", str(tmp_path / "r.json"), "--json")  # fmt: skip
    assert out["codec"] == "pca" and out["storage"]["payload_bytes"] <= 100 * 144 / 8
    rep = json.loads((tmp_path / "r.json").read_text())
    assert rep["codec"]["codec"] == "pca" and rep["mse"] == pytest.approx(rep["codec"]["measured_mse"], rel=1e-9)
    info = cli("info", str(tmp_path / "m.btf"), "--json")
    assert info["codec"].startswith("pca") and sum(ch["components"] for ch in info["channels"].values()) >= 3
    img = cli("decompress", str(tmp_path / "m.btf"), "--light", "2", "--view", "1", "-o", str(tmp_path / "i.npy"),
              "--json")  # fmt: skip
    assert img["shape"] == [12, 12, 3]
    np.testing.assert_array_equal(np.load(tmp_path / "i.npy"), FactorDecoder(tmp_path / "m.btf").angular_image(2, 1))


@pytest.mark.parametrize(
    "options, words",
    [
        ({"codec": "pca", "normalise": True}, "normalise = on: applies to codec sparsebtf or auto"),
        ({"codec": "pca", "allocate": "patch"}, "allocate = patch: applies to codec sparsebtf or auto"),
        ({"codec": "auto", "target_pu2_psnr": 30}, "not available with codec auto"),
        ({"codec": "zip"}, "codec = 'zip': must be one of sparsebtf, pca, auto"),
    ],
)
def test_codec_options_refused(options, words):
    with pytest.raises(ParameterError, match=words):
        Job.from_json({"inputs": ["m.btf"], "output": "m.sbtf", **options})


def test_scale_values_never_overflow_float16(tmp_path):
    """A column's norm can pass float16's range while every stored factor fits in it (many
    texels): the informative scale value is clipped, and the file reads back exactly."""
    from sparsebtf.formats.dfmf import write_factors

    m = SynthSource("leather", (100, 100), LIGHT, VIEW, seed=1).meta
    u = np.full((m.n_view * m.n_light, 1), 0.5)
    sxv = np.full((m.height * m.width, 1), 1000.0)  # norm 1e5 > 65504
    src = DFMFSource(write_factors(tmp_path / "f.btf", m, [(u, sxv, 2)] * 3))
    assert float(src.angular_image(1, 1)[7, 3, 0]) == 500.0


def test_a_preset_below_one_component_gets_the_smallest_file(tmp_path):
    """A preset's coefficient storage is not a budget the user set: on a small texture where it
    cannot buy one component per channel, --codec pca writes the smallest file it can (an
    explicit budget that small is still refused)."""
    from sparsebtf.archive import coefficient_bytes
    from sparsebtf.directions import builtin
    from sparsebtf.pca import smallest_budget
    from sparsebtf.pipeline import pca_budget

    btf = write(SynthSource("brick", 10, builtin("ubo2003"), seed=2), tmp_path / "b.btf")
    st = ingest(open_source(btf), tmp_path / "st", 10)
    job = Job.from_json({"inputs": [str(btf)], "output": str(tmp_path / "b-pca.btf"), "codec": "pca", "preset": 16})
    assert coefficient_bytes(st.n_patches, (10, 10, 81, 81), job.tau_resolved) < smallest_budget(st)
    assert pca_budget(job, st) == (smallest_budget(st), None)
    res = run(job)
    assert res.pca.counts == (1, 1, 1) and np.isfinite(res.pca.measured_mse)
    with pytest.raises(ParameterError, match="needs one component per RGB channel"):
        run(Job.from_json({**job.to_json(), "preset": None, "budget_bytes": smallest_budget(st) - 1}))
    st.close()
