"""Poll latency of the service with a job encoding, against the same service idle.

Starts the service on 127.0.0.1 with one worker, starts a job that encodes for a while, and fires
bursts of 50 concurrent ``GET /v1/jobs/{id}`` (httpx, a connection each). Bursts alternate between
the worker running and the worker stopped by SIGSTOP, so both conditions see the same job, the same
process and the same machine load. The target (issue 5) is p99 < 200 ms with a job encoding.

    python bench/poll.py --bursts 10
"""

from __future__ import annotations

import argparse
import os
import signal
import sys
import tempfile
import time
from pathlib import Path

import httpx
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from service_helpers import Service, poll_burst, start_encoding_job  # noqa: E402


def worker_pids(pid: int) -> list[int]:
    """The service's worker processes (multiprocessing spawn children, not its resource tracker)."""
    kids = Path(f"/proc/{pid}/task/{pid}/children").read_text().split()
    return [int(k) for k in kids if b"spawn_main" in Path(f"/proc/{k}/cmdline").read_bytes()]


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--bursts", type=int, default=10, help="bursts per condition")
    ap.add_argument("--polls", type=int, default=50, help="concurrent polls per burst")
    ap.add_argument("--size", type=int, default=80, help="texels per side of the synthetic material encoded")
    a = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        s = Service(Path(tmp) / "svc").start()
        try:
            c = httpx.Client(base_url=s.url, timeout=60)
            jid = start_encoding_job(c, Path(tmp), size=a.size)
            workers = worker_pids(s.proc.pid)
            if not workers:
                sys.exit("poll.py: no worker process found under the service")
            stats: dict[str, list[tuple[float, float]]] = {"encoding": [], "idle": []}
            for i in range(2 * a.bursts):
                cond = "encoding" if i % 2 == 0 else "idle"
                for w in workers:
                    os.kill(w, signal.SIGCONT if cond == "encoding" else signal.SIGSTOP)
                time.sleep(0.3)  # the stopped worker's cores go idle; the resumed one is busy again
                lat, answers = poll_burst(s.url, f"/v1/jobs/{jid}", a.polls)
                if any(r["stage"] != "encode" for r in answers):
                    break  # the encoding ended: later bursts would not be "encoding"
                stats[cond].append((float(np.median(lat)), float(np.percentile(lat, 99))))
            for w in workers:
                os.kill(w, signal.SIGCONT)
            state = c.get(f"/v1/jobs/{jid}").json()
            print(
                f"{a.polls} concurrent polls per burst; bursts inside the encode stage: "
                f"{len(stats['encoding'])} encoding, {len(stats['idle'])} idle; job then {state['state']} "
                f"({state['stage']}, progress {state['progress']:.2f})"
            )
            print(f"{'condition':<10}{'median ms':>11}{'p99 ms (median of bursts)':>28}{'p99 ms (worst)':>16}")
            rows = {}
            for cond, v in stats.items():
                med, p99 = np.array(v).T
                rows[cond] = float(np.median(p99))
                print(f"{cond:<10}{np.median(med) * 1e3:>11.1f}{rows[cond] * 1e3:>28.1f}{p99.max() * 1e3:>16.1f}")
            print(
                f"p99 encoding / idle: {rows['encoding'] / rows['idle']:.2f}; target p99 < 200 ms with a job "
                f"encoding: {'met' if rows['encoding'] < 0.2 else 'NOT met'} at the median burst"
            )
            c.delete(f"/v1/jobs/{jid}")
        finally:
            s.stop()


if __name__ == "__main__":
    main()
