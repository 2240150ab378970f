"""The HTTP service: ``create_app(settings)`` builds the FastAPI app; nothing is built at import.

Uploads stream to disk; jobs are rows in SQLite that worker processes claim; results are files in
the job's directory. Every error is an RFC 9457 problem (``application/problem+json``).
"""
from __future__ import annotations

import asyncio
import functools
import hashlib
import hmac
import json
import multiprocessing
import re
import shutil
import tempfile
import time
from contextlib import asynccontextmanager
from pathlib import Path
from typing import Literal

from fastapi import APIRouter, Depends, FastAPI, Query, Request
from fastapi.concurrency import run_in_threadpool
from fastapi.exceptions import RequestValidationError
from fastapi.responses import FileResponse, JSONResponse, PlainTextResponse, Response, StreamingResponse
from pydantic import BaseModel, Field
from starlette.exceptions import HTTPException as StarletteHTTPException

from sparsebtf.errors import SparseBTFError

from .config import Settings
from .store import TERMINAL, JobStore
from .worker import job_dir, upload_path, worker_main

PROBLEM = "application/problem+json"


class Problem(Exception):
    def __init__(self, status: int, title: str, detail: str):
        self.status, self.title, self.detail = status, title, detail


def problem_response(status: int, title: str, detail: str, instance: str = "") -> JSONResponse:
    body = {"type": "about:blank", "title": title, "status": status, "detail": detail, "instance": instance}
    return JSONResponse(body, status_code=status, media_type=PROBLEM)


# -- payloads -------------------------------------------------------------------------------------
class ProblemOut(BaseModel):
    """RFC 9457 problem details."""

    type: str = "about:blank"
    title: str
    status: int
    detail: str
    instance: str = ""


PROBLEMS = {code: {"model": ProblemOut, "description": "problem details", "content": {PROBLEM: {"schema": ProblemOut.model_json_schema()}}}
            for code in (400, 401, 404, 409, 413, 422)}

class UploadIn(BaseModel):
    size: int | None = Field(default=None, ge=0)
    sha256: str | None = Field(default=None, pattern=r"^[0-9a-fA-F]{64}$")
    filename: str | None = Field(default=None, max_length=255)
    kind: Literal["btf", "ensemble"] = "btf"


class UploadOut(BaseModel):
    id: str
    state: str
    offset: int
    size: int | None = None
    filename: str | None = None
    format: str | None = None
    meta: dict | None = None
    error: str | None = None


class JobIn(BaseModel):
    upload_id: str
    preset: int | None = None
    tau: list[int] | None = Field(default=None, min_length=1, max_length=3)
    eps: float = Field(default=1e-5, ge=0, allow_inf_nan=False)
    ensemble: str | None = Field(default=None, pattern=r"^[A-Za-z0-9_.-]{1,64}$")
    backend: Literal["numpy", "opencl"] | None = None
    normalise: bool = False  # per-angular-image mean/std normalisation (and training on normalised patches)


class JobOut(BaseModel):
    id: str
    upload_id: str
    state: str
    stage: str
    progress: float
    eta_seconds: float | None = None
    timings: dict
    params: dict
    error: str | None = None


class TrainIn(BaseModel):
    upload_ids: list[str] = Field(min_length=1, max_length=64)
    dictionaries: int = Field(default=8, ge=1, le=256)
    train_sparsity: int = Field(default=885, ge=1)
    samples: int = Field(default=32, ge=1, le=100000)
    max_outer: int = Field(default=6, ge=1, le=200)
    max_inner: int = Field(default=2, ge=1, le=100)
    seed: int = Field(default=0, ge=0)
    init: Literal["random", "hosvd"] = "random"
    normalise: bool = False  # train on patches normalised per angular image, for jobs that normalise


class EnsembleImport(BaseModel):
    """Import an uploaded ``.sbens``."""

    model_config = {"extra": "forbid"}
    name: str = Field(pattern=r"^[A-Za-z0-9_.-]{1,64}$")
    upload_id: str


class EnsembleTrain(BaseModel):
    """Train an ensemble from BTF uploads, as a job."""

    model_config = {"extra": "forbid"}
    name: str = Field(pattern=r"^[A-Za-z0-9_.-]{1,64}$")
    train: TrainIn


