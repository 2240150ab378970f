"""The Dask executor against a real cluster on 127.0.0.1: a ``dask scheduler`` and ``dask worker``
processes (tests/cluster_helpers.py). Archives and ensembles must be byte-identical to a local
run; a worker killed mid-job costs nothing; a lost scheduler fails the job by name and a rerun
resumes from its checkpoint."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import httpx
import numpy as np
import pytest

from sparsebtf.cluster import HANDSHAKE_PAUSES, ClusterError, DaskExecutor
from sparsebtf.compress import Params, encode_store
from sparsebtf.ensemble import random_orthonormal
from sparsebtf.store import BTFStore
from sparsebtf.train import TrainConfig, train
from sparsebtf.trainset import PointArray, PointFile, write_points

from .cluster_helpers import Cluster
from .service_helpers import Service, upload, wait_job

#: A small job with one patch per batch: 36 encode tasks.
OPTIONS = ["--preset", "16", "-K", "4", "--samples", "6", "--max-outer", "1", "--batch", "1", "--backend", "numpy"]


def cli(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    res = subprocess.run([sys.executable, "-m", "sparsebtf.cli", *args], capture_output=True, text=True, timeout=600)
    if check and res.returncode != 0:
        raise AssertionError(res.stderr)
    return res


@pytest.fixture(scope="module")
def material(tmp_path_factory) -> dict[str, Path]:
    """A 60 x 60 fabric and its archive from a local run (the reference every cluster run matches)."""
    d = tmp_path_factory.mktemp("material")
    cli("synth", str(d / "m.npy"), "--material", "fabric", "--size", "60", "--sampling", "rings:20/60:8/8")
    cli("convert", str(d / "m.npy"), str(d / "m.btf"))  # one file, as the service takes it
    cli("compress", str(d / "m.btf"), "-o", str(d / "local.sbtf"), *OPTIONS)
    return {"input": d / "m.btf", "archive": d / "local.sbtf", "dir": d}


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    """A scheduler and two workers, started in a folder of their own."""
    d = tmp_path_factory.mktemp("cluster")
    (d / "elsewhere").mkdir()
    cl = Cluster(d, workers=2, cwd=d / "elsewhere").start()
    yield cl
    cl.stop()


def test_compress_on_the_cluster_is_byte_identical(material, cluster, tmp_path):
    out = tmp_path / "dask.sbtf"
    res = cli("compress", str(material["input"]), "-o", str(out), *OPTIONS, "--scheduler", cluster.address)
    assert f"on Dask {cluster.address} (2 workers" in res.stdout
    assert "read by the workers from a shared filesystem" in res.stdout
    assert out.read_bytes() == material["archive"].read_bytes()


def test_a_shared_base_reaches_the_workers(material, cluster, tmp_path):
    """With a shared angular base the workers still read the store themselves, less the base the
    job sends them: the archive is byte-identical to a local run's."""
    from sparsebtf.archive import Archive

    fixed = ["--base", "1", "--normalise", "off", "--domain", "linear"]
    local, far = tmp_path / "local.sbtf", tmp_path / "far.sbtf"
    cli("compress", str(material["input"]), "-o", str(local), *OPTIONS, *fixed)
    res = cli("compress", str(material["input"]), "-o", str(far), *OPTIONS, *fixed, "--scheduler", cluster.address)
    assert "read by the workers from a shared filesystem" in res.stdout
    assert Archive(far).base.n == 1 and far.read_bytes() == local.read_bytes()


def test_a_crossed_handshake_is_tried_again(cluster):
    """distributed's client fails its handshake when another client's message (a cancel, say) is
    batched with the scheduler's stream-start: the executor tries again, and gives up by name."""
    cluster.cross_handshakes(2)
    with DaskExecutor(cluster.address) as ex:
        assert ex.info()["workers"] == 2
    assert cluster.crossings_left() == 0
    threads = threading.active_count()
    cluster.cross_handshakes(len(HANDSHAKE_PAUSES) + 1)
    with pytest.raises(ClusterError, match=f"scheduler {cluster.address}: cannot connect .its handshake was crossed"):
        DaskExecutor(cluster.address)
    assert cluster.crossings_left() == 0
    # Each half-open client was closed: no loop thread of theirs is left (each would stall 40 s
    # in its finaliser, and hold a comm to the scheduler).
    assert threading.active_count() <= threads


def test_local_cluster_is_byte_identical(material, tmp_path):
    out = tmp_path / "local2.sbtf"
    res = cli("compress", str(material["input"]), "-o", str(out), *OPTIONS, "--scheduler", "local:2", "--json")
    assert '"workers": 2' in res.stdout and '"tasks": ' in res.stdout
    assert out.read_bytes() == material["archive"].read_bytes()


