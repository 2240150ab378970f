"""Streaming Algorithm 1: points read from disk a batch at a time give the full-batch result;
a training run SIGKILLed mid-way resumes from its checkpoint to the same ensemble; the sample
is drawn per material when asked."""

import os
import signal
import subprocess
import sys
import time

import numpy as np

from sparsebtf.directions import ring_set
from sparsebtf.ensemble import load_ensembles, random_orthonormal
from sparsebtf.formats import write
from sparsebtf.store import ingest
from sparsebtf.synth import SynthSource
from sparsebtf.train import TrainConfig, sample_indices, train
from sparsebtf.trainset import PointFile, write_points


def _points(n: int = 9) -> np.ndarray:
    """Points drawn from two dictionaries with a few large coefficients each, plus noise."""
    rng = np.random.default_rng(5)
    true = random_orthonormal(rng, 2, (3, 3, 5, 5))
    from sparsebtf.backends.numpy_backend import mode_products

    pts = []
    for i in range(n):
        s = rng.standard_normal((3, 3, 5, 5)).astype(np.float32) * 0.05
        s.reshape(-1)[rng.choice(225, 6, replace=False)] += rng.standard_normal(6).astype(np.float32) * 3
        pts.append(mode_products(s[None], tuple(f[i % 2] for f in true.factors), transpose=False)[0])
    return np.stack(pts).astype(np.float32)


def test_streamed_batches_equal_the_full_batch(tmp_path):
    pts = _points()
    (path,) = write_points([tmp_path / "y.npy"], len(pts), pts.shape[1:], lambda i: pts[i][None])
    cfg = dict(k=3, sparsity=8, max_outer=4, max_inner=2, seed=2)
    full = train(pts, TrainConfig(**cfg))  # every point in one batch
    for init in ("hosvd", "random"):
        full = train(pts, TrainConfig(init=init, **cfg))
        files = PointFile(path)
        streamed = train(files, TrainConfig(init=init, batch=2, **cfg))  # 5 batches per update, from disk
        files.close()
        assert len(streamed.trace) == len(full.trace) >= 4
        for a, b in zip(streamed.ensemble.factors, full.ensemble.factors):
            np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-6 * np.abs(b).max())
        np.testing.assert_allclose(streamed.memberships, full.memberships, rtol=1e-6, atol=1e-9)
        np.testing.assert_allclose(
            [r["objective"] for r in streamed.trace], [r["objective"] for r in full.trace], rtol=1e-6
        )


def test_checkpointed_training_resumes_to_the_same_result(tmp_path):
    """In process: a run stopped by a raising check after 3 updates, resumed from its
    checkpoint, ends with exactly the ensemble of a run never stopped."""
    pts = _points()
    cfg = TrainConfig(k=2, sparsity=8, max_outer=5, max_inner=2, seed=3, batch=4)
    whole = train(pts, cfg)
    calls = []

    def stop_late():
        calls.append(1)
        if len(calls) == 3 * 3 + 1:  # 3 batches per update: inside the fourth update
            raise InterruptedError("killed")

    ck = tmp_path / "t.npz"
    try:
        train(pts, cfg, check=stop_late, checkpoint=ck)
        raise AssertionError("the check did not stop it")
    except InterruptedError:
        pass
    resumed = train(pts, cfg, checkpoint=ck)
    assert [r["iteration"] for r in resumed.trace] == [r["iteration"] for r in whole.trace]
    assert all(np.array_equal(a, b) for a, b in zip(resumed.ensemble.factors, whole.ensemble.factors))
    assert np.array_equal(resumed.memberships, whole.memberships) and resumed.stopped == whole.stopped


