"""The service through real HTTP against a real uvicorn on 127.0.0.1, with real SQLite and processes."""

import hashlib
import html
import http
import json
import os
import re
import signal
import time
from pathlib import Path

import httpx
import numpy as np
import pytest

from sparsebtf.allocation import CAP_FACTOR
from sparsebtf.archive import Archive
from sparsebtf.directions import ring_set
from sparsebtf.formats import write
from sparsebtf.synth import SynthSource

from .service_helpers import (
    Service,
    job_mid_encode,
    poll_burst,
    register_ensemble,
    start_encoding_job,
    upload,
    wait_job,
)


@pytest.fixture(scope="module")
def material(tmp_path_factory):
    d = tmp_path_factory.mktemp("mat")
    ls = ring_set("l", [0, 30, 60], [1, 4, 6])
    path = write(SynthSource("leather", 14, ls, seed=2), d / "m.btf")
    return path.read_bytes()


@pytest.fixture(scope="module")
def service(tmp_path_factory):
    s = Service(tmp_path_factory.mktemp("svc")).start()
    yield s
    s.stop()


@pytest.fixture
def client(service):
    with httpx.Client(base_url=service.url, timeout=60) as c:
        yield c


def test_end_to_end_with_resumed_upload(client, material, tmp_path):
    import OpenEXR

    from sparsebtf.decode import Decoder

    data = material
    r = client.post(
        "/v1/uploads", json={"size": len(data), "sha256": hashlib.sha256(data).hexdigest(), "filename": "m.btf"}
    )
    assert r.status_code == 201 and r.headers["location"] == f"/v1/uploads/{r.json()['id']}"
    uid = r.json()["id"]
    third = len(data) // 3
    r = client.patch(
        f"/v1/uploads/{uid}", content=data[:third], headers={"Content-Range": f"bytes 0-{third - 1}/{len(data)}"}
    )
    assert r.status_code == 200 and r.json()["offset"] == third
    # an interrupted chunk: it announces two thirds but only part arrives
    r = client.patch(
        f"/v1/uploads/{uid}",
        content=data[third : third + 100],
        headers={"Content-Range": f"bytes {third}-{2 * third - 1}/{len(data)}"},
    )
    assert r.status_code == 400 and "resume at" in r.json()["detail"]
    offset = int(client.head(f"/v1/uploads/{uid}").headers["upload-offset"])
    assert offset == third + 100
    # a gap is refused and named
    r = client.patch(
        f"/v1/uploads/{uid}",
        content=data[offset + 5 :],
        headers={"Content-Range": f"bytes {offset + 5}-{len(data) - 1}/{len(data)}"},
    )
    assert (
        r.status_code == 409 and "gap" in r.json()["detail"] and r.headers["content-type"] == "application/problem+json"
    )
    r = client.patch(
        f"/v1/uploads/{uid}",
        content=data[offset:],
        headers={"Content-Range": f"bytes {offset}-{len(data) - 1}/{len(data)}"},
    )
    assert r.status_code == 200 and r.json()["state"] == "ready" and r.json()["format"] == "btf"
    r = client.post("/v1/jobs", json={"upload_id": uid, "tau": [60, 12, 12], "eps": 1e-6})
    assert r.status_code == 202
    job = wait_job(client, r.json()["id"])
    assert job["state"] == "succeeded", job
    assert set(job["timings"]) >= {"ingest", "train", "encode", "report"}
    jid = job["id"]
    arc = client.get(f"/v1/jobs/{jid}/archive")
    assert arc.status_code == 200 and arc.content[:4] == b"SBTF"
    part = client.get(f"/v1/jobs/{jid}/archive", headers={"Range": "bytes=4-9"})
    assert part.status_code == 206 and part.content == arc.content[4:10]
    etag = arc.headers["etag"]
    assert client.get(f"/v1/jobs/{jid}/archive", headers={"If-None-Match": etag}).status_code == 304
    (tmp_path / "a.sbtf").write_bytes(arc.content)
    chosen = client.get(f"/v1/jobs/{jid}/report").json()["settings"]["chosen"]  # normalise and domain: auto
    assert job["params"]["normalise"] == "auto" and chosen == Archive(tmp_path / "a.sbtf").header["settings"]["chosen"]
    assert (Archive(tmp_path / "a.sbtf").normalisation() is None) == (chosen["normalise"] == "off")
    local = Decoder(tmp_path / "a.sbtf").angular_image(3, 7)
    img = client.get(f"/v1/jobs/{jid}/images", params={"light": 3, "view": 7, "format": "exr"})
    assert img.status_code == 200
    (tmp_path / "i.exr").write_bytes(img.content)
    f = OpenEXR.File(str(tmp_path / "i.exr"), separate_channels=True)
    served = np.stack([f.channels()[c].pixels for c in "RGB"], -1)
    np.testing.assert_allclose(served, local, rtol=1e-6, atol=1e-7)
    crop = client.get(
        f"/v1/jobs/{jid}/images",
        params={
            "theta_l": 20,
            "phi_l": 45,
            "theta_v": 0,
            "phi_v": 0,
            "interp": "bilinear",
            "crop": "2,3,5,4",
            "format": "png",
        },
    )
    assert crop.status_code == 200 and crop.content[:8] == b"\x89PNG\r\n\x1a\n"
    sub = client.post(
        f"/v1/jobs/{jid}/subset", json={"rect": [0, 0, 10, 10], "light_indices": [3], "view_indices": [7]}
    )
    assert sub.status_code == 200 and len(sub.content) < len(arc.content)
    (tmp_path / "s.sbtf").write_bytes(sub.content)
    assert np.array_equal(Decoder(tmp_path / "s.sbtf").angular_image(3, 7, (0, 0, 10, 10)), local[:10, :10])
    rep = client.get(f"/v1/jobs/{jid}/report").json()
    for key in (
        "mse",
        "psnr",
        "pu2_psnr",
        "sigma_pca",
        "storage",
        "timings",
        "per_image",
        "sparsity",
        "training_trace",
    ):
        assert key in rep
    sp = rep["sparsity"]["Y"]
    # global allocation (the default): the curve runs to the CAP_FACTOR tau candidates each patch kept
    assert sp["chosen_tau"] == 60 and sp["tau"][-1] == CAP_FACTOR * 60 and np.all(np.diff(sp["mse"]) <= 0)
    assert rep["mse"] > 0 and rep["storage"]["total_bytes"] == len(arc.content)
    # the report's own passes are timed in it, within the job's report stage
    assert 0 < rep["timings"]["report"] <= job["timings"]["report"]
    assert client.get(f"/v1/jobs/{jid}/report.png").content[:4] == b"\x89PNG"
    events = client.get(f"/v1/jobs/{jid}/events").text
    assert '"state":"succeeded"' in events
    metrics = client.get("/metrics").text
    assert 'sparsebtf_jobs{state="succeeded"}' in metrics