def _upload_out(u: dict) -> UploadOut:
    return UploadOut(id=u["id"], state=u["state"], offset=u["received"], size=u["size"], filename=u["filename"],
                     format=u["format"], meta=json.loads(u["meta"]) if u["meta"] else None, error=u["error"])


def _job_out(j: dict) -> JobOut:
    t = json.loads(j["timings"] or "{}")
    eta = t.pop("encode_eta", None) if j["state"] == "running" else None
    t.pop("encode_eta", None)
    return JobOut(id=j["id"], upload_id=j["upload_id"], state=j["state"], stage=j["stage"], progress=j["progress"],
                  eta_seconds=eta, timings=t, params=json.loads(j["params"]), error=j["error"])


# -- the app --------------------------------------------------------------------------------------
def create_app(settings: Settings | None = None) -> FastAPI:
    settings = settings or Settings()
    for sub in ("uploads", "jobs", "ensembles"):
        (settings.data_dir / sub).mkdir(parents=True, exist_ok=True)
    db = JobStore(settings.data_dir / "jobs.sqlite")
    procs: list[multiprocessing.Process] = []

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        db.requeue_running()
        ctx = multiprocessing.get_context("spawn")
        for i in range(settings.workers):
            pr = ctx.Process(target=worker_main, args=(settings.to_env(), i), daemon=True)
            pr.start()
            procs.append(pr)
        yield
        for pr in procs:
            pr.terminate()
        for pr in procs:
            pr.join(5)

    app = FastAPI(title="sparsebtf", version="0.1.0", lifespan=lifespan,
                  description="SparseBTF compression of BTFs: uploads, jobs, archives, error reports, angular images.")
    app.state.settings, app.state.db = settings, db

    @app.exception_handler(Problem)
    async def _problem(request: Request, exc: Problem):
        return problem_response(exc.status, exc.title, exc.detail, request.url.path)

    @app.exception_handler(StarletteHTTPException)
    async def _http(request: Request, exc: StarletteHTTPException):
        return problem_response(exc.status_code, "HTTP error", str(exc.detail), request.url.path)

    @app.exception_handler(RequestValidationError)
    async def _validation(request: Request, exc: RequestValidationError):
        errs = "; ".join(f"{'.'.join(str(p) for p in e['loc'])}: {e['msg']}" for e in exc.errors())
        return problem_response(422, "Invalid request", errs, request.url.path)

    @app.exception_handler(SparseBTFError)
    async def _library(request: Request, exc: SparseBTFError):
        return problem_response(422, type(exc).__name__, str(exc), request.url.path)

    @app.exception_handler(Exception)
    async def _internal(request: Request, exc: Exception):
        return problem_response(500, "Internal error", f"{type(exc).__name__}", request.url.path)

    async def auth(request: Request) -> None:
        """Bearer-token check (constant-time) on every route but /healthz, when a token is set."""
        if settings.token:
            got = request.headers.get("authorization", "")
            if not hmac.compare_digest(got.encode(), f"Bearer {settings.token}".encode()):
                raise Problem(401, "Unauthorized", "a valid bearer token is required")

    guarded = [Depends(auth)]
    app.include_router(_uploads(settings, db), dependencies=guarded)
    app.include_router(_jobs(settings, db), dependencies=guarded)
    app.include_router(_ensembles(settings, db), dependencies=guarded)

    @app.get("/healthz")
    def healthz() -> dict:
        return {"status": "ok", "workers_alive": sum(p.is_alive() for p in procs)}

    @app.get("/metrics", response_class=PlainTextResponse, dependencies=guarded, responses={401: PROBLEMS[401]})
    def metrics() -> str:
        counts = db.counts()
        lines = ["# TYPE sparsebtf_queue_depth gauge", f"sparsebtf_queue_depth {counts.get('queued', 0)}",
                 "# TYPE sparsebtf_jobs gauge"]
        for state in ("queued", "running", "succeeded", "failed", "cancelled"):
            lines.append(f'sparsebtf_jobs{{state="{state}"}} {counts.get(state, 0)}')
        rates = []
        for j in db.jobs():
            t = json.loads(j["timings"] or "{}")
            rep = job_dir(settings, j["id"]) / "report.json"
            if j["state"] == "succeeded" and t.get("encode") and rep.exists():
                info = json.loads(rep.read_text())
                if "storage" in info:
                    rates.append(info["storage"]["total_bytes"] / t["encode"])
        lines += ["# TYPE sparsebtf_encode_archive_bytes_per_second gauge",
                  f"sparsebtf_encode_archive_bytes_per_second {sum(rates) / len(rates) if rates else 0}"]
        return "\n".join(lines) + "\n"

    return app


