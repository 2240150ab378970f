"""A real uvicorn service in a child process on 127.0.0.1, for the service tests and benchmarks."""

from __future__ import annotations

import asyncio
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx
import numpy as np


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Service:
    def __init__(self, data: Path, **env: str):
        self.data, self.env = data, env
        self.port = free_port()
        self.proc: subprocess.Popen | None = None

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    def start(self) -> Service:
        env = {**os.environ, "SPARSEBTF_BATCH": "1", **self.env}
        self.proc = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "sparsebtf.cli",
                "serve",
                "--port",
                str(self.port),
                "--data",
                str(self.data),
                "--workers",
                "1",
            ],
            env=env,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            start_new_session=True,
        )
        deadline = time.time() + 60
        while time.time() < deadline:
            try:
                if httpx.get(f"{self.url}/healthz", timeout=1).status_code == 200:
                    return self
            except httpx.HTTPError:
                time.sleep(0.2)
        raise RuntimeError(f"service did not start: {self.proc.stderr.read().decode() if self.proc.stderr else ''}")

    def kill(self) -> None:
        """SIGKILL the whole process group: the service and its workers die at once."""
        assert self.proc is not None
        os.killpg(self.proc.pid, signal.SIGKILL)
        self.proc.wait(10)
        if self.proc.stderr is not None:
            self.proc.stderr.close()

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            os.killpg(self.proc.pid, signal.SIGTERM)
            try:
                self.proc.wait(15)
            except subprocess.TimeoutExpired:
                os.killpg(self.proc.pid, signal.SIGKILL)
                self.proc.wait(10)
        if self.proc is not None and self.proc.stderr is not None:
            self.proc.stderr.close()


def upload(client: httpx.Client, data: bytes, chunk: int | None = None, **meta) -> dict:
    r = client.post("/v1/uploads", json={"size": len(data), **meta})
    assert r.status_code == 201, r.text
    uid = r.json()["id"]
    if chunk is None:
        r = client.put(f"/v1/uploads/{uid}", content=data)
    else:
        for start in range(0, len(data), chunk):
            end = min(len(data), start + chunk) - 1
            r = client.patch(
                f"/v1/uploads/{uid}",
                content=data[start : end + 1],
                headers={"Content-Range": f"bytes {start}-{end}/{len(data)}"},
            )
            assert r.status_code == 200, r.text
    return r.json() | {"status": r.status_code}


def wait_job(client: httpx.Client, jid: str, until=("succeeded", "failed", "cancelled"), timeout: float = 300) -> dict:
    deadline = time.time() + timeout
    while time.time() < deadline:
        j = client.get(f"/v1/jobs/{jid}").json()
        if j["state"] in until:
            return j
        time.sleep(0.2)
    raise TimeoutError(f"job {jid} still {j}")


def register_ensemble(client: httpx.Client, name: str, dims: tuple, k: int = 4) -> None:
    """Upload a seeded random ensemble and register it: jobs that name it skip training."""
    import io

    from sparsebtf.ensemble import random_orthonormal, save_ensembles

    rng = np.random.default_rng(7)
    buf = io.BytesIO()
    save_ensembles(buf, {c: random_orthonormal(rng, k, dims) for c in "YUV"})
    u = upload(client, buf.getvalue(), kind="ensemble")
    assert u["state"] == "ready" and u["format"] == "ensemble", u
    r = client.post("/v1/ensembles", json={"name": name, "upload_id": u["id"]})
    assert r.status_code == 201, r.text
    assert name in [e["name"] for e in client.get("/v1/ensembles").json()]


def job_mid_encode(
    client: httpx.Client, data_dir: Path, tmp: Path, name: str, size: int, tau: list[int], batches: int
) -> tuple[str, str, dict, Path]:
    """A ``size`` x ``size`` fabric (81 x 81 directions) encoded with a registered random ensemble,
    fixed settings (no trial) and numpy, returned once ``batches`` batches are checkpointed:
    (upload id, job id, the job's body, its checkpoint folder)."""
    from sparsebtf.directions import builtin
    from sparsebtf.formats import write
    from sparsebtf.synth import SynthSource

    data = write(SynthSource("fabric", size, builtin("ubo2003"), seed=4), tmp / "f.btf").read_bytes()
    body = {"tau": tau, "backend": "numpy", "ensemble": name, "normalise": "off", "domain": "linear"}
    register_ensemble(client, name, (10, 10, 81, 81))
    uid = upload(client, data, chunk=1 << 20)["id"]
    jid = client.post("/v1/jobs", json={"upload_id": uid, **body}).json()["id"]
    ck = data_dir / "jobs" / jid / "work" / "batches"
    deadline = time.time() + 120
    while time.time() < deadline and len(list(ck.glob("batch-*.npz"))) < batches:
        time.sleep(0.02)
    return uid, jid, body, ck


def start_encoding_job(client: httpx.Client, tmp: Path, name: str = "poll", size: int = 40) -> str:
    """A job that encodes for a while (a ``size`` x ``size`` metal, 81 x 81 directions, batch 1: tens
    of seconds at 40), returned once its encode stage has begun."""
    from sparsebtf.directions import builtin
    from sparsebtf.formats import write
    from sparsebtf.synth import SynthSource

    data = write(SynthSource("metal", size, builtin("ubo2003"), seed=1), tmp / "big.btf").read_bytes()
    u = upload(client, data, chunk=1 << 20)
    register_ensemble(client, name, (10, 10, 81, 81))
    jid = client.post("/v1/jobs", json={"upload_id": u["id"], "tau": [400, 40, 40], "ensemble": name}).json()["id"]
    wait_job(client, jid, until=("running",))
    while client.get(f"/v1/jobs/{jid}").json()["stage"] != "encode":
        time.sleep(0.1)
    return jid


def poll_burst(base_url: str | httpx.URL, path: str, n: int = 50) -> tuple[np.ndarray, list[dict]]:
    """``n`` concurrent GETs of ``path`` (each on its own connection): latencies in seconds and the
    JSON answers. Any status but 200 raises."""

    async def one(c: httpx.AsyncClient) -> tuple[float, dict]:
        t = time.perf_counter()
        r = await c.get(path)
        dt = time.perf_counter() - t
        assert r.status_code == 200, r.text
        return dt, r.json()

    async def burst() -> list[tuple[float, dict]]:
        async with httpx.AsyncClient(base_url=str(base_url), timeout=30) as c:
            return await asyncio.gather(*(one(c) for _ in range(n)))

    res = asyncio.run(burst())
    return np.array([r[0] for r in res]), [r[1] for r in res]
