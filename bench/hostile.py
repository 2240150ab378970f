"""A hostile client against a real service: how many bad requests and files were tried, what
status each got (the goal: no 5xx), the service's peak RSS during each upload's check (the goal:
under 300 MB for any input), and how long a cancel takes to stop the worker in each stage.

Starts ``sparsebtf serve`` on 127.0.0.1 with a token and one worker, then sends:
- requests: every refused job body of the CLI/HTTP parity tests, auth faults, malformed JSON,
  Content-Range and Range headers, image and subset queries, unknown routes and methods;
- files: the named hostile files of ``tests/test_hostile.py``, decompression bombs (a zip member
  inflating to ``--bomb-gb`` GB, a tar and an ``.npy`` claiming absurd sizes), a zip of
  ``--members`` tiny members, and ``--fuzz`` seeded mutations of valid files of every format.
Each upload's peak RSS is the service process's VmHWM after resetting it (``/proc/PID/clear_refs``).

    python bench/hostile.py --fuzz 400 --bomb-gb 1 --size 60
"""

from __future__ import annotations

import argparse
import collections
import io
import sys
import tarfile
import tempfile
import time
import zipfile
from pathlib import Path

import httpx
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
from sparsebtf.directions import builtin, ring_set  # noqa: E402
from sparsebtf.formats import write  # noqa: E402
from sparsebtf.formats.images import write_exr  # noqa: E402
from sparsebtf.synth import SynthSource  # noqa: E402
from tests.service_helpers import Service, register_ensemble, upload  # noqa: E402
from tests.test_doors import COMPRESS_CASES, TRAIN_CASES  # noqa: E402
from tests.test_hostile import NAMES, _cases, _npy, _tar, _zip  # noqa: E402

TOKEN = {"Authorization": "Bearer hostile-bench"}
HUGE = "9" * 3000


def hwm_mib(pid: int, reset: bool = False) -> float:
    if reset:
        Path(f"/proc/{pid}/clear_refs").write_text("5")
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def bomb_zip(gb: float) -> bytes:
    """One EXR-named member of ``gb`` GB of zeros, deflated (about 1 MB per GB)."""
    b = io.BytesIO()
    block = bytes(1 << 24)
    with zipfile.ZipFile(b, "w", zipfile.ZIP_DEFLATED) as z, z.open(NAMES[0], "w", force_zip64=True) as m:
        for _ in range(int(gb * 64)):
            m.write(block)
    return b.getvalue()


def files(a, exr: bytes, valid: dict[str, bytes]) -> list[tuple[str, bytes]]:
    out = [(f"hostile: {k}", v[0]) for k, v in _cases(exr).items()]
    out += [
        (f"zip bomb: one member inflating to {a.bomb_gb:g} GB", bomb_zip(a.bomb_gb)),
        (f"zip of {a.members} tiny members", bytes(_zip({f"tl{i}_pl{i}_tv0_pv0.exr": b"x" for i in range(a.members)}))),
        ("npy claiming 10^18 floats", _npy("(1000000, 1000000, 1000000, 1, 3)")),
        ("npy header alone", _npy("(400, 400, 151, 151, 3)")),
        ("empty file", b""),
        ("1 MB of random bytes", np.random.default_rng(0).bytes(1 << 20)),
        ("btf header with absurd counts", valid["btf"][:16] + b"\xff" * 64),
    ]
    rng = np.random.default_rng(1)
    for i in range(a.fuzz):
        fmt = ("btf", "npy", "zip", "tar")[i % 4]
        data = bytearray(valid[fmt])
        for _ in range(int(rng.integers(1, 9))):
            data[int(rng.integers(len(data)))] = int(rng.integers(256))
        if rng.random() < 0.5:
            data = data[: int(rng.integers(len(data) + 1))]
        out.append((f"fuzz {fmt}", bytes(data)))
    return out


