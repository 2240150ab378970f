"""``sparsebtf serve``: the service's command, registered with the library's CLI through the
``sparsebtf.commands`` entry point (the library never imports the service)."""

from __future__ import annotations

import argparse

from sparsebtf.errors import ParameterError


def cmd_serve(a: argparse.Namespace) -> None:
    """Run the HTTP service under uvicorn with settings from the environment and these flags."""
    import uvicorn
    from pydantic import ValidationError

    from .app import create_app
    from .config import Settings

    given = {
        k: getattr(a, k) for k in ("host", "port", "workers", "token", "max_upload_bytes") if getattr(a, k) is not None
    }
    if a.data is not None:
        given["data_dir"] = a.data
    if a.scheduler is not None:
        given["dask_scheduler"] = a.scheduler
    try:
        settings = Settings(**given)
    except ValidationError as err:
        e = err.errors()[0]
        raise ParameterError(f"setting {'.'.join(map(str, e['loc']))} = {e.get('input')!r}: {e['msg']}") from None
    uvicorn.run(create_app(settings), host=settings.host, port=settings.port, log_level="warning")


def register(add) -> None:
    """Add ``serve`` to the ``sparsebtf`` parser (``add(name, fn, help)`` gives a subparser)."""
    s = add("serve", cmd_serve, "run the HTTP service (settings: SPARSEBTF_* environment variables)")
    s.add_argument("--host", default=None)
    s.add_argument("--port", type=int, default=None)
    s.add_argument("--data", default=None, help="data directory (uploads, jobs, SQLite)")
    s.add_argument("--workers", type=int, default=None)
    s.add_argument("--token", default=None, help="bearer token required on every route but /healthz")
    s.add_argument("--max-upload-bytes", type=int, default=None)
    s.add_argument(
        "--scheduler",
        default=None,
        help="run jobs' batches on Dask: tcp://HOST:PORT, or local:N worker processes (SPARSEBTF_DASK_SCHEDULER)",
    )