def _get(db_get, what: str, key: str) -> dict:
    row = db_get(key)
    if row is None:
        raise Problem(404, f"Unknown {what}", f"no {what} with id {key!r}")
    return row


# -- uploads --------------------------------------------------------------------------------------
CONTENT_RANGE = re.compile(r"^bytes (\d+)-(\d+)/(\d+|\*)$")


def _uploads(settings: Settings, db: JobStore) -> APIRouter:
    r = APIRouter(prefix="/v1/uploads", tags=["uploads"], responses=PROBLEMS)

    @r.post("", status_code=201, response_model=UploadOut)
    def create(response: Response, body: UploadIn | None = None) -> UploadOut:
        body = body or UploadIn()
        if body.size is not None and body.size > settings.max_upload_bytes:
            raise Problem(413, "Upload too large", f"declared size {body.size} exceeds the limit of {settings.max_upload_bytes} bytes")
        u = db.new_upload(body.filename, body.size, body.sha256.lower() if body.sha256 else None)
        d = settings.data_dir / "uploads" / u["id"]
        d.mkdir(parents=True)
        (d / "data").touch()
        (d / "kind").write_text(body.kind)
        response.headers["Location"] = f"/v1/uploads/{u['id']}"
        return _upload_out(u)

    async def receive(request: Request, u: dict, start: int, limit: int | None) -> int:
        """Append the request body at ``start``; returns the new offset (what arrived is kept)."""
        path = upload_path(settings, u["id"])
        got = start
        with open(path, "r+b") as f:
            f.seek(start)
            f.truncate()
            try:
                async for chunk in request.stream():
                    if got + len(chunk) > settings.max_upload_bytes:
                        db.update_upload(u["id"], received=got)
                        raise Problem(413, "Upload too large", f"upload exceeds the limit of {settings.max_upload_bytes} bytes")
                    if limit is not None and got + len(chunk) > limit:
                        raise Problem(400, "Chunk larger than its range", f"more bytes than Content-Range announced (ends at {limit})")
                    f.write(chunk)
                    got += len(chunk)
            finally:
                f.flush()
                db.update_upload(u["id"], received=got)
        return got

    @r.put("/{uid}", response_model=UploadOut)
    async def put(uid: str, request: Request) -> UploadOut:
        u = _get(db.upload, "upload", uid)
        if u["state"] not in ("receiving",):
            raise Problem(409, "Upload complete", f"upload {uid} is {u['state']}; create a new upload")
        await receive(request, u, 0, None)
        return await run_in_threadpool(finalize, db.upload(uid))

    @r.patch("/{uid}", response_model=UploadOut)
    async def patch(uid: str, request: Request) -> UploadOut:
        u = _get(db.upload, "upload", uid)
        if u["state"] != "receiving":
            raise Problem(409, "Upload complete", f"upload {uid} is {u['state']}")
        m = CONTENT_RANGE.match(request.headers.get("content-range", ""))
        if not m:
            raise Problem(400, "Bad Content-Range", "PATCH needs 'Content-Range: bytes START-END/TOTAL'")
        start, end = int(m[1]), int(m[2])
        total = None if m[3] == "*" else int(m[3])
        if end < start or (total is not None and end >= total):
            raise Problem(400, "Bad Content-Range", f"range {start}-{end} is empty or past the total {total}")
        if start != u["received"]:
            kind = "a gap" if start > u["received"] else "an overlap"
            raise Problem(409, "Content-Range mismatch", f"chunk starts at {start} but the upload holds {u['received']} bytes ({kind}); HEAD gives the offset")
        if total is not None and u["size"] is not None and total != u["size"]:
            raise Problem(400, "Size mismatch", f"Content-Range total {total} differs from the declared size {u['size']}")
        if total is not None and total > settings.max_upload_bytes:
            raise Problem(413, "Upload too large", f"total {total} exceeds the limit of {settings.max_upload_bytes} bytes")
        if total is not None and u["size"] is None:
            db.update_upload(uid, size=total)
        got = await receive(request, u, start, end + 1)
        u = db.upload(uid)
        if got != end + 1:
            raise Problem(400, "Incomplete chunk", f"chunk {start}-{end} arrived with {got - start} bytes; resume at {got}")
        if u["size"] is not None and got == u["size"]:
            return await run_in_threadpool(finalize, u)
        return _upload_out(u)

    @r.head("/{uid}")
    def head(uid: str) -> Response:
        u = _get(db.upload, "upload", uid)
        h = {"Upload-Offset": str(u["received"]), "Cache-Control": "no-store"}
        if u["size"] is not None:
            h["Upload-Length"] = str(u["size"])
        return Response(status_code=200, headers=h)

    @r.get("/{uid}", response_model=UploadOut)
    def get(uid: str) -> UploadOut:
        return _upload_out(_get(db.upload, "upload", uid))

    @r.delete("/{uid}", status_code=204)
    def delete(uid: str) -> Response:
        _get(db.upload, "upload", uid)
        if any(j["upload_id"] == uid and j["state"] not in TERMINAL for j in db.jobs()):
            raise Problem(409, "Upload in use", f"upload {uid} has an active job; cancel it first")
        shutil.rmtree(settings.data_dir / "uploads" / uid, ignore_errors=True)
        db.delete_upload(uid)
        return Response(status_code=204)

    def finalize(u: dict) -> UploadOut:
        """Check size and checksum, detect and validate the format; 'ready' or a 4xx problem."""
        uid = u["id"]
        path = upload_path(settings, uid)
        size = path.stat().st_size
        if u["size"] is not None and size != u["size"]:
            db.update_upload(uid, state="invalid", error=f"received {size} bytes, declared {u['size']}")
            raise Problem(422, "Size mismatch", f"received {size} bytes, declared {u['size']}")
        if u["sha256"]:
            h = hashlib.sha256()
            with open(path, "rb") as f:
                for block in iter(lambda: f.read(1 << 20), b""):
                    h.update(block)
            if h.hexdigest() != u["sha256"]:
                db.update_upload(uid, state="invalid", error="SHA-256 mismatch")
                raise Problem(422, "Checksum mismatch", f"SHA-256 of the received bytes is {h.hexdigest()}, declared {u['sha256']}")
        kind = (path.parent / "kind").read_text()
        try:
            if kind == "ensemble":
                from sparsebtf.ensemble import load_ensembles

                ens = load_ensembles(path)
                fmt, meta = "ensemble", {c: {"k": e.k, "dims": list(e.dims)} for c, e in ens.items()}
            else:
                fmt, meta = _validate_btf(settings, path)
        except SparseBTFError as err:
            db.update_upload(uid, state="invalid", error=str(err).replace(str(path), u["filename"] or "upload"))
            raise Problem(422, "Invalid upload", str(err).replace(str(path), u["filename"] or "upload")) from err
        db.update_upload(uid, state="ready", format=fmt, meta=json.dumps(meta))
        return _upload_out(db.upload(uid))

    return r