def test_training_on_the_cluster_equals_local(cluster, tmp_path):
    """Each update's batch sums computed by the workers, in both transports: the point file read
    by the workers (shared), and points in memory sent with each task."""
    x = np.random.default_rng(3).standard_normal((7, 4, 4, 5, 5)).astype(np.float32)
    cfg = TrainConfig(k=3, sparsity=30, max_outer=2, max_inner=2, batch=2, seed=5)
    local = train(PointArray(x), cfg)
    (path,) = write_points([tmp_path / "y.npy"], len(x), x.shape[1:], lambda i: x[i][None])
    with DaskExecutor(cluster.address) as ex:
        sent = train(PointArray(x), cfg, executor=ex)
        assert ex.stats["shared"] is False and ex.stats["bytes_sent"] > 0
        before = ex.stats["bytes_sent"]
        pts = PointFile(path)
        shared = train(pts, cfg, executor=ex)
        pts.close()
        assert ex.stats["shared"] is True and ex.stats["bytes_sent"] == before
        assert ex.stats["tasks"] == 2 * 4 * len(local.trace)  # 4 batches per update, two runs
    for other in (sent, shared):
        assert [r["objective"] for r in other.trace] == [r["objective"] for r in local.trace]
        for a, b in zip(local.ensemble.factors, other.ensemble.factors):
            np.testing.assert_allclose(b, a, rtol=1e-6, atol=0)
            np.testing.assert_array_equal(b, a)


def test_train_command_on_the_cluster_equals_local(material, cluster, tmp_path):
    args = ["train", str(material["input"]), "-o", None, "-K", "3", "--samples", "5", "--max-outer", "2"]
    args += ["--backend", "numpy"]
    a, b = tmp_path / "local.sbens", tmp_path / "dask.sbens"
    cli(*[str(a) if v is None else v for v in args])
    res = cli(*[str(b) if v is None else v for v in args], "--scheduler", cluster.address)
    assert f"on Dask {cluster.address}" in res.stdout
    assert a.read_bytes() == b.read_bytes()


