"""The service's limits, through real HTTP against a real uvicorn: tokens as tenants, the upload
quota and expiry, training limits, bodies refused before they are read, hostile files and
oversized numbers refused as problems that leak no server path, cancel while training."""

import socket
import time
from pathlib import Path

import httpx
import numpy as np
import pytest

from sparsebtf.directions import ring_set
from sparsebtf.formats import write
from sparsebtf.formats.images import write_exr
from sparsebtf.synth import SynthSource

from .service_helpers import Service, register_ensemble, upload, wait_job
from .test_hostile import _cases

ALICE, BOB = {"Authorization": "Bearer alice-token"}, {"Authorization": "Bearer bob-token"}


@pytest.fixture(scope="module")
def material(tmp_path_factory):
    d = tmp_path_factory.mktemp("mat")
    return write(SynthSource("leather", 10, ring_set("l", [0, 40], [1, 5]), seed=3), d / "m.btf").read_bytes()


@pytest.fixture(scope="module")
def tenants(tmp_path_factory, material):
    s = Service(
        tmp_path_factory.mktemp("tenants"),
        SPARSEBTF_TOKEN="alice-token, bob-token",
        SPARSEBTF_QUOTA_BYTES=str(len(material) * 5 // 2),
        SPARSEBTF_MAX_TRAIN_SAMPLES="4",
        SPARSEBTF_MAX_TRAIN_STEPS="2",
        SPARSEBTF_MAX_TRAIN_UPLOADS="1",
    ).start()
    yield s
    s.stop()


def problem(r: httpx.Response, status: int, words: str) -> dict:
    assert r.status_code == status, r.text
    assert r.headers["content-type"] == "application/problem+json"
    body = r.json()
    assert words in body["detail"], body
    return body


def peak_rss_bytes(pid: int) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) * 1024
    raise AssertionError("no VmHWM")


def test_tokens_are_tenants_with_their_own_quota(tenants, material):
    with (
        httpx.Client(base_url=tenants.url, timeout=60, headers=ALICE) as a,
        httpx.Client(base_url=tenants.url, timeout=60, headers=BOB) as b,
    ):
        mine = upload(a, material)
        assert mine["state"] == "ready", mine
        problem(b.get(f"/v1/uploads/{mine['id']}"), 404, "no upload")
        problem(b.delete(f"/v1/uploads/{mine['id']}"), 404, "no upload")
        problem(b.post("/v1/jobs", json={"upload_id": mine["id"], "codec": "pca"}), 404, "no upload")
        jid = a.post("/v1/jobs", json={"upload_id": mine["id"], "codec": "pca"}).json()["id"]
        assert [j["id"] for j in a.get("/v1/jobs").json()] == [jid] and b.get("/v1/jobs").json() == []
        problem(b.get(f"/v1/jobs/{jid}"), 404, "no job")
        problem(b.get(f"/v1/jobs/{jid}/archive"), 404, "no job")
        # the quota: declared sizes are refused at creation, undeclared ones once the bytes pass it
        problem(a.post("/v1/uploads", json={"size": 2 * len(material)}), 413, "quota")
        uid = a.post("/v1/uploads", json={}).json()["id"]
        problem(a.put(f"/v1/uploads/{uid}", content=material * 2), 413, "quota")
        assert a.delete(f"/v1/uploads/{uid}").status_code == 204
        theirs = upload(b, material)  # bob's quota is his own
        assert theirs["state"] == "ready", theirs
        assert wait_job(a, jid)["state"] == "succeeded"
        assert a.delete(f"/v1/jobs/{jid}").status_code == 204
        assert a.delete(f"/v1/uploads/{mine['id']}").status_code == 204
        again = upload(a, material * 2)  # room again (not a BTF: the quota counts bytes, not validity)
        assert again["status"] == 422
        assert a.delete(again["instance"]).status_code == 204
        assert b.delete(f"/v1/uploads/{theirs['id']}").status_code == 204
        metrics = a.get("/metrics").text
        assert 'sparsebtf_http_responses_total{class="5xx"} 0' in metrics
        assert 'sparsebtf_http_responses_total{class="4xx"}' in metrics