def requests(uid: str, jid: str, ready: str) -> list[tuple[str, str, str, dict]]:
    """(name, method, path, httpx keyword arguments) of every malformed request."""
    rs = [(f"job body {f}", "POST", "/v1/jobs", {"json": {"upload_id": uid, **b}}) for f, b, _ in COMPRESS_CASES]
    rs += [
        (f"train body {f}", "POST", "/v1/ensembles", {"json": {"name": "t", "train": {"upload_ids": [uid], **b}}})
        for f, b, _ in TRAIN_CASES
    ]
    for path in ("/v1/jobs", "/v1/uploads", "/metrics", f"/v1/jobs/{jid}/archive"):
        for h in ({}, {"Authorization": "Bearer wrong"}, {"Authorization": "Bearer"}, {"Authorization": "Basic x"}):
            rs.append((f"auth {h} {path}", "POST" if path == "/v1/uploads" else "GET", path, {"headers": h}))
    rs.append(("no token, 64 MB body", "POST", "/v1/uploads", {"headers": {}, "content": b"[" * (64 << 20)}))
    rs.append(("no token, invalid JSON", "POST", "/v1/jobs", {"headers": {}, "content": b"{x"}))
    for body in (b"{x", b"[" * 200_000, b"[" * (2 << 20), b'"s"', b"1e999", b"null", b"[]", b'{"upload_id": 5}'):
        rs.append((f"json {body[:12]!r}", "POST", "/v1/jobs", {"content": body}))
    for body in (
        {"size": -1},
        {"size": 2**70},
        {"sha256": "z" * 64},
        {"kind": "x"},
        {"filename": "f" * 9999},
        {"y": 1},
    ):
        rs.append((f"upload body {str(body)[:30]}", "POST", "/v1/uploads", {"json": body}))
    for cr in (
        "",
        "bites 0-1/2",
        "bytes 5-1/9",
        f"bytes 0-{HUGE}/{HUGE}",
        "bytes 0-0/*",
        "bytes 9-9/10",
        "bytes -1-2/3",
    ):
        rs.append(
            (
                f"content-range {cr[:24]!r}",
                "PATCH",
                f"/v1/uploads/{uid}",
                {"content": b"x", "headers": {"Content-Range": cr}},
            )
        )
    rs += [
        ("PUT to a ready upload", "PUT", f"/v1/uploads/{ready}", {"content": b"x"}),
        (
            "PATCH a ready upload",
            "PATCH",
            f"/v1/uploads/{ready}",
            {"content": b"x", "headers": {"Content-Range": "bytes 0-0/1"}},
        ),
        ("PUT unknown upload", "PUT", "/v1/uploads/" + "0" * 32, {"content": b"x"}),
        ("HEAD unknown upload", "HEAD", "/v1/uploads/nope", {}),
        ("job on unknown upload", "POST", "/v1/jobs", {"json": {"upload_id": "nope"}}),
        ("job on a receiving upload", "POST", "/v1/jobs", {"json": {"upload_id": uid}}),
        ("unknown ensemble", "POST", "/v1/jobs", {"json": {"upload_id": ready, "ensemble": "nope"}}),
        ("unknown route", "GET", "/v1/nothing", {}),
        ("method not allowed", "PUT", "/v1/jobs", {}),
        ("unknown job", "GET", "/v1/jobs/nope/report", {}),
    ]
    for q in (
        {"light": -1, "view": 0},
        {"light": HUGE, "view": 0},
        {"light": 0, "view": 0, "crop": f"0,0,{HUGE},{HUGE}"},
        {"light": 0, "view": 0, "crop": "a,b"},
        {"theta_l": 95, "phi_l": 0, "theta_v": 0, "phi_v": 0},
        {"theta_l": "nan", "phi_l": 0, "theta_v": 0, "phi_v": 0},
        {"light": 0, "view": 0, "interp": "cubic"},
        {"light": 0, "view": 0, "format": "gif"},
        {},
    ):
        rs.append((f"image {q}"[:60], "GET", f"/v1/jobs/{jid}/images", {"params": q}))
    for r in ("bytes=5-1", "bytes=abc", f"bytes=0-{HUGE}", "bytes=999999999-", "items=0-1", "bytes=0-1,2-3,4-5"):
        rs.append((f"archive range {r[:20]}", "GET", f"/v1/jobs/{jid}/archive", {"headers": {"Range": r}}))
    for scene in (
        {"rect": [0, 0, 5]},
        {"rect": "x"},
        {"light_indices": [int(HUGE)], "view_indices": [0]},
        {"light_indices": [-1], "view_indices": [0]},
        {"lights": [[95, 0]], "view_indices": [0]},
        {"lights": [["a", 0]], "view_indices": [0]},
        {"interp": "cubic"},
        [],
        {"rect": [0, 0, 10**9, 10**9], "light_indices": [0], "view_indices": [0]},
    ):
        rs.append((f"subset {str(scene)[:40]}", "POST", f"/v1/jobs/{jid}/subset", {"json": scene}))
    return rs


