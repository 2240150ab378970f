"""A real Dask cluster on 127.0.0.1: a ``dask scheduler`` and ``dask worker`` processes, for the
cluster tests and ``bench/scale.py``."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

from sparsebtf.cluster import LOCAL_HTTP, connect

from .blas import ONE_BLAS_THREAD


class Cluster:
    """``workers`` worker processes of one thread each, without nannies (a SIGKILLed worker stays
    dead), each started in ``cwd`` (a relative path the client uses is then not theirs)."""

    def __init__(self, folder: Path, workers: int = 2, cwd: Path | None = None):
        self.folder, self.n, self.cwd = folder, workers, cwd or folder
        self.file = folder / "scheduler.json"
        self.scheduler: subprocess.Popen | None = None
        self.workers: list[subprocess.Popen] = []

    def _spawn(self, *args: str) -> subprocess.Popen:
        # What a nanny would set (one BLAS thread per single-threaded worker), since these run without one.
        env = {**os.environ, **ONE_BLAS_THREAD}
        log = open(self.folder / f"{args[0]}-{len(self.workers)}.log", "ab")
        return subprocess.Popen(
            [sys.executable, "-m", "dask", *args], cwd=self.cwd, env=env, stdout=log, stderr=log, start_new_session=True
        )

    def start(self) -> Cluster:
        self.folder.mkdir(parents=True, exist_ok=True)
        self.file.unlink(missing_ok=True)
        self.scheduler = self._spawn(
            "scheduler",
            "--host",
            "127.0.0.1",
            "--port",
            "0",
            "--no-dashboard",
            "--dashboard-address",
            LOCAL_HTTP,
            "--scheduler-file",
            str(self.file),
        )
        deadline = time.time() + 60
        while not self.file.exists() and time.time() < deadline:
            time.sleep(0.1)
        for _ in range(self.n):
            self.add_worker()
        self.wait_for_workers(self.n)
        return self

    def add_worker(self) -> subprocess.Popen:
        w = self._spawn(
            "worker",
            "--scheduler-file",
            str(self.file),
            "--host",
            "127.0.0.1",
            "--nthreads",
            "1",
            "--no-nanny",
            "--no-dashboard",
            "--dashboard-address",
            LOCAL_HTTP,
        )
        self.workers.append(w)
        return w

    @property
    def address(self) -> str:
        return json.loads(self.file.read_text())["address"]

    def wait_for_workers(self, n: int) -> None:
        with connect(self.address) as c:
            c.wait_for_workers(n, timeout=60)

    def on_scheduler(self, fn: Callable):
        """``fn(dask_scheduler)``, run in the scheduler's process."""
        with connect(self.address) as c:
            return c.run_on_scheduler(fn)

    def cross_handshakes(self, n: int) -> None:
        """Cross the next ``n`` clients' handshakes with a broadcast, as another client's keys
        cancelled at that moment do; :meth:`crossings_left` says how many are still to come."""

        def install(dask_scheduler) -> None:
            from distributed.diagnostics.plugin import SchedulerPlugin

            class Crossing(SchedulerPlugin):
                name, left = "crossing", n

                def add_client(self, scheduler, client: str) -> None:
                    if self.left > 0:  # sent after the new client's stream-start, in its batch
                        self.left -= 1
                        scheduler.loop.add_callback(scheduler.report, {"op": "cancelled-keys", "keys": []})

            dask_scheduler.add_plugin(Crossing(), name="crossing")

        self.on_scheduler(install)

    def crossings_left(self) -> int:
        return self.on_scheduler(lambda dask_scheduler: dask_scheduler.plugins["crossing"].left)

    def kill_scheduler(self) -> None:
        assert self.scheduler is not None
        os.killpg(self.scheduler.pid, signal.SIGKILL)
        self.scheduler.wait(10)

    def stop(self) -> None:
        for p in [*self.workers, self.scheduler]:
            if p is not None and p.poll() is None:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait(10)