def test_training_limits(tenants, material):
    with httpx.Client(base_url=tenants.url, timeout=60, headers=ALICE) as a:
        u = upload(a, material)["id"]

        def train(**opts):
            return a.post("/v1/ensembles", json={"name": "t", "train": {"upload_ids": [u], **opts}})

        problem(train(samples=5), 422, "samples = 5: this service trains with at most 4 samples")
        problem(
            train(samples=2, max_outer=2, max_inner=2),
            422,
            "max_outer x max_inner = 4: this service trains with at most 2 annealing steps",
        )
        problem(
            a.post("/v1/ensembles", json={"name": "t", "train": {"upload_ids": [u, u], "samples": 2}}),
            422,
            "upload_ids = 2: this service trains with at most 1 uploads (SPARSEBTF_MAX_TRAIN_UPLOADS)",
        )
        # a compress job without an ensemble trains one: the same limits; with an ensemble, none apply
        problem(a.post("/v1/jobs", json={"upload_id": u, "samples": 5}), 422, "at most 4 samples")
        for body in ({"codec": "pca"}, {"ensemble": "given", "tau": [20, 5, 5]}):
            if "ensemble" in body:
                register_ensemble(a, "given", (10, 10, 6, 6), k=2)
            r = a.post("/v1/jobs", json={"upload_id": u, "samples": 5, **body})
            assert r.status_code == 202, r.text
            assert wait_job(a, r.json()["id"])["state"] == "succeeded"
            assert a.delete(f"/v1/jobs/{r.json()['id']}").status_code == 204
        for g in a.get("/v1/jobs").json():
            assert a.delete(f"/v1/jobs/{g['id']}").status_code == 204
        assert a.delete(f"/v1/uploads/{u}").status_code == 204


def test_bodies_are_not_read_before_the_token(tenants):
    """A 400 MB body without a valid token is answered 401 after its headers; the service does
    not read it (its peak RSS grows by less than 32 MB while 16 MB are pushed at it)."""
    pid = tenants.proc.pid
    Path(f"/proc/{pid}/clear_refs").write_text("5")  # reset VmHWM
    before = peak_rss_bytes(pid)
    with socket.create_connection(("127.0.0.1", tenants.port), timeout=10) as s:
        s.sendall(
            b"POST /v1/uploads HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n"
            b"Content-Length: 400000000\r\n\r\n"
        )
        s.settimeout(0.05)
        chunk, sent = b"[" * 65536, 0
        answer = b""
        while sent < 16 << 20 and not answer:
            try:
                sent += s.send(chunk)
            except (TimeoutError, BlockingIOError, BrokenPipeError, ConnectionResetError):
                pass
            try:
                answer = s.recv(4096)
            except TimeoutError:
                pass
        assert answer.startswith(b"HTTP/1.1 401"), answer[:200]
    assert peak_rss_bytes(pid) - before < 32 << 20
    r = httpx.post(f"{tenants.url}/v1/jobs", content=b"{not json", headers={"Content-Type": "application/json"})
    problem(r, 401, "bearer token")
    problem(httpx.post(f"{tenants.url}/v1/jobs", content=b"[" * (2 << 20), headers=ALICE), 413, "limited to")


def test_hostile_inputs_over_http(tenants, tmp_path, material):
    """Every hostile file is a 422 naming its fault, thousand-digit numbers are 4xx, and no
    answer names a server path."""
    write_exr(tmp_path / "a.exr", np.full((4, 4, 3), 0.5, np.float32))
    data_dir = str(tenants.data)
    with httpx.Client(base_url=tenants.url, timeout=60, headers=BOB) as b:
        for what, (data, words) in _cases((tmp_path / "a.exr").read_bytes()).items():
            r = upload(b, data)
            assert r["status"] == 422 and words in r["detail"], (what, r)
            assert data_dir not in r["detail"] and "/tmp/" not in r["detail"], r["detail"]
            assert b.delete(r["instance"]).status_code == 204
        uid = b.post("/v1/uploads", json={}).json()["id"]
        huge = "9" * 3000
        problem(
            b.patch(f"/v1/uploads/{uid}", content=b"x", headers={"Content-Range": f"bytes 0-{huge}/{huge}"}),
            400,
            "Content-Range",
        )
        assert b.delete(f"/v1/uploads/{uid}").status_code == 204
        u = upload(b, material)["id"]
        jid = b.post("/v1/jobs", json={"upload_id": u, "codec": "pca"}).json()["id"]
        assert wait_job(b, jid)["state"] == "succeeded"
        r = b.get(f"/v1/jobs/{jid}/images", params={"light": 0, "view": 0, "crop": f"0,0,{huge},{huge}"})
        assert data_dir not in problem(r, 422, "crop")["detail"]
        r = b.post(f"/v1/jobs/{jid}/subset", json={"light_indices": [int(huge)], "view_indices": [0]})
        assert r.status_code == 422 and r.headers["content-type"] == "application/problem+json", r.text
        assert 'class="5xx"} 0' in b.get("/metrics").text