def test_bad_input_gives_problems_and_harms_nothing(client, material):
    def problem(r, status, words):
        assert r.status_code == status, r.text
        assert r.headers["content-type"] == "application/problem+json"
        assert words in r.json()["detail"]

    problem(client.get("/v1/jobs/nope"), 404, "no job with id 'nope'")
    problem(client.get("/v1/uploads/nope"), 404, "no upload")
    bad = upload(client, material[:-50])  # truncated .btf: declared size matches what is sent
    assert bad["status"] == 422 and "truncated" in bad["detail"]
    r = client.post("/v1/uploads", json={"size": 10, "sha256": "0" * 64})
    uid = r.json()["id"]
    problem(client.put(f"/v1/uploads/{uid}", content=b"0123456789"), 422, "SHA-256")
    uid = client.post("/v1/uploads", json={"size": 100}).json()["id"]
    problem(client.put(f"/v1/uploads/{uid}", content=b"x" * 50), 422, "received 50 bytes, declared 100")
    uid = client.post("/v1/uploads", json={"size": 20}).json()["id"]
    assert (
        client.patch(f"/v1/uploads/{uid}", content=b"a" * 10, headers={"Content-Range": "bytes 0-9/20"}).status_code
        == 200
    )
    problem(
        client.patch(f"/v1/uploads/{uid}", content=b"b" * 5, headers={"Content-Range": "bytes 5-9/20"}), 409, "overlap"
    )
    problem(
        client.patch(f"/v1/uploads/{uid}", content=b"b", headers={"Content-Range": "bytes 10-10/30"}),
        400,
        "declared size",
    )
    problem(
        client.patch(f"/v1/uploads/{uid}", content=b"b", headers={"Content-Range": "bites 10-10/20"}),
        400,
        "Content-Range",
    )
    good = upload(client, material, chunk=4096)
    problem(client.post("/v1/jobs", json={"upload_id": good["id"], "preset": 17}), 422, "preset = 17: must be one of")
    problem(
        client.post("/v1/jobs", json={"upload_id": good["id"], "tau": [10**7, 1, 1]}), 422, "larger than the data point"
    )
    problem(client.post("/v1/jobs", json={"upload_id": good["id"], "eps": -1}), 422, "eps")
    bad_id = bad["instance"].rsplit("/", 1)[1]
    assert client.get(f"/v1/uploads/{bad_id}").json()["state"] == "invalid"
    problem(client.post("/v1/jobs", json={"upload_id": bad_id}), 409, "invalid")
    # NaN samples: the upload's header is valid, the job fails naming the sample, other jobs unharmed
    nan = np.ones((4, 4, 81, 81, 3), np.float32)
    nan[1, 2, 5, 6, 0] = np.nan
    import io

    buf = io.BytesIO()
    np.save(buf, nan)
    u = upload(client, buf.getvalue())
    j1 = client.post("/v1/jobs", json={"upload_id": u["id"], "preset": 16}).json()
    j2 = client.post("/v1/jobs", json={"upload_id": good["id"], "tau": [20, 5, 5]}).json()
    f1, f2 = wait_job(client, j1["id"]), wait_job(client, j2["id"])
    assert f1["state"] == "failed" and "light 5, view 6" in f1["error"] and "y 1, x 2" in f1["error"]
    assert f"upload {u['id']}" in f1["error"] and "/" not in f1["error"], f1["error"]  # no server path
    assert f2["state"] == "succeeded"
    assert client.get(f"/v1/uploads/{good['id']}").json()["state"] == "ready"
    # disk hygiene: a finished job's files go with it; an upload can be deleted once unused
    r = client.delete(f"/v1/jobs/{j2['id']}")
    assert r.status_code == 204 and client.get(f"/v1/jobs/{j2['id']}").status_code == 404
    assert client.delete(f"/v1/uploads/{good['id']}").status_code == 204
    assert client.get(f"/v1/uploads/{good['id']}").status_code == 404