def cancel_latency(c: httpx.Client, a, tmp: Path) -> list[tuple[str, str, float | None]]:
    """(job, stage, seconds from the DELETE to the worker's ``finished``) for each stage caught."""
    data = write(SynthSource("metal", a.size, builtin("ubo2003"), seed=1), tmp / "cancel.btf").read_bytes()
    uid = upload(c, data, chunk=8 << 20)["id"]
    register_ensemble(c, "bench", (10, 10, 81, 81))
    fixed = {"normalise": "off", "domain": "linear"}
    cases = [
        ("compress", "ingest", {"ensemble": "bench", **fixed}),
        ("compress, auto settings", "train", {}),
        ("compress, training", "train", {"samples": 8, "max_outer": 6, **fixed}),
        ("compress", "encode", {"ensemble": "bench", "tau": [400, 40, 40], **fixed}),
        ("compress", "report", {"ensemble": "bench", "tau": [40, 8, 8], **fixed}),
        ("compress, pca", "encode", {"codec": "pca"}),
        ("train", "train", {"samples": 8, "max_outer": 6}),
    ]
    out = []
    for name, stage, body in cases:
        if name == "train":
            r = c.post("/v1/ensembles", json={"name": "bench-t", "train": {"upload_ids": [uid], **body}})
        else:
            r = c.post("/v1/jobs", json={"upload_id": uid, **body})
        jid = r.json()["id"]
        while (j := c.get(f"/v1/jobs/{jid}").json())["stage"] != stage and j["state"] in ("queued", "running"):
            time.sleep(0.01)
        if j["state"] != "running":
            out.append((name, stage, None))
            continue
        time.sleep(0.3)  # into the stage, not at its first check
        asked = time.time()
        c.delete(f"/v1/jobs/{jid}")
        while (j := c.get(f"/v1/jobs/{jid}").json())["finished"] is None:
            time.sleep(0.01)
        out.append((name, f"{stage} ({j['stage']})", j["finished"] - asked))
        c.delete(f"/v1/jobs/{jid}")
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--fuzz", type=int, default=400, help="mutated valid files")
    ap.add_argument("--bomb-gb", type=float, default=1.0, help="inflated size of the zip bomb's member")
    ap.add_argument("--members", type=int, default=20000, help="members of the many-members zip")
    ap.add_argument("--size", type=int, default=60, help="texels per side of the material the cancels run on")
    a = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        write_exr(tmp / "a.exr", np.full((4, 4, 3), 0.5, np.float32))
        exr = (tmp / "a.exr").read_bytes()
        src = SynthSource("leather", 10, ring_set("l", [0, 40], [1, 5]), seed=1)
        members = [tarfile.TarInfo(n) for n in NAMES]
        for ti in members:
            ti.size = len(exr)
        valid = {
            "btf": write(src, tmp / "m.btf").read_bytes(),
            "npy": write(src, tmp / "m.npy").read_bytes(),
            "zip": bytes(_zip(dict.fromkeys(NAMES, exr))),
            "tar": _tar(members, exr),
        }
        s = Service(tmp / "svc", SPARSEBTF_TOKEN="hostile-bench").start()
        statuses: collections.Counter = collections.Counter()
        worst: list[tuple[float, str, int]] = []
        fives: list[str] = []
        accepted: list[str] = []  # requests of the catalogue that were answered 2xx
        try:
            c = httpx.Client(base_url=s.url, timeout=600, headers=TOKEN)
            pid = s.proc.pid
            idle = hwm_mib(pid)
            t0 = time.time()
            for name, data in files(a, exr, valid):
                hwm_mib(pid, reset=True)
                try:
                    r = upload(c, data)
                    if r.get("instance") or r.get("id"):
                        c.delete(r.get("instance") or f"/v1/uploads/{r['id']}")
                except httpx.HTTPError as err:  # counted as a failure, then a fresh connection
                    r = {"status": type(err).__name__}
                    fives.append(f"{name} ({r['status']})")
                    c = httpx.Client(base_url=s.url, timeout=600, headers=TOKEN)
                rss = hwm_mib(pid)
                code = r["status"]
                statuses[f"200 {r['state']}" if code == 200 else code] += 1
                if isinstance(code, int) and code >= 500:
                    fives.append(name)
                worst.append((rss, name, code))
            n_files = sum(statuses.values())
            ready = upload(c, valid["btf"])["id"]
            jid = c.post("/v1/jobs", json={"upload_id": ready, "codec": "pca"}).json()["id"]
            while c.get(f"/v1/jobs/{jid}").json()["state"] not in ("succeeded", "failed"):
                time.sleep(0.1)
            receiving = c.post("/v1/uploads", json={"size": 10}).json()["id"]
            reqs = requests(receiving, jid, ready)
            for name, method, path, kw in reqs:
                own = kw.pop("headers", {})
                headers = own if name.startswith(("auth", "no token")) else {**TOKEN, **own}
                try:
                    code = httpx.request(method, s.url + path, headers=headers, timeout=120, **kw).status_code
                except httpx.HTTPError as err:
                    code = type(err).__name__
                statuses[code] += 1
                if isinstance(code, int) and code < 300:
                    accepted.append(f"{name} -> {code}")
                if isinstance(code, int) and code >= 500:
                    fives.append(name)
            spent = time.time() - t0
            metrics = c.get("/metrics").text
            cancels = cancel_latency(c, a, tmp)
        finally:
            s.stop()
    print(f"bad inputs tried: {n_files} files and {len(reqs)} requests in {spent:.0f} s")
    print(f"{'status':<26}{'count':>7}")
    for k, v in sorted(statuses.items(), key=str):
        print(f"{k!s:<26}{v:>7}")
    print("requests answered 2xx (each is a valid reading of its request): " + "; ".join(accepted))
    print(f"5xx seen: {len(fives)}{' - ' + '; '.join(fives) if fives else ''}")
    print("service's own count: " + ", ".join(ln for ln in metrics.splitlines() if "http_responses_total{" in ln))
    print(f"\nservice peak RSS while checking an upload (idle: {idle:.0f} MiB); the five worst:")
    print(f"{'MiB':>7}  {'status':>6}  input")
    for rss, name, code in sorted(worst, key=lambda w: w[0], reverse=True)[:5]:
        print(f"{rss:>7.0f}  {code:>6}  {name}")
    print(f"median over all uploads: {np.median([w[0] for w in worst]):.0f} MiB")
    print(f"\ncancel latency ({a.size} x {a.size} metal, 81 x 81 directions): DELETE -> the worker's 'finished'")
    print(f"{'job':<26}{'stage (at the end)':<22}{'seconds':>8}")
    for name, stage, dt in cancels:
        print(f"{name:<26}{stage:<22}{'missed' if dt is None else f'{dt:.2f}':>8}")


if __name__ == "__main__":
    main()