def test_expired_uploads_go_unless_a_job_reads_them(tmp_path):
    s = Service(tmp_path / "svc", SPARSEBTF_UPLOAD_TTL="3").start()
    try:
        with httpx.Client(base_url=s.url, timeout=60) as c:
            from sparsebtf.directions import builtin

            register_ensemble(c, "e", (10, 10, 81, 81))
            small = write(SynthSource("leather", 4, ring_set("l", [0, 40], [1, 3]), seed=1), tmp_path / "s.btf")
            big = write(SynthSource("metal", 40, builtin("ubo2003"), seed=1), tmp_path / "b.btf")
            idle = upload(c, small.read_bytes())["id"]
            busy = upload(c, big.read_bytes(), chunk=1 << 20)["id"]
            jid = c.post("/v1/jobs", json={"upload_id": busy, "tau": [400, 40, 40], "ensemble": "e"}).json()["id"]
            deadline = time.time() + 30
            while time.time() < deadline and c.get(f"/v1/uploads/{idle}").status_code == 200:
                time.sleep(0.2)
            assert c.get(f"/v1/uploads/{idle}").status_code == 404
            assert not (s.data / "uploads" / idle).exists()
            assert c.get(f"/v1/jobs/{jid}").json()["state"] in ("queued", "running")
            assert c.get(f"/v1/uploads/{busy}").status_code == 200  # its job reads it
            assert c.delete(f"/v1/jobs/{jid}").status_code == 204
            assert wait_job(c, jid)["state"] == "cancelled"
            deadline = time.time() + 30
            while time.time() < deadline and c.get(f"/v1/uploads/{busy}").status_code == 200:
                time.sleep(0.2)
            assert c.get(f"/v1/uploads/{busy}").status_code == 404
            assert wait_job(c, jid)["state"] == "cancelled"  # the job's record stays
    finally:
        s.stop()


def test_cancel_while_training(tmp_path, material):
    """A training job with many annealing steps stops within seconds of the cancel (its worker
    sets ``finished`` when it has let go), and the worker takes the next job."""
    s = Service(tmp_path / "svc").start()
    try:
        with httpx.Client(base_url=s.url, timeout=60) as c:
            u = upload(c, material)["id"]
            body = {"upload_ids": [u], "samples": 3, "max_outer": 60, "max_inner": 1, "dictionaries": 3}
            jid = c.post("/v1/ensembles", json={"name": "long", "train": body}).json()["id"]
            wait_job(c, jid, until=("running",))
            while c.get(f"/v1/jobs/{jid}").json()["stage"] != "train":
                time.sleep(0.05)
            time.sleep(0.5)
            asked = time.time()
            assert c.delete(f"/v1/jobs/{jid}").status_code == 204
            deadline = time.time() + 60
            while time.time() < deadline and c.get(f"/v1/jobs/{jid}").json()["finished"] is None:
                time.sleep(0.05)
            j = c.get(f"/v1/jobs/{jid}").json()
            print(f"cancel while training: the worker stopped {j['finished'] - asked:.2f} s after the request")
            assert j["state"] == "cancelled" and j["stage"] == "train" and j["finished"] > asked, j
            nxt = c.post("/v1/jobs", json={"upload_id": u, "codec": "pca"}).json()["id"]
            assert wait_job(c, nxt)["state"] == "succeeded"
            assert "long" not in [e["name"] for e in c.get("/v1/ensembles").json()]
    finally:
        s.stop()
