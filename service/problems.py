"""RFC 9457 problem details: the one error shape of every response, the kinds of problem the
service answers with, and the handlers that turn exceptions into them.

Each kind is a :class:`ProblemType`: its ``type`` URI is ``<service>/problems/<slug>``, which
serves a page saying what it means and what to do, and its title is the same on every occurrence
(RFC 9457 section 3.1.3). Problems without a kind of their own (an unknown route, a wrong method,
an internal failure) are ``about:blank`` with the HTTP status phrase as their title, as the RFC
asks. Details name the field, the value and the fault.
"""

from __future__ import annotations

import functools
import http
import logging
import re
from dataclasses import dataclass

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException

from sparsebtf.errors import BackendUnavailableError, ClusterError, FormatError, ParameterError, SparseBTFError

PROBLEM = "application/problem+json"
log = logging.getLogger("sparsebtf.service")


@dataclass(frozen=True)
class ProblemType:
    """One kind of problem: the last segment of its type URI, its title, its HTTP status and
    what it means (its documentation page)."""

    slug: str
    title: str
    status: int
    about: str


def _library(cls: type[SparseBTFError]) -> ProblemType:
    """A library error class as a kind of problem: its title, 503 where the service lacks a
    resource (a backend, the cluster), else 422 (the request's data or parameters)."""
    status = 503 if issubclass(cls, (BackendUnavailableError, ClusterError)) else 422
    slug = re.sub(r"[^a-z0-9]+", "-", cls.title.lower()).strip("-")
    return ProblemType(slug, cls.title, status, " ".join((cls.__doc__ or cls.title).split()))


@functools.cache
def library_types() -> dict[type[SparseBTFError], ProblemType]:
    """Every library error class (the root and all its subclasses) -> its kind of problem."""
    out, todo = {}, [SparseBTFError]
    while todo:
        cls = todo.pop()
        out[cls] = _library(cls)
        todo.extend(cls.__subclasses__())
    return out


def library_type(err: SparseBTFError) -> ProblemType:
    """The kind of problem a library error is: that of its nearest class with a kind."""
    kinds = library_types()
    return next(kinds[c] for c in type(err).__mro__ if c in kinds)


UNAUTHORIZED = ProblemType(
    "unauthorized",
    "Unauthorized",
    401,
    "The request needs the header `Authorization: Bearer <token>` with one of the service's tokens (SPARSEBTF_TOKENS).",
)
JSON_TOO_LARGE = ProblemType(
    "request-too-large",
    "Request too large",
    413,
    "A JSON body is longer than SPARSEBTF_MAX_JSON_BYTES. Large data goes through uploads, not JSON bodies.",
)
INVALID_JSON = ProblemType("invalid-json", "Invalid JSON", 400, "The request body is not valid JSON.")
INVALID_REQUEST = ProblemType(
    "invalid-request",
    "Invalid request",
    422,
    "A path or query parameter is missing or has the wrong type; the detail names each one (location: message).",
)
INVALID_PARAMETER = library_types()[ParameterError]
UNREADABLE_FILE = library_types()[FormatError]
UNKNOWN = {
    what: ProblemType(
        f"unknown-{what}",
        f"Unknown {what}",
        404,
        f"No {what} with this id or name exists for this token: it never "
        f"existed, was deleted (or expired), or belongs to another token.",
    )
    for what in ("upload", "job", "ensemble")
}
UPLOAD_TOO_LARGE = ProblemType(
    "upload-too-large",
    "Upload too large",
    413,
    "The upload's declared or received size is larger than the "
    "service's limit for one upload (SPARSEBTF_MAX_UPLOAD_BYTES).",
)
QUOTA_EXCEEDED = ProblemType(
    "quota-exceeded",
    "Quota exceeded",
    413,
    "The bytes held by this token's uploads would pass its quota "
    "(SPARSEBTF_QUOTA_BYTES). Delete uploads that are no longer needed, then try again.",
)
BODY_STALLED = ProblemType(
    "request-body-stalled",
    "Request body stalled",
    408,
    "No bytes of the body arrived for the body timeout "
    "(SPARSEBTF_BODY_TIMEOUT). The bytes that did arrive are kept: HEAD on the upload gives the offset to resume at.",
)
BAD_CONTENT_RANGE = ProblemType(
    "bad-content-range",
    "Bad Content-Range",
    400,
    "A PATCH of an upload needs `Content-Range: bytes START-END/TOTAL` "
    "(TOTAL may be `*`), a non-empty range inside TOTAL, and a TOTAL equal to the declared size, if one was declared.",
)
CONTENT_RANGE_MISMATCH = ProblemType(
    "content-range-mismatch",
    "Content-Range mismatch",
    409,
    "The chunk does not start where the upload ends (a gap "
    "or an overlap). HEAD on the upload gives the offset (Upload-Offset) to send next.",
)
CHUNK_TOO_LONG = ProblemType(
    "chunk-larger-than-its-range",
    "Chunk larger than its range",
    400,
    "The chunk's body holds more bytes than its Content-Range announced.",
)
INCOMPLETE_CHUNK = ProblemType(
    "incomplete-chunk",
    "Incomplete chunk",
    400,
    "The chunk's body ended before the end of its Content-Range. The "
    "bytes that arrived are kept; resume at the offset the detail names.",
)
UPLOAD_BUSY = ProblemType(
    "upload-busy",
    "Upload busy",
    409,
    "Another request is writing this upload now. Wait for it, then ask HEAD for the offset.",
)
UPLOAD_COMPLETE = ProblemType(
    "upload-complete",
    "Upload complete",
    409,
    "The upload already holds all its bytes (or was refused): it takes no more. Create a new upload.",
)
SIZE_MISMATCH = ProblemType(
    "size-mismatch",
    "Size mismatch",
    422,
    "The upload received a different number of bytes than it declared. The upload is marked invalid; create a new one.",
)
CHECKSUM_MISMATCH = ProblemType(
    "checksum-mismatch",
    "Checksum mismatch",
    422,
    "The SHA-256 of the received bytes differs from the one declared. The upload is marked invalid; create a new one.",
)
UPLOAD_IN_USE = ProblemType(
    "upload-in-use", "Upload in use", 409, "A queued or running job reads this upload. Cancel the job first."
)
UPLOAD_NOT_USABLE = ProblemType(
    "upload-not-usable",
    "Upload not usable",
    409,
    "A job needs an upload that is complete and was accepted as a BTF "
    "(state ready); this one is still receiving, was refused, or is an ensemble.",
)
UPLOAD_NOT_AN_ENSEMBLE = ProblemType(
    "upload-not-an-ensemble",
    "Upload not an ensemble",
    409,
    "Importing an ensemble needs a complete upload of a .sbens file created with kind 'ensemble'.",
)
MISMATCHED_UPLOADS = ProblemType(
    "mismatched-uploads",
    "Mismatched uploads",
    422,
    "The uploads of one training job must share their light and view sampling.",
)
JOB_NOT_RETRYABLE = ProblemType(
    "job-not-retryable",
    "Job not retryable",
    409,
    "Only a failed or cancelled job whose uploads still exist can be retried.",
)
JOB_NOT_FINISHED = ProblemType(
    "job-not-finished",
    "Job not finished",
    409,
    "A job's results exist once it has succeeded; poll the job (or its events) until then.",
)
NO_SUCH_RESULT = ProblemType(
    "no-such-result",
    "No such result",
    404,
    "The job succeeded but has no result of this name (a training job has no archive, a compress job no ensemble).",
)
BAD_RANGE = ProblemType(
    "bad-range-header",
    "Bad Range header",
    400,
    "The Range header of a download is malformed or too long (at most 1024 characters); use `Range: bytes=START-END`.",
)
RANGE_NOT_SATISFIABLE = ProblemType(
    "range-not-satisfiable", "Range not satisfiable", 416, "The requested byte range lies outside the archive."
)
MISSING_DIRECTION = ProblemType(
    "missing-direction",
    "Missing direction",
    400,
    "An image request needs light and view indices, or theta_l, phi_l, theta_v and phi_v in degrees.",
)
WORKERS_DOWN = ProblemType(
    "workers-down",
    "Workers down",
    503,
    "Fewer workers are alive than configured; the supervisor replaces a dead one within a second. Retry shortly.",
)


