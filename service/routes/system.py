"""Health and metrics."""

from __future__ import annotations

import json

from fastapi import APIRouter, Request
from fastapi.responses import PlainTextResponse

from sparsebtf.backends import OPERATIONS

from ..deps import Paths
from ..problems import WORKERS_DOWN, Problem
from ..schemas import PROBLEMS


class CountResponses:
    """ASGI middleware: responses counted by status class (``counts``: '2xx' -> n), so an operator
    sees how many requests were refused (4xx) and how many failed (5xx, the goal is none)."""

    def __init__(self, app, counts: dict[str, int]):
        self.app, self.counts = app, counts

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)

        async def counted(message):
            if message["type"] == "http.response.start":
                key = f"{message['status'] // 100}xx"
                self.counts[key] = self.counts.get(key, 0) + 1
            await send(message)

        await self.app(scope, receive, counted)


public = APIRouter(tags=["system"])  # no token: load balancers probe it
router = APIRouter(tags=["system"])


@public.get("/healthz", responses={503: {"description": "fewer workers alive than configured"}})
def healthz(request: Request) -> dict:
    """ok while every configured worker is alive; 503 with the reason while the supervisor
    replaces a dead one (within a second)."""
    workers = request.app.state.workers
    alive, wanted = workers.alive, workers.settings.workers
    if alive < wanted:
        raise Problem(WORKERS_DOWN, f"{alive} of {wanted} workers alive; a dead worker is being replaced")
    out = {"status": "ok", "workers_alive": alive, "worker_restarts": workers.restarts, "executor": "local"}
    out["token_required"] = bool(workers.settings.tokens)  # what the console asks for before calling /v1
    link = request.app.state.cluster
    return out if link is None else out | link.info()


@router.get("/metrics", response_class=PlainTextResponse, responses={401: PROBLEMS[401]})
def metrics(request: Request, layout: Paths) -> str:
    """Prometheus text, over all tenants: queue depth, jobs per state, encode rate, backend
    fallbacks per operation, HTTP responses per status class."""
    db = request.app.state.db
    counts = db.counts()
    lines = [
        "# TYPE sparsebtf_queue_depth gauge",
        f"sparsebtf_queue_depth {counts.get('queued', 0)}",
        "# TYPE sparsebtf_jobs gauge",
    ]
    for state in ("queued", "running", "succeeded", "failed", "cancelled"):
        lines.append(f'sparsebtf_jobs{{state="{state}"}} {counts.get(state, 0)}')
    rates, fallbacks = [], {}
    for j in db.jobs():
        for op, n in json.loads(j.get("fallbacks") or "{}").items():
            fallbacks[op] = fallbacks.get(op, 0) + n
        t = json.loads(j["timings"] or "{}")
        rep = layout.result(j["id"], "report.json")
        if j["state"] == "succeeded" and t.get("encode") and rep.exists():
            info = json.loads(rep.read_text())
            if "storage" in info:
                rates.append(info["storage"]["total_bytes"] / t["encode"])
    lines += [
        "# TYPE sparsebtf_encode_archive_bytes_per_second gauge",
        f"sparsebtf_encode_archive_bytes_per_second {sum(rates) / len(rates) if rates else 0}",
        "# TYPE sparsebtf_backend_fallbacks_total counter",
    ]
    for op in OPERATIONS:
        lines.append(f'sparsebtf_backend_fallbacks_total{{operation="{op}"}} {fallbacks.get(op, 0)}')
    lines.append("# TYPE sparsebtf_http_responses_total counter")
    for key in ("2xx", "3xx", "4xx", "5xx"):
        lines.append(f'sparsebtf_http_responses_total{{class="{key}"}} {request.app.state.responses.get(key, 0)}')
    return "\n".join(lines) + "\n"
