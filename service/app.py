"""The HTTP service: ``create_app(settings)`` builds the FastAPI app; nothing is built at import.

Uploads stream to disk; jobs are rows in SQLite that worker processes claim; results are files in
the job's directory (:mod:`.paths`). Every error is an RFC 9457 problem (:mod:`.problems`).
"""

from __future__ import annotations

import asyncio
from contextlib import asynccontextmanager

from fastapi import Depends, FastAPI

from . import problems
from .config import Settings
from .deps import auth
from .paths import Layout
from .routes import console, ensembles, jobs, problem_pages, system, uploads
from .store import JobStore
from .supervisor import Workers


def create_app(settings: Settings | None = None) -> FastAPI:
    """The app over ``settings`` (default: from the environment), with its worker processes
    started by the lifespan and handed the same settings object."""
    settings = settings or Settings()
    layout = Layout(settings.data_dir)
    layout.create()
    db = JobStore(layout.db)
    workers = Workers(settings, db)

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        link = None
        if settings.dask_scheduler:
            from .cluster import ClusterLink

            link = ClusterLink(settings.dask_scheduler)
            address = await link.start()  # local:N: the cluster starts now, the jobs get its address
            workers.settings = settings.model_copy(update={"dask_scheduler": address})
        app.state.cluster = link
        workers.start()
        tasks = [
            asyncio.create_task(workers.supervise()),
            asyncio.create_task(uploads.expire_forever(settings, db, layout)),
        ]
        yield
        for t in tasks:
            t.cancel()
        workers.stop()
        if link is not None:
            await link.stop()

    app = FastAPI(
        title="sparsebtf",
        version="0.1.0",
        lifespan=lifespan,
        description="SparseBTF compression of BTFs: uploads, jobs, archives, error reports, angular images.",
    )
    app.state.settings, app.state.db, app.state.layout, app.state.workers = settings, db, layout, workers
    problems.install(app)
    app.state.responses = {}
    app.add_middleware(system.CountResponses, counts=app.state.responses)
    guarded = [Depends(auth)]
    for r in (uploads.router, jobs.router, ensembles.router, system.router):
        app.include_router(r, dependencies=guarded)
    app.include_router(system.public)
    app.include_router(problem_pages.router)
    console.install(app)
    return app
