"""The HTTP service: ``create_app(settings)`` builds the FastAPI app; nothing is built at import.

Uploads stream to disk; jobs are rows in SQLite that worker processes claim; results are files in
the job's directory (:mod:`.paths`). Every error is an RFC 9457 problem (:mod:`.problems`).
"""

from __future__ import annotations

import multiprocessing
from contextlib import asynccontextmanager

from fastapi import Depends, FastAPI

from . import problems
from .config import Settings
from .deps import auth
from .paths import Layout
from .routes import ensembles, jobs, system, uploads
from .store import JobStore
from .worker import worker_main


def create_app(settings: Settings | None = None) -> FastAPI:
    """The app over ``settings`` (default: from the environment), with its worker processes
    started by the lifespan and handed the same settings object."""
    settings = settings or Settings()
    layout = Layout(settings.data_dir)
    layout.create()
    db = JobStore(layout.db)
    workers: list[multiprocessing.Process] = []

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        db.requeue_running()
        ctx = multiprocessing.get_context("spawn")
        for i in range(settings.workers):
            pr = ctx.Process(target=worker_main, args=(settings, i), daemon=True)
            pr.start()
            workers.append(pr)
        yield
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
    problems.install(app)
    guarded = [Depends(auth)]
    for r in (uploads.router, jobs.router, ensembles.router, system.router):
        app.include_router(r, dependencies=guarded)
    app.include_router(system.public)
    return app