def test_problem_types_resolve_to_their_pages(client):
    """A problem of a listed kind has that kind's type URI on this service and its fixed title;
    the URI serves a page saying what it means, and /problems/ lists every kind. A problem of no
    listed kind (an unknown route, a wrong method) is about:blank with the status phrase (RFC
    9457 section 4.2.1)."""
    r = client.get("/v1/uploads/0123")
    body = r.json()
    assert r.status_code == 404 and body["title"] == "Unknown upload" and body["status"] == 404
    assert body["type"] == f"{str(client.base_url).rstrip('/')}/problems/unknown-upload"
    page = httpx.get(body["type"])
    assert page.status_code == 200 and page.headers["content-type"].startswith("text/html")
    assert "<h1>Unknown upload</h1>" in page.text and "HTTP status 404" in page.text
    bad = client.post("/v1/jobs", json={"upload_id": "0" * 32, "preset": 17}).json()  # the library's own kind
    assert (bad["status"], bad["title"]) == (422, "Invalid parameter") and bad["type"].endswith("/invalid-parameter")
    assert "Invalid parameter" in httpx.get(bad["type"]).text
    index = client.get("/problems/")
    links = re.findall(r"<a href='([a-z0-9-]+)'>([^<]+)</a> \((\d{3})\)", index.text)
    assert len(links) >= 30 and len({t for _, t, _ in links}) == len(links)  # one title per kind
    for slug, title, status in links:
        text = client.get(f"/problems/{slug}").text
        assert f"<h1>{html.escape(title, quote=False)}</h1>" in text and f"HTTP status {status}." in text
    for r, status in ((client.get("/v1/nothing-here"), 404), (client.put("/healthz"), 405)):
        p = r.json()
        assert r.status_code == status and p["type"] == "about:blank"
        assert p["title"] == http.HTTPStatus(status).phrase
    assert "<code>Authorization: Bearer &lt;token&gt;</code>" in client.get("/problems/unauthorized").text
    missing = client.get("/problems/no-such-kind")
    assert missing.status_code == 404 and missing.json()["type"] == "about:blank"