def test_training_killed_by_sigkill_resumes(tmp_path):
    """`sparsebtf train --checkpoint` SIGKILLed once a channel has checkpointed an update: the
    same command resumes and writes the ensemble an uninterrupted run writes, byte for byte."""
    btf = write(SynthSource("leather", 20, ring_set("l", [0, 40], [1, 6]), seed=4), tmp_path / "m.btf")
    args = ["train", str(btf), "--dictionaries", "3", "--samples", "4", "--max-outer", "6", "--max-inner", "2"]
    args += ["--normalise", "off", "--domain", "linear", "--backend", "numpy", "--json"]

    def cmd(out, ck):
        return [sys.executable, "-m", "sparsebtf.cli", *args, "-o", str(out), "--checkpoint", str(ck)]

    subprocess.run(cmd(tmp_path / "whole.sbens", tmp_path / "ck-whole"), check=True, capture_output=True)
    assert not (tmp_path / "ck-whole").exists()  # removed on success
    ck = tmp_path / "ck"
    p = subprocess.Popen(cmd(tmp_path / "resumed.sbens", ck), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 120
    while time.time() < deadline and not (ck / "train-U.npz").exists():
        time.sleep(0.01)
    os.kill(p.pid, signal.SIGKILL)
    p.wait()
    assert (ck / "train-Y.npz").exists() and not (tmp_path / "resumed.sbens").exists()
    r = subprocess.run(cmd(tmp_path / "resumed.sbens", ck), capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    a, b = load_ensembles(tmp_path / "whole.sbens"), load_ensembles(tmp_path / "resumed.sbens")
    assert all(np.array_equal(x, y) for c in "YUV" for x, y in zip(a[c].factors, b[c].factors))
    other = cmd(tmp_path / "x.sbens", tmp_path / "ck2")
    p = subprocess.Popen(other, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    while p.poll() is None and not (tmp_path / "ck2" / "train-Y.npz").exists():
        time.sleep(0.01)
    os.kill(p.pid, signal.SIGKILL)
    p.wait()
    assert (tmp_path / "ck2" / "train-Y.npz").exists()
    k = other.index("--dictionaries")
    r = subprocess.run([*other[: k + 1], "4", *other[k + 2 :]], capture_output=True, text=True)
    assert r.returncode == 2 and "made by a different command (dictionaries = 3, now 4)" in r.stderr, r.stderr
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "keep.txt").write_text("mine")
    r = subprocess.run(cmd(tmp_path / "x.sbens", tmp_path / "other"), capture_output=True, text=True)
    assert r.returncode == 2 and "not a sparsebtf checkpoint" in r.stderr and "Traceback" not in r.stderr
    assert (tmp_path / "other" / "keep.txt").read_text() == "mine"


def test_samples_per_material(tmp_path):
    ds = ring_set("l", [0, 40], [1, 3])
    stores = [ingest(SynthSource(m, 12, ds, ds, seed=1), tmp_path / m, 4) for m in ("fabric", "metal", "leather")]
    picks = sample_indices(stores, 100, seed=0, per_store=2)
    assert [si for si, _ in picks] == [0, 0, 1, 1, 2, 2]
    assert all(0 <= p < 9 for _, p in picks) and len(set(picks)) == 6
    assert sample_indices(stores, 100, seed=0, per_store=50) == [(s, p) for s in range(3) for p in range(9)]
    assert len(sample_indices(stores, 5, seed=0)) == 5
    for st in stores:
        st.close()


def train_cli(tmp_path, material: str, *flags: str) -> subprocess.CompletedProcess:
    """`sparsebtf train` on a 10 x 10 synthetic material (7 x 7 directions), fixed settings."""
    btf = write(SynthSource(material, 10, ring_set("l", [0, 40], [1, 6]), seed=4), tmp_path / "m.btf")
    args = ["train", str(btf), "-o", str(tmp_path / "e.sbens"), "--dictionaries", "2"]
    args += ["--normalise", "off", "--domain", "linear", *flags]
    return subprocess.run([sys.executable, "-m", "sparsebtf.cli", *args], capture_output=True, text=True)


def test_a_budget_too_small_for_one_update_keeps_the_start(tmp_path):
    """The budget covers sampling and training; when it ends before any update finishes, the CLI
    says so (it used to fail formatting a missing objective) and writes the starting dictionaries."""
    r = train_cli(tmp_path, "leather", "--time-budget", "0.001", "--samples", "2")
    assert r.returncode == 0, r.stderr
    assert r.stdout.count("no update finished within the time budget") == 3, r.stdout
    assert load_ensembles(tmp_path / "e.sbens")["Y"].k == 2


def test_train_report_has_the_trace(tmp_path):
    """`train --report` writes each channel's trace (objective against seconds), the trial behind
    its auto base (recorded in the ensemble as chosen), and a plot."""
    import json

    from sparsebtf.ensemble import ensemble_settings

    flags = ["--report", str(tmp_path / "t.json"), "--samples", "1", "--max-outer", "3", "--max-inner", "1"]
    r = train_cli(tmp_path, "fabric", *flags)
    assert r.returncode == 0, r.stderr
    rep = json.loads((tmp_path / "t.json").read_text())
    assert rep["info"]["Y"] == {"k": 2, "dims": [10, 10, 7, 7]}
    for c in "YUV":
        trace = rep["training_trace"][c]["trace"]
        assert 1 <= len(trace) <= 3 and rep["training_trace"][c]["stopped"] in ("binary", "max_outer")
        assert all(b["elapsed"] >= a["elapsed"] for a, b in zip(trace, trace[1:]))
    trial, chosen = rep["settings"]["trial"], rep["settings"]["chosen"]
    assert [r["base"] for r in trial] == [0, 1, 3] and chosen["base"] == min(trial, key=lambda r: r["mse"])["base"]
    assert ensemble_settings(tmp_path / "e.sbens") == {k: v for k, v in chosen.items() if k != "base" or v}
    assert "auto: best mse on 1 sampled patch at equal storage: linear/off " in r.stdout  # its one patch
    assert (tmp_path / "t.png").read_bytes()[:4] == b"\x89PNG"


def test_training_memory_is_set_by_the_batch(tmp_path):
    """Python allocations while training from disk in batches of 4 (tracemalloc sees numpy's):
    eight times the points, about the same peak."""
    import tracemalloc

    rng = np.random.default_rng(8)
    dims = (6, 6, 20, 20)  # 56 KiB a point
    peaks = []
    for n in (8, 64):
        pts = rng.standard_normal((n, *dims)).astype(np.float32)
        (path,) = write_points([tmp_path / f"p{n}.npy"], n, dims, lambda i, pts=pts: pts[i][None])
        files = PointFile(path)
        cfg = TrainConfig(k=2, sparsity=20, max_outer=2, max_inner=1, init="hosvd", batch=4)
        tracemalloc.start()
        train(files, cfg)
        peaks.append(tracemalloc.get_traced_memory()[1])
        tracemalloc.stop()
        files.close()
    assert peaks[1] < 1.3 * peaks[0], peaks
    assert peaks[1] < 0.5 * 64 * 14400 * 4, peaks  # under half the 64 points themselves (3.7 MB)


def test_point_file_reads_into_the_buffer_it_is_given(tmp_path):
    """Each update reads every batch into one buffer (fresh pages are slow): the values of each
    range, the last one short, in the memory given; a buffer that does not fit is not used."""
    pts = np.arange(5 * 2 * 2 * 3 * 3, dtype=np.float32).reshape(5, 2, 2, 3, 3)
    (path,) = write_points([tmp_path / "p.npy"], 5, (2, 2, 3, 3), lambda i: pts[i : i + 1])
    f = PointFile(path)
    buf = f.read(0, 2)
    for first in (2, 4):
        got = f.read(first, 2, buf)
        assert np.shares_memory(got, buf) and np.array_equal(got, pts[first : first + 2])
    wrong = np.zeros((2, 2, 2, 3, 4), np.float32)
    got = f.read(1, 2, wrong)
    assert not np.shares_memory(got, wrong) and np.array_equal(got, pts[1:3])