def _validate_btf(settings: Settings, path: Path) -> tuple[str, dict]:
    from sparsebtf.formats import detect, images

    fmt = detect(path)
    if fmt.name == "images":
        src = images.ImageSetSource(path, images.Limits(settings.max_members, settings.max_unpacked_bytes, settings.max_image_pixels))
    else:
        src = fmt.reader(path)
    m = src.meta
    src.close()
    return fmt.name, {"height": m.height, "width": m.width, "lights": m.n_light, "views": m.n_view,
                      "light_set": m.light.name, "view_set": m.view.name}


# -- jobs -----------------------------------------------------------------------------------------
def _jobs(settings: Settings, db: JobStore) -> APIRouter:
    r = APIRouter(prefix="/v1/jobs", tags=["jobs"], responses=PROBLEMS)

    @r.post("", status_code=202, response_model=JobOut)
    def create(body: JobIn, response: Response) -> JobOut:
        from sparsebtf.compress import Params

        u = _get(db.upload, "upload", body.upload_id)
        if u["state"] != "ready" or u["format"] == "ensemble":
            raise Problem(409, "Upload not usable", f"upload {body.upload_id} is {u['state']} ({u['format'] or 'no format'}); a job needs a complete, valid BTF")
        if body.preset is None and body.tau is None:
            body.preset = 32
        params = Params.make(preset=body.preset if body.tau is None else None, tau=tuple(body.tau) if body.tau else None, eps=body.eps)
        meta = json.loads(u["meta"])
        params.check(100 * meta["lights"] * meta["views"])
        if body.ensemble and db.ensemble(body.ensemble) is None:
            raise Problem(404, "Unknown ensemble", f"no ensemble named {body.ensemble!r}")
        j = db.new_job(body.upload_id, {"preset": body.preset if body.tau is None else None, "tau": list(params.tau),
                                        "eps": body.eps, "ensemble": body.ensemble, "backend": body.backend,
                                        "normalise": body.normalise})
        response.headers["Location"] = f"/v1/jobs/{j['id']}"
        return _job_out(j)

    @r.get("", response_model=list[JobOut])
    def list_jobs() -> list[JobOut]:
        return [_job_out(j) for j in db.jobs()]

    @r.get("/{jid}", response_model=JobOut)
    async def get(jid: str) -> JobOut:  # async: polls never wait for the thread pool
        return _job_out(_get(db.job, "job", jid))

    @r.delete("/{jid}", status_code=204)
    def delete(jid: str) -> Response:
        j = _get(db.job, "job", jid)
        if j["state"] in TERMINAL:
            _decoder.cache_clear()  # no memory map may keep the deleted archive's disk space
            shutil.rmtree(job_dir(settings, jid), ignore_errors=True)
            db.delete_job(jid)
        else:
            db.update_job(jid, state="cancelled", finished=time.time())
        return Response(status_code=204)

    @r.get("/{jid}/events")
    async def events(jid: str, request: Request) -> StreamingResponse:
        _get(db.job, "job", jid)

        async def stream():
            last = None
            while True:
                j = db.job(jid)
                if j is None:
                    return
                out = _job_out(j).model_dump_json()
                if out != last:
                    yield f"data: {out}\n\n"
                    last = out
                if j["state"] in TERMINAL or await request.is_disconnected():
                    return
                await asyncio.sleep(0.5)

        return StreamingResponse(stream(), media_type="text/event-stream")

    def result(jid: str, name: str) -> Path:
        j = _get(db.job, "job", jid)
        if j["state"] != "succeeded":
            raise Problem(409, "Job not finished", f"job {jid} is {j['state']}; results exist once it has succeeded")
        path = job_dir(settings, jid) / name
        if not path.exists():
            raise Problem(404, "No such result", f"job {jid} ({json.loads(j['params']).get('kind', 'compress')}) has no {name}")
        return path

    @r.get("/{jid}/archive", responses={206: {"description": "the requested byte range"}, 304: {"description": "not modified"}})
    def archive(jid: str, request: Request) -> Response:
        """The .sbtf: Range requests (206), ETag and If-None-Match (304)."""
        path = result(jid, "archive.sbtf")
        resp = FileResponse(path, media_type="application/octet-stream", filename=f"{jid}.sbtf", stat_result=path.stat())
        tags = [t.strip() for t in request.headers.get("if-none-match", "").split(",")]
        if resp.headers.get("etag") in tags or "*" in tags:
            return Response(status_code=304, headers={"ETag": resp.headers["etag"]})
        return resp

    @r.get("/{jid}/report")
    def report(jid: str) -> JSONResponse:
        return JSONResponse(json.loads(result(jid, "report.json").read_text()))

    @r.get("/{jid}/report.png")
    def report_png(jid: str) -> FileResponse:
        return FileResponse(result(jid, "report.png"), media_type="image/png")

    @r.post("/{jid}/subset")
    async def subset_archive(jid: str, scene: dict) -> Response:
        """The job's archive pruned to a scene (JSON: rect, interp, lights/light_indices, views/view_indices)."""
        from sparsebtf.subset import subset

        path = result(jid, "archive.sbtf")
        with tempfile.TemporaryDirectory() as tmp:
            out = await run_in_threadpool(subset, path, scene, Path(tmp) / "subset.sbtf")
            data = out.read_bytes()
        return Response(data, media_type="application/octet-stream")

    @r.get("/{jid}/images")
    async def images(jid: str, light: int | None = Query(None, ge=0), view: int | None = Query(None, ge=0),
                     theta_l: float | None = Query(None, ge=0, le=90), phi_l: float | None = Query(None, ge=-360, le=360),
                     theta_v: float | None = Query(None, ge=0, le=90), phi_v: float | None = Query(None, ge=-360, le=360),
                     interp: Literal["nearest", "bilinear", "gaussian"] = "gaussian",
                     crop: str | None = Query(None, pattern=r"^\d+,\d+,\d+,\d+$"),
                     format: Literal["exr", "png"] = "exr") -> Response:
        path = result(jid, "archive.sbtf")
        box = tuple(int(v) for v in crop.split(",")) if crop else None
        if light is not None and view is not None:
            args = ("sample", light, view)
        elif None not in (theta_l, phi_l, theta_v, phi_v):
            args = ("dirs", theta_l, phi_l, theta_v, phi_v)
        else:
            raise Problem(400, "Missing direction", "give light and view indices, or theta_l, phi_l, theta_v, phi_v in degrees")
        data = await run_in_threadpool(_render, path, args, interp, box, format)
        return Response(data, media_type="image/x-exr" if format == "exr" else "image/png")

    return r