def test_train_ensemble_as_a_job_then_use_it(client, material, tmp_path):
    u = upload(client, material)
    r = client.post(
        "/v1/ensembles",
        json={
            "name": "learned",
            "train": {
                "upload_ids": [u["id"]],
                "dictionaries": 2,
                "train_sparsity": 20,
                "samples": 2,
                "max_outer": 1,
                "max_inner": 1,
                "init": "hosvd",
                "normalise": True,
            },
        },
    )
    assert r.status_code == 202, r.text
    t = wait_job(client, r.json()["id"])
    assert t["state"] == "succeeded", t
    assert "learned" in [e["name"] for e in client.get("/v1/ensembles").json()]
    rep = client.get(f"/v1/jobs/{t['id']}/report").json()
    assert rep["training_trace"]["Y"]["trace"] and rep["info"]["Y"]["k"] == 2
    assert rep["settings"]["chosen"]["normalise"] == "on" and len(rep["settings"]["trial"]) > 1
    assert client.get(f"/v1/jobs/{t['id']}/archive").status_code == 404
    j = client.post(
        "/v1/jobs", json={"upload_id": u["id"], "tau": [30, 8, 8], "ensemble": "learned", "normalise": True}
    ).json()
    assert wait_job(client, j["id"])["state"] == "succeeded" and j["params"]["normalise"] == "on"
    (tmp_path / "n.sbtf").write_bytes(client.get(f"/v1/jobs/{j['id']}/archive").content)
    norm = Archive(tmp_path / "n.sbtf").normalisation()
    assert norm is not None and norm.shape[:2] == (2, 3)
    bad = client.post("/v1/ensembles", json={"name": "x", "train": {"upload_ids": ["nope"]}})
    assert bad.status_code == 404
    bad = client.post("/v1/ensembles", json={"name": "x", "train": {"upload_ids": [u["id"]], "init": "pca"}})
    assert bad.status_code == 422 and bad.headers["content-type"].startswith("application/problem+json")
    assert "init" in bad.json()["detail"]


def test_limits_and_auth(tmp_path, material):
    s = Service(tmp_path / "svc", SPARSEBTF_TOKEN="s3cret", SPARSEBTF_MAX_UPLOAD_BYTES="1000").start()
    try:
        assert httpx.get(f"{s.url}/healthz").status_code == 200
        r = httpx.get(f"{s.url}/v1/jobs")
        assert r.status_code == 401 and r.headers["content-type"] == "application/problem+json"
        h = {"Authorization": "Bearer s3cret"}
        assert httpx.get(f"{s.url}/v1/jobs", headers=h).status_code == 200
        assert httpx.get(f"{s.url}/v1/jobs", headers={"Authorization": "Bearer wrong"}).status_code == 401
        r = httpx.post(f"{s.url}/v1/uploads", json={"size": 5000}, headers=h)
        assert r.status_code == 413
        uid = httpx.post(f"{s.url}/v1/uploads", json={}, headers=h).json()["id"]
        r = httpx.put(f"{s.url}/v1/uploads/{uid}", content=material, headers=h)
        assert r.status_code == 413 and "limit" in r.json()["detail"]
    finally:
        s.stop()


def test_polls_answered_while_encoding(client, tmp_path):
    """50 concurrent polls while a job encodes are all answered before the encoding ends.

    Encoding on the event loop would hold every answer until the job finished. The latency is
    printed, not asserted: the 200 ms p99 target is `bench/poll.py`'s, since a timed assertion on a
    shared 2-core runner measures the runner (CI saw a 245 ms p99 where this machine sees 40-170).
    """
    jid = start_encoding_job(client, tmp_path)
    lat, answers = poll_burst(client.base_url, f"/v1/jobs/{jid}")
    still = client.get(f"/v1/jobs/{jid}").json()
    print(
        f"poll latency with a job encoding: median {np.median(lat) * 1e3:.1f} ms, "
        f"p99 {np.percentile(lat, 99) * 1e3:.1f} ms"
    )
    assert still["state"] == "running" and still["stage"] == "encode", "the burst must overlap the encoding"
    assert len(answers) == 50 and all(a["id"] == jid and a["state"] == "running" for a in answers)
    assert np.all(np.isfinite(lat)) and np.all(lat > 0)
    client.delete(f"/v1/jobs/{jid}")
    assert wait_job(client, jid)["state"] == "cancelled"