def test_batches_travel_with_the_tasks_when_the_workers_cannot_see_the_store(material, cluster, tmp_path, monkeypatch):
    """A relative store path: the workers, started in another folder, do not see it."""
    from sparsebtf.pipeline import working_store

    monkeypatch.chdir(tmp_path)
    working_store(material["input"], 10, Path("store")).close()
    params = Params.make(tau=(40, 8, 8), batch=8)
    with BTFStore("store") as st:
        dims = (10, 10, st.meta.n_light, st.meta.n_view)
        ens = {c: random_orthonormal(np.random.default_rng(1), 2, dims) for c in "YUV"}
        local = encode_store(st, ens, params, None)
        with DaskExecutor(cluster.address) as ex:
            far = encode_store(st, ens, params, None, executor=ex)
            assert ex.stats["shared"] is False
            assert ex.stats["bytes_sent"] == st.n_patches * 3 * st.patch_values * 4  # every patch sent once
            assert ex.stats["tasks"] == -(-st.n_patches // 8)
    for c in "YUV":
        for f in ("dictionary", "counts", "locations", "values"):
            np.testing.assert_array_equal(getattr(far.channels[c], f), getattr(local.channels[c], f))
        np.testing.assert_array_equal(far.tails[c], local.tails[c])


def _batches(ck: Path) -> int:
    return len(list((ck / "batches").glob("batch-*.npz"))) if (ck / "batches").exists() else 0


def _run_until(material, address: str, ck: Path, out: Path, batches: int) -> subprocess.Popen:
    """A compress job on ``address``, returned once ``batches`` of its 36 batches are done."""
    p = subprocess.Popen(
        [sys.executable, "-m", "sparsebtf.cli", "compress", str(material["input"]), "-o", str(out), *OPTIONS]
        + ["--scheduler", address, "--checkpoint", str(ck)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    deadline = time.time() + 300
    while _batches(ck) < batches and p.poll() is None and time.time() < deadline:
        time.sleep(0.02)
    return p


def test_a_worker_killed_mid_job_costs_nothing(material, tmp_path):
    cl = Cluster(tmp_path / "c", workers=2).start()
    try:
        out = tmp_path / "a.sbtf"
        p = _run_until(material, cl.address, tmp_path / "ck", out, 4)
        os.killpg(cl.workers[0].pid, signal.SIGKILL)
        assert p.poll() is None and _batches(tmp_path / "ck") < 30, "the job ended before the worker was killed"
        _, err = p.communicate(timeout=300)
        assert p.returncode == 0, err
        assert out.read_bytes() == material["archive"].read_bytes()
    finally:
        cl.stop()


def test_a_lost_scheduler_fails_by_name_and_a_rerun_resumes(material, tmp_path):
    cl = Cluster(tmp_path / "c", workers=1).start()
    ck, out = tmp_path / "ck", tmp_path / "a.sbtf"
    try:
        address = cl.address
        p = _run_until(material, address, ck, out, 3)
        cl.kill_scheduler()
        _, err = p.communicate(timeout=120)
    finally:
        cl.stop()
    assert p.returncode == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"sparsebtf: error: scheduler {address} was lost"), err
    kept = _batches(ck)
    assert 3 <= kept < 36 and not out.exists()
    args = ["compress", str(material["input"]), "-o", str(out), *OPTIONS, "--checkpoint", str(ck), "--json"]
    res = cli(*args, "--scheduler", "local:1")
    assert f'"tasks": {36 - kept}' in res.stdout  # only the batches not yet done were encoded
    assert out.read_bytes() == material["archive"].read_bytes()


def _scheduler_tasks(cl: Cluster) -> int:
    return cl.on_scheduler(lambda dask_scheduler: len(dask_scheduler.tasks))


def test_the_service_on_the_cluster(material, tmp_path):
    """Through ``sparsebtf serve`` with SPARSEBTF_DASK_SCHEDULER: the same archive as the CLI's
    local run; a cancel cancels the job's tasks; a lost scheduler fails the job by name, and after
    a restart on a new scheduler a retry resumes it from its checkpoint."""
    body = {"preset": 16, "dictionaries": 4, "samples": 6, "max_outer": 1, "backend": "numpy"}
    cl = Cluster(tmp_path / "c1", workers=2).start()
    cl.cross_handshakes(2)  # the service's own client tries again
    svc = Service(tmp_path / "data", SPARSEBTF_DASK_SCHEDULER=cl.address).start()
    try:
        with httpx.Client(base_url=svc.url, timeout=60) as c:
            health = c.get("/healthz").json()
            assert health["executor"] == "dask" and health["dask_workers"] == 2
            assert cl.crossings_left() == 0
            uid = upload(c, material["input"].read_bytes())["id"]
            jid = c.post("/v1/jobs", json={"upload_id": uid, **body}).json()["id"]
            assert wait_job(c, jid)["state"] == "succeeded"
            assert c.get(f"/v1/jobs/{jid}/archive").content == material["archive"].read_bytes()
            ran = c.get(f"/v1/jobs/{jid}/report").json()["executor"]
            assert ran["workers"] == 2 and ran["tasks"] >= 36 and ran["shared"] is True
            assert cl.address not in json.dumps(c.get(f"/v1/jobs/{jid}/report").json())

            def mid_encode() -> tuple[str, Path]:
                jid = c.post("/v1/jobs", json={"upload_id": uid, **body}).json()["id"]
                ck = tmp_path / "data" / "jobs" / jid / "work" / "batches"
                deadline = time.time() + 120
                while len(list(ck.glob("batch-*.npz"))) < 3 and time.time() < deadline:
                    time.sleep(0.02)
                return jid, ck

            jid, _ = mid_encode()
            assert c.delete(f"/v1/jobs/{jid}").status_code == 204
            assert wait_job(c, jid, until=("cancelled",))["state"] == "cancelled"
            deadline = time.time() + 20
            while _scheduler_tasks(cl) and time.time() < deadline:
                time.sleep(0.2)
            assert _scheduler_tasks(cl) == 0

            jid, ck = mid_encode()
            cl.kill_scheduler()
            failed = wait_job(c, jid, timeout=120)
            assert failed["state"] == "failed" and f"scheduler {cl.address} was lost" in failed["error"], failed
            kept = len(list(ck.glob("batch-*.npz")))
            assert 3 <= kept < 36
            assert c.post(f"/v1/jobs/{jid}/retry").status_code == 200  # no scheduler yet: fails again
            assert wait_job(c, jid, timeout=120)["state"] == "failed"
    finally:
        svc.stop()
        cl.stop()
    cl = Cluster(tmp_path / "c2", workers=1).start()
    svc = Service(tmp_path / "data", SPARSEBTF_DASK_SCHEDULER=cl.address).start()
    try:
        with httpx.Client(base_url=svc.url, timeout=60) as c:
            assert c.post(f"/v1/jobs/{jid}/retry").json()["state"] == "queued"
            assert wait_job(c, jid)["state"] == "succeeded"
            assert c.get(f"/v1/jobs/{jid}/archive").content == material["archive"].read_bytes()
            assert c.get(f"/v1/jobs/{jid}/report").json()["executor"]["tasks"] <= 36 - kept
            assert c.post(f"/v1/jobs/{jid}/retry").status_code == 409
    finally:
        svc.stop()
        cl.stop()


def test_sweep_on_the_cluster_writes_the_local_archives(material, cluster, tmp_path):
    from sparsebtf.sweep import sweep

    args = (material["input"], "16", "numpy")
    local = sweep(args[0], tmp_path / "local", *args[1:], train_iterations=1, samples=4, k=2)
    far = sweep(args[0], tmp_path / "far", *args[1:], train_iterations=1, samples=4, k=2, scheduler=cluster.address)
    name = "numpy-16-it1.sbtf"
    assert (tmp_path / "far" / name).read_bytes() == (tmp_path / "local" / name).read_bytes()
    assert [r["mse"] for r in far["rows"]] == [r["mse"] for r in local["rows"]]
