"""Health and metrics."""

from __future__ import annotations

import json

from fastapi import APIRouter, Request
from fastapi.responses import PlainTextResponse

from ..deps import DB, Paths
from ..problems import Problem
from ..schemas import PROBLEMS

public = APIRouter(tags=["system"])  # no token: load balancers probe it
router = APIRouter(tags=["system"])


@public.get("/healthz", responses={503: {"description": "fewer workers alive than configured"}})
def healthz(request: Request) -> dict:
    """ok while every configured worker is alive; 503 with the reason while the supervisor
    replaces a dead one (within a second)."""
    workers = request.app.state.workers
    alive, wanted = workers.alive, workers.settings.workers
    if alive < wanted:
        raise Problem(503, "Workers down", f"{alive} of {wanted} workers alive; a dead worker is being replaced")
    return {"status": "ok", "workers_alive": alive, "worker_restarts": workers.restarts}


@router.get("/metrics", response_class=PlainTextResponse, responses={401: PROBLEMS[401]})
def metrics(db: DB, layout: Paths) -> str:
    """Prometheus text: queue depth, jobs per state, encode rate, backend fallbacks per operation."""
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
    for op in ("project", "select", "encode", "reconstruct", "angular"):
        lines.append(f'sparsebtf_backend_fallbacks_total{{operation="{op}"}} {fallbacks.get(op, 0)}')
    return "\n".join(lines) + "\n"
