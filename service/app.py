"""The HTTP service: ``create_app(settings)`` builds the FastAPI app; nothing is built at import.

Uploads stream to disk; jobs are rows in SQLite that worker processes claim; results are files in
the job's directory (:mod:`.paths`). Every error is an RFC 9457 problem (:mod:`.problems`).
"""

from __future__ import annotations

import asyncio
import logging
import multiprocessing
import time
from contextlib import asynccontextmanager

from fastapi import Depends, FastAPI

from . import problems
from .config import Settings
from .deps import auth
from .paths import Layout
from .routes import ensembles, jobs, system, uploads
from .store import JobStore
from .worker import worker_main

log = logging.getLogger("sparsebtf.service")
#: How often the supervisor looks for dead workers.
SUPERVISE_SECONDS = 0.5
#: A job whose worker dies this many times fails instead of being requeued again.
MAX_DEATHS = 3


def create_app(settings: Settings | None = None) -> FastAPI:
    """The app over ``settings`` (default: from the environment), with its worker processes
    started by the lifespan and handed the same settings object."""
    settings = settings or Settings()
    layout = Layout(settings.data_dir)
    layout.create()
    db = JobStore(layout.db)
    workers: list[multiprocessing.Process] = []

    ctx = multiprocessing.get_context("spawn")

    def spawn(i: int) -> multiprocessing.Process:
        pr = ctx.Process(target=worker_main, args=(settings, i), daemon=True)
        pr.start()
        return pr

    deaths: dict[str, int] = {}

    async def supervise() -> None:
        """Replace a worker that died (a crash, the OOM killer, a SIGKILL): its running job goes
        back to the queue and resumes from its checkpoint in the new worker, unless it has now
        killed :data:`MAX_DEATHS` workers (then it fails, so it cannot take the service down)."""
        while True:
            await asyncio.sleep(SUPERVISE_SECONDS)
            for i, pr in enumerate(workers):
                if pr.is_alive():
                    continue
                log.error("worker %d (pid %s) died with exit code %s; restarting it", i, pr.pid, pr.exitcode)
                jid = db.running_on(i)
                if jid is not None:
                    deaths[jid] = deaths.get(jid, 0) + 1
                    if deaths[jid] >= MAX_DEATHS:
                        why = f"the worker running this job died {deaths[jid]} times (killed or crashed)"
                        db.update_job(jid, state="failed", error=why, finished=time.time())
                    else:
                        db.requeue(jid)
                workers[i] = spawn(i)
                app.state.restarts += 1

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        db.requeue_running()
        workers.extend(spawn(i) for i in range(settings.workers))
        watcher = asyncio.create_task(supervise())
        yield
        watcher.cancel()
        for pr in workers:
            pr.terminate()
        for pr in workers:
            pr.join(5)

    app = FastAPI(
        title="sparsebtf",
        version="0.1.0",
        lifespan=lifespan,
        description="SparseBTF compression of BTFs: uploads, jobs, archives, error reports, angular images.",
    )
    app.state.settings, app.state.db, app.state.layout, app.state.workers = settings, db, layout, workers
    app.state.restarts = 0
    problems.install(app)
    guarded = [Depends(auth)]
    for r in (uploads.router, jobs.router, ensembles.router, system.router):
        app.include_router(r, dependencies=guarded)
    app.include_router(system.public)
    return app