@functools.lru_cache(maxsize=8)
def _decoder(path: str, mtime_ns: int):
    """Decoders of recently viewed archives: each keeps per-coefficient offsets prepared on its
    first image, so further images of the same job decode about 4x faster."""
    from sparsebtf.decode import Decoder

    return Decoder(path)


def _render(path: Path, args: tuple, interp: str, crop, fmt: str) -> bytes:
    from sparsebtf.formats.images import write_exr, write_png

    dec = _decoder(str(path), path.stat().st_mtime_ns)
    img = dec.angular_image(args[1], args[2], crop) if args[0] == "sample" else dec.interpolated_image(*args[1:], interp, crop)
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / f"img.{fmt}"
        (write_exr if fmt == "exr" else write_png)(out, img)
        return out.read_bytes()


# -- ensembles ------------------------------------------------------------------------------------
def _ensembles(settings: Settings, db: JobStore) -> APIRouter:
    r = APIRouter(prefix="/v1/ensembles", tags=["ensembles"], responses=PROBLEMS)

    @r.get("")
    def list_ensembles() -> list[dict]:
        return [{"name": e["name"], "info": json.loads(e["info"])} for e in db.ensembles()]

    @r.post("", status_code=201, responses={202: {"model": JobOut, "description": "training job queued"}})
    def create(body: EnsembleImport | EnsembleTrain, response: Response) -> dict:
        if isinstance(body, EnsembleTrain):
            for uid in body.train.upload_ids:
                u = _get(db.upload, "upload", uid)
                if u["state"] != "ready" or u["format"] == "ensemble":
                    raise Problem(409, "Upload not usable", f"upload {uid} is {u['state']} ({u['format'] or 'no format'}); training needs valid BTFs")
            metas = {json.dumps([json.loads(db.upload(uid)["meta"])[k] for k in ("lights", "views")]) for uid in body.train.upload_ids}
            if len(metas) > 1:
                raise Problem(422, "Mismatched uploads", "training uploads must share the light and view sampling")
            j = db.new_job(body.train.upload_ids[0], {"kind": "train", "name": body.name, **body.train.model_dump()})
            response.status_code = 202
            response.headers["Location"] = f"/v1/jobs/{j['id']}"
            return _job_out(j).model_dump()
        u = _get(db.upload, "upload", body.upload_id)
        if u["state"] != "ready" or u["format"] != "ensemble":
            raise Problem(409, "Upload not an ensemble", f"upload {body.upload_id} is {u['state']} ({u['format']}); upload a .sbens with kind 'ensemble'")
        dest = settings.data_dir / "ensembles" / f"{body.name}.sbens"
        shutil.copyfile(upload_path(settings, body.upload_id), dest)
        db.add_ensemble(body.name, str(dest), json.loads(u["meta"]))
        response.headers["Location"] = f"/v1/ensembles/{body.name}"
        return {"name": body.name, "info": json.loads(u["meta"])}

    return r
