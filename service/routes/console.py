"""The web console: static HTML, CSS and JavaScript from the package (no build step, no CDN),
served at ``/`` without a token; the page talks to the same ``/v1`` API with the token the user
types (kept in the browser session only)."""

from __future__ import annotations

from pathlib import Path

from fastapi import APIRouter, FastAPI
from fastapi.responses import FileResponse
from fastapi.staticfiles import StaticFiles

FILES = Path(__file__).resolve().parents[1] / "console"
router = APIRouter(include_in_schema=False)


@router.get("/")
def index() -> FileResponse:
    return FileResponse(FILES / "index.html", media_type="text/html", headers={"Cache-Control": "no-cache"})


def install(app: FastAPI) -> None:
    """The page at ``/`` and its scripts and styles under ``/console/``."""
    app.include_router(router)
    app.mount("/console", StaticFiles(directory=FILES), name="console")