def test_sigkill_and_restart_resumes_byte_identical(tmp_path):
    s = Service(tmp_path / "svc").start()
    try:
        with httpx.Client(base_url=s.url, timeout=60) as c:
            uid, jid, params, ck = job_mid_encode(c, tmp_path / "svc", tmp_path, "kill", 50, [300, 30, 30], 5)
            done_before = len(list(ck.glob("batch-*.npz")))
            assert 5 <= done_before < 25, "kill must land mid-encode"
        s.kill()
        s.start()
        with httpx.Client(base_url=s.url, timeout=60) as c:
            job = wait_job(c, jid)
            assert job["state"] == "succeeded", job
            resumed = c.get(f"/v1/jobs/{jid}/archive").content
            jid2 = c.post("/v1/jobs", json={"upload_id": uid, **params}).json()["id"]
            assert wait_job(c, jid2)["state"] == "succeeded"
            fresh = c.get(f"/v1/jobs/{jid2}/archive").content
        assert resumed == fresh
        assert json.loads(resumed[16 : 16 + int.from_bytes(resumed[8:16], "little")])["rows"] == 5
    finally:
        s.stop()


def test_backend_fallbacks_reach_metrics(tmp_path, material):
    """A device that declines (here an allocation cap below any batch) still encodes, on numpy;
    the job succeeds and /metrics counts the fallbacks per operation."""
    s = Service(tmp_path / "svc", SPARSEBTF_OPENCL_MAX_ALLOC="4096").start()
    try:
        with httpx.Client(base_url=s.url, timeout=60) as c:
            u = upload(c, material)
            register_ensemble(c, "fb", (10, 10, 11, 11), k=2)
            j = c.post(
                "/v1/jobs",
                # settings given: no trial of auto settings, whose encodes would count too
                json={"upload_id": u["id"], "tau": [40, 8, 8], "ensemble": "fb", "backend": "opencl"}
                | {"normalise": "off", "domain": "linear", "base": 0},
            )
            assert wait_job(c, j.json()["id"])["state"] == "succeeded"
            text = c.get("/metrics").text
            counts = {
                ln.split('"')[1]: float(ln.rsplit(" ", 1)[1])
                for ln in text.splitlines()
                if ln.startswith("sparsebtf_backend_fallbacks_total{")
            }
            # global allocation asks for candidates: 3 channels x 4 batches of one patch each
            assert counts["candidates"] == 3 * 4 and counts.get("encode", 0) == counts.get("project", 0) == 0
            assert c.get(f"/v1/jobs/{j.json()['id']}/report").json()["backend"] == {
                "name": "opencl",
                "fallback_batches": 12,
            }
    finally:
        s.stop()


def _worker_pids(service_pid: int) -> list[int]:
    """The service's worker processes (multiprocessing spawn children, not its resource tracker)."""
    out = []
    for child in Path(f"/proc/{service_pid}/task/{service_pid}/children").read_text().split():
        cmd = Path(f"/proc/{child}/cmdline").read_bytes().replace(b"\0", b" ")
        if b"multiprocessing" in cmd and b"resource_tracker" not in cmd:
            out.append(int(child))
    return out


def test_dead_worker_is_replaced_and_its_job_resumes(tmp_path):
    """SIGKILL the only worker mid-encode: the supervisor starts another, the job resumes from its
    checkpoint and succeeds, /healthz reports the restart, and a later job runs too."""
    s = Service(tmp_path / "svc").start()
    try:
        with httpx.Client(base_url=s.url, timeout=60) as c:
            uid, jid, params, _ = job_mid_encode(c, tmp_path / "svc", tmp_path, "w", 30, [100, 10, 10], 2)
            (pid,) = _worker_pids(s.proc.pid)
            os.kill(pid, signal.SIGKILL)
            job = wait_job(c, jid)
            assert job["state"] == "succeeded", job
            health = c.get("/healthz")
            assert health.status_code == 200 and health.json()["worker_restarts"] == 1
            assert _worker_pids(s.proc.pid) != [pid]
            jid2 = c.post("/v1/jobs", json={"upload_id": uid, **params}).json()["id"]
            assert wait_job(c, jid2)["state"] == "succeeded"
            assert c.get(f"/v1/jobs/{jid}/archive").content == c.get(f"/v1/jobs/{jid2}/archive").content
    finally:
        s.stop()


