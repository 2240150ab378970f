"""Upload throughput and the service's memory while receiving a large upload.

Starts the service on 127.0.0.1 and streams --gb gigabytes from a generator (the client never holds
the file either) as one PATCH with Content-Range covering all but the last byte - so the timing is
the receiving alone, not the format validation that completes an upload - and reports MB/s and
the service process's peak RSS (VmHWM).

    python bench/upload.py --gb 2
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import httpx

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from service_helpers import Service  # noqa: E402


def peak_rss_mib(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--gb", type=float, default=2.0)
    a = ap.parse_args()
    total = int(a.gb * 2**30)
    block = b"\0" * (1 << 20)
    with tempfile.TemporaryDirectory() as tmp:
        s = Service(Path(tmp)).start()
        try:
            c = httpx.Client(base_url=s.url, timeout=600)
            uid = c.post("/v1/uploads", json={"size": total + 1}).json()["id"]
            before = peak_rss_mib(s.proc.pid)

            def body():
                sent = 0
                while sent < total:
                    n = min(len(block), total - sent)
                    yield block[:n]
                    sent += n

            t = time.perf_counter()
            r = c.patch(
                f"/v1/uploads/{uid}",
                content=body(),
                headers={"Content-Range": f"bytes 0-{total - 1}/{total + 1}", "Content-Length": str(total)},
            )
            dt = time.perf_counter() - t
            print(f"{'upload':<10}{'MiB':>8}{'seconds':>9}{'MB/s':>8}{'service peak RSS MiB (before -> after)':>42}")
            print(
                f"{'PATCH':<10}{total / 2**20:>8.0f}{dt:>9.1f}{total / dt / 1e6:>8.0f}{before:>30.0f} -> {peak_rss_mib(s.proc.pid):.0f}"
            )
            print(f"response: {r.status_code}, offset {r.json().get('offset')}")
        finally:
            s.stop()


if __name__ == "__main__":
    main()
