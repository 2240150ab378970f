"""RFC 9457 problem details: the one error shape of every response, and the handlers that turn
exceptions into it. Titles are human phrases; details name the field, the value and the fault."""

from __future__ import annotations

import logging

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException

from sparsebtf.errors import SparseBTFError

PROBLEM = "application/problem+json"
log = logging.getLogger("sparsebtf.service")
HTTP_TITLES = {
    400: "Bad request",
    401: "Unauthorized",
    404: "Not found",
    405: "Method not allowed",
    409: "Conflict",
    413: "Request too large",
    416: "Range not satisfiable",
    422: "Invalid request",
}


class Problem(Exception):
    """Raised by a route: becomes a problem response with this status, title and detail."""

    def __init__(self, status: int, title: str, detail: str):
        super().__init__(detail)
        self.status, self.title, self.detail = status, title, detail


def problem_response(status: int, title: str, detail: str, instance: str = "") -> JSONResponse:
    body = {"type": "about:blank", "title": title, "status": status, "detail": detail, "instance": instance}
    return JSONResponse(body, status_code=status, media_type=PROBLEM)


def library_status(err: SparseBTFError) -> int:
    """The HTTP status of a library error: bad input is 422, an unusable backend 503."""
    from sparsebtf.errors import BackendUnavailableError

    return 503 if isinstance(err, BackendUnavailableError) else 422


def install(app: FastAPI) -> None:
    """Register the handlers: every error the app can raise leaves as a problem."""

    @app.exception_handler(Problem)
    async def _problem(request: Request, exc: Problem):
        return problem_response(exc.status, exc.title, exc.detail, request.url.path)

    @app.exception_handler(StarletteHTTPException)
    async def _http(request: Request, exc: StarletteHTTPException):
        return problem_response(
            exc.status_code, HTTP_TITLES.get(exc.status_code, "HTTP error"), str(exc.detail), request.url.path
        )

    @app.exception_handler(RequestValidationError)
    async def _validation(request: Request, exc: RequestValidationError):
        errs = "; ".join(f"{'.'.join(str(p) for p in e['loc'])}: {e['msg']}" for e in exc.errors())
        return problem_response(422, "Invalid request", errs, request.url.path)

    @app.exception_handler(SparseBTFError)
    async def _library(request: Request, exc: SparseBTFError):
        return problem_response(library_status(exc), exc.title, str(exc), request.url.path)

    @app.exception_handler(Exception)
    async def _internal(request: Request, exc: Exception):
        log.error("%s %s failed", request.method, request.url.path, exc_info=exc)
        # Starlette answers these from its outermost middleware, past the response counter.
        counts = request.app.state.responses
        counts["5xx"] = counts.get("5xx", 0) + 1
        return problem_response(
            500, "Internal error", "the service failed on this request; it has been logged", request.url.path
        )