def test_one_writer_per_upload_and_ready_is_read_only(client, material):
    """While a PATCH streams, a second PATCH, a PUT and a DELETE of the same upload get 409 (they
    would write from a stale offset or remove the file under it); once verified, no write lands."""
    import threading

    size, half = len(material), len(material) // 2
    sha = hashlib.sha256(material).hexdigest()
    uid = client.post("/v1/uploads", json={"size": size, "sha256": sha}).json()["id"]
    gate, out = threading.Event(), {}

    def slow_body():
        yield material[:1000]
        gate.wait(30)
        yield material[1000:half]

    def slow_patch():
        with httpx.Client(base_url=client.base_url, timeout=60) as c2:
            out["r"] = c2.patch(
                f"/v1/uploads/{uid}", content=slow_body(), headers={"Content-Range": f"bytes 0-{half - 1}/{size}"}
            )

    writer = threading.Thread(target=slow_patch)
    writer.start()
    # wait until the slow PATCH holds the upload: a probe starting at byte 5 writes nothing either way
    probe = {"Content-Range": f"bytes 5-9/{size}"}
    deadline = time.time() + 30
    while client.patch(f"/v1/uploads/{uid}", content=b"x" * 5, headers=probe).json()["title"] != "Upload busy":
        assert time.time() < deadline, "the slow PATCH never reached the service"
        time.sleep(0.05)
    rng = {"Content-Range": f"bytes 0-{half - 1}/{size}"}
    for r in (
        client.patch(f"/v1/uploads/{uid}", content=material[:half], headers=rng),
        client.put(f"/v1/uploads/{uid}", content=b"substitute" * 10),
        client.delete(f"/v1/uploads/{uid}"),
    ):
        assert r.status_code == 409 and r.json()["title"] == "Upload busy", r.text
    gate.set()
    writer.join(30)
    assert out["r"].status_code == 200 and out["r"].json()["offset"] == half
    r = client.patch(
        f"/v1/uploads/{uid}", content=material[half:], headers={"Content-Range": f"bytes {half}-{size - 1}/{size}"}
    )
    assert r.status_code == 200 and r.json()["state"] == "ready"
    for r in (
        client.patch(f"/v1/uploads/{uid}", content=b"x" * 10, headers={"Content-Range": f"bytes 0-9/{size}"}),
        client.put(f"/v1/uploads/{uid}", content=material),
    ):
        assert r.status_code == 409 and r.json()["title"] == "Upload complete"
    assert client.delete(f"/v1/uploads/{uid}").status_code == 204


def test_stalled_bodies_and_long_jobs_are_cut_off(tmp_path, material):
    """A request body that stops arriving gets a 408 problem within the body timeout, keeping the
    bytes that came (HEAD gives the offset); a job past its wall-clock limit fails and says why."""
    import socket

    s = Service(tmp_path / "svc", SPARSEBTF_BODY_TIMEOUT="1", SPARSEBTF_JOB_SECONDS="0.2").start()
    try:
        with httpx.Client(base_url=s.url, timeout=60) as c:
            uid = c.post("/v1/uploads", json={"size": len(material)}).json()["id"]
            with socket.create_connection(("127.0.0.1", s.port), timeout=20) as sock:
                head = (
                    f"PATCH /v1/uploads/{uid} HTTP/1.1\r\nHost: x\r\nContent-Length: {len(material)}\r\n"
                    f"Content-Range: bytes 0-{len(material) - 1}/{len(material)}\r\n\r\n"
                )
                sock.sendall(head.encode() + material[:1000])
                t0 = time.monotonic()
                answer = sock.recv(65536).decode("latin-1")
                waited = time.monotonic() - t0
                head_end = answer.find("\r\n\r\n")
                length = int(answer.lower().split("content-length:")[1].split("\r\n")[0])
                while len(answer) < head_end + 4 + length:  # the body may come in a later packet
                    answer += sock.recv(65536).decode("latin-1")
            assert answer.startswith("HTTP/1.1 408") and "application/problem+json" in answer, answer
            assert "Request body stalled" in answer and 0.5 < waited < 10
            assert c.head(f"/v1/uploads/{uid}").headers["upload-offset"] == "1000"
            rest = {"Content-Range": f"bytes 1000-{len(material) - 1}/{len(material)}"}
            assert c.patch(f"/v1/uploads/{uid}", content=material[1000:], headers=rest).json()["state"] == "ready"
            jid = c.post("/v1/jobs", json={"upload_id": uid, "tau": [40, 8, 8], "samples": 64}).json()["id"]
            job = wait_job(c, jid)
            assert job["state"] == "failed" and "time limit of 0.2 s" in job["error"], job
    finally:
        s.stop()