def all_types() -> dict[str, ProblemType]:
    """slug -> kind, for the documentation pages; slugs and titles are unique (checked)."""
    kinds = [v for v in globals().values() if isinstance(v, ProblemType)]
    kinds += list(UNKNOWN.values()) + list(library_types().values())
    out = {k.slug: k for k in kinds}
    assert len({k.title for k in out.values()}) == len(out), "two kinds of problem share a title"
    return dict(sorted(out.items()))


class Problem(Exception):
    """Raised by a route: becomes a problem response of this kind with this detail."""

    def __init__(self, kind: ProblemType, detail: str):
        super().__init__(detail)
        self.kind, self.detail = kind, detail


def problem_response(request: Request, kind: ProblemType | int, detail: str) -> JSONResponse:
    """The response; ``kind`` an HTTP status alone gives ``about:blank`` with its status phrase."""
    if isinstance(kind, int):
        body = {"type": "about:blank", "title": http.HTTPStatus(kind).phrase, "status": kind}
    else:
        body = {"type": f"{request.base_url}problems/{kind.slug}", "title": kind.title, "status": kind.status}
    body |= {"detail": detail, "instance": request.url.path}
    return JSONResponse(body, status_code=body["status"], media_type=PROBLEM)


def install(app: FastAPI) -> None:
    """Register the handlers: every error the app can raise leaves as a problem."""

    @app.exception_handler(Problem)
    async def _problem(request: Request, exc: Problem):
        return problem_response(request, exc.kind, exc.detail)

    @app.exception_handler(StarletteHTTPException)
    async def _http(request: Request, exc: StarletteHTTPException):
        return problem_response(request, exc.status_code, str(exc.detail))

    @app.exception_handler(RequestValidationError)
    async def _validation(request: Request, exc: RequestValidationError):
        errs = "; ".join(f"{'.'.join(str(p) for p in e['loc'])}: {e['msg']}" for e in exc.errors())
        return problem_response(request, INVALID_REQUEST, errs)

    @app.exception_handler(SparseBTFError)
    async def _library(request: Request, exc: SparseBTFError):
        return problem_response(request, library_type(exc), str(exc))

    @app.exception_handler(Exception)
    async def _internal(request: Request, exc: Exception):
        log.error("%s %s failed", request.method, request.url.path, exc_info=exc)
        # Starlette answers these from its outermost middleware, past the response counter.
        counts = request.app.state.responses
        counts["5xx"] = counts.get("5xx", 0) + 1
        return problem_response(request, 500, "the service failed on this request; it has been logged")
