"""The worker processes and the supervisor that keeps them alive.

A worker can die however well it guards its jobs (the OOM killer, SIGKILL, a crash in native
code). The supervisor notices within :data:`SUPERVISE_SECONDS`, puts the job it was running back
in the queue - it resumes from its checkpoint - and starts a new worker in its slot. A job that
has killed :data:`MAX_DEATHS` workers fails instead, so no input can keep the service down.
"""

from __future__ import annotations

import asyncio
import logging
import multiprocessing
import time

from .config import Settings
from .store import JobStore
from .worker import worker_main

log = logging.getLogger("sparsebtf.service")
#: How often the supervisor looks for dead workers.
SUPERVISE_SECONDS = 0.5
#: A job whose worker dies this many times fails instead of being requeued again.
MAX_DEATHS = 3


class Workers:
    """``settings.workers`` worker processes, their restarts, and the deaths per job."""

    def __init__(self, settings: Settings, db: JobStore):
        self.settings, self.db = settings, db
        self.procs: list[multiprocessing.Process] = []
        self.restarts = 0
        self._deaths: dict[str, int] = {}
        self._ctx = multiprocessing.get_context("spawn")

    @property
    def alive(self) -> int:
        return sum(p.is_alive() for p in self.procs)

    def _spawn(self, i: int) -> multiprocessing.Process:
        pr = self._ctx.Process(target=worker_main, args=(self.settings, i), daemon=True)
        pr.start()
        return pr

    def start(self) -> None:
        self.db.requeue_running()  # no worker is alive yet: jobs left running by a killed service
        self.procs = [self._spawn(i) for i in range(self.settings.workers)]

    def replace_dead(self) -> None:
        """One supervisor round: every dead worker replaced, its job requeued (or failed)."""
        for i, pr in enumerate(self.procs):
            if pr.is_alive():
                continue
            log.error("worker %d (pid %s) died with exit code %s; restarting it", i, pr.pid, pr.exitcode)
            jid = self.db.running_on(i)
            if jid is not None:
                self._deaths[jid] = self._deaths.get(jid, 0) + 1
                if self._deaths[jid] >= MAX_DEATHS:
                    why = f"the worker running this job died {self._deaths[jid]} times (killed or crashed)"
                    self.db.update_job(jid, state="failed", error=why, finished=time.time())
                else:
                    self.db.requeue(jid)
            self.procs[i] = self._spawn(i)
            self.restarts += 1

    async def supervise(self) -> None:
        while True:
            await asyncio.sleep(SUPERVISE_SECONDS)
            try:
                self.replace_dead()
            except Exception:  # e.g. the database busy past its timeout: the next round retries
                log.exception("supervisor round failed")

    def stop(self) -> None:
        for pr in self.procs:
            pr.terminate()
        for pr in self.procs:
            pr.join(5)
