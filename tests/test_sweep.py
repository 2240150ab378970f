import csv
import json

from sparsebtf.allocation import candidate_cap
from sparsebtf.directions import ring_set
from sparsebtf.formats import write
from sparsebtf.sweep import pareto, sweep
from sparsebtf.synth import SynthSource


def test_sweep_writes_tables_and_picture(tmp_path):
    src = SynthSource("fabric", 10, ring_set("l", [0, 30, 60], [1, 4, 6]), ring_set("v", [0, 45], [1, 5]), seed=1)
    path = write(src, tmp_path / "f.npy")
    res = sweep(path, tmp_path / "out", [16, 32], ["numpy", "opencl"], eps=0.0, train_iterations=[1, 2], samples=1, k=2)
    rows = res["rows"]
    assert [(r["train_iterations"], r["backend"], r["preset"]) for r in rows] == [
        (i, b, p) for i in (1, 2) for b in ("numpy", "opencl") for p in (16, 32)
    ]
    assert all(r["train_s"] > 0 for r in rows)  # each training length is its own timed training job
    from sparsebtf.ensemble import load_ensembles

    e1, e2 = (load_ensembles(tmp_path / "out" / f"ensemble-it{i}.sbens")["Y"] for i in (1, 2))
    assert max(abs(a - b).max() for a, b in zip(e1.factors, e2.factors)) > 1e-3  # the second step moved them
    rows = [r for r in rows if r["train_iterations"] == 1]
    for b in ("numpy", "opencl"):
        r16, r32 = (r for r in rows if r["backend"] == b)
        assert r32["storage_bytes"] > r16["storage_bytes"] and r32["mse"] < r16["mse"]
        assert all(
            r16[k] > 0 for k in ("encode_s", "archive_s", "decode_image_s", "decode_full_s", "train_s", "ingest_s")
        )
    # both backends encode the same coefficients up to float32 rounding, hence the same error up to
    # the few that round to the other side of a quantisation step
    assert abs(rows[0]["mse"] - rows[2]["mse"]) <= 1e-4 * rows[0]["mse"]
    assert len(list(csv.DictReader(open(tmp_path / "out" / "sweep.csv")))) == 8
    assert json.loads((tmp_path / "out" / "sweep.json").read_text())["training_trace"]["Y"]
    assert (tmp_path / "out" / "sweep.png").read_bytes()[:4] == b"\x89PNG"
    curve = res["sparsity"]["numpy-32-it2"]["Y"]
    assert (
        curve["tau"][0] == 0
        and curve["tau"][-1] == candidate_cap(885, 10 * 10 * 11 * 6)
        and curve["mse"][0] >= curve["mse"][-1]
    )


def test_sweep_checks_everything_first(tmp_path):
    """Bad arguments stop a sweep before it ingests or trains anything; by default the working
    store is removed at the end."""
    import pytest

    from sparsebtf.errors import ParameterError

    src = SynthSource("fabric", 10, ring_set("l", [0, 40], [1, 4]), seed=1)
    path = write(src, tmp_path / "f.npy")
    for kw, words in [
        ({"presets": "16,17"}, "preset = 17"),
        ({"backends": "numpy,cuda"}, "backend = 'cuda'"),
        ({"train_iterations": "1,0"}, "max_outer = 0"),
        ({"samples": "x"}, "samples = x"),
        ({"eps": -1.0}, "eps = -1.0"),
        ({"screens": "0,-1"}, "screen = -1"),
    ]:
        args = {"presets": "16", "backends": "numpy", "train_iterations": "1", "samples": 1, **kw}
        with pytest.raises(ParameterError, match=words):
            sweep(path, tmp_path / "bad", **args)
        assert not (tmp_path / "bad").exists()
    sweep(path, tmp_path / "ok", "16", "numpy", 0.0, "1", 1, k=2)
    assert not (tmp_path / "ok" / "store").exists() and (tmp_path / "ok" / "sweep.csv").exists()


def test_pareto_front():
    assert pareto([(1, 5), (2, 3), (3, 4), (0.5, 9), (2, 3)]) == [0, 1, 3, 4]


def test_sweep_compares_screening_levels(tmp_path):
    """``screens``: each level is its own compress job on the same ensemble, in the rows and the
    tables; with K = 2 and the best 1 kept the encode is Algorithm 2's on this small texture."""
    src = SynthSource("brick", 10, ring_set("l", [0, 30, 60], [1, 4, 6]), ring_set("v", [0, 45], [1, 5]), seed=2)
    path = write(src, tmp_path / "b.npy")
    res = sweep(path, tmp_path / "out", [16], ["numpy"], train_iterations=[1], samples=2, k=2, screens="0,1")
    rows = res["rows"]
    assert [r["screen"] for r in rows] == [0, 1] and sorted(res["sparsity"]) == ["numpy-16-it1", "numpy-16-it1-screen1"]
    assert (tmp_path / "out" / "numpy-16-it1-screen1.sbtf").exists()
    assert abs(rows[0]["mse"] - rows[1]["mse"]) <= 1e-6 * rows[0]["mse"]
    assert [r["screen"] for r in csv.DictReader(open(tmp_path / "out" / "sweep.csv"))] == ["0", "1"]
