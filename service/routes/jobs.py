"""Compress jobs: submit (the job specification's body), list, poll, stream events, cancel or
delete, and the results: archive (Range, ETag), report (JSON, PNG), scene subsets and angular images."""

from __future__ import annotations

import asyncio
import functools
import json
import shutil
import tempfile
import threading
import time
from pathlib import Path
from typing import Literal

from fastapi import APIRouter, Query, Request, Response
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import FileResponse, JSONResponse, StreamingResponse

from sparsebtf.errors import ParameterError
from sparsebtf.spec import Job

from .. import limits
from ..deps import DB, JSONBody, Paths, SettingsDep, row
from ..paths import Layout
from ..problems import (
    BAD_RANGE,
    JOB_NOT_FINISHED,
    JOB_NOT_RETRYABLE,
    MISSING_DIRECTION,
    NO_SUCH_RESULT,
    RANGE_NOT_SATISFIABLE,
    UNKNOWN,
    UPLOAD_NOT_USABLE,
    Problem,
)
from ..schemas import JOB_BODY, PROBLEMS, SCENE_BODY, JobOut, body, job_out
from ..store import TERMINAL, TenantStore

router = APIRouter(prefix="/v1/jobs", tags=["jobs"], responses=PROBLEMS)


def ready_btf(db: TenantStore, uid: object) -> dict:
    """The upload a job reads: it must exist and be a valid, complete BTF."""
    if not isinstance(uid, str):
        raise ParameterError(f"upload_id = {uid!r}: expected an upload id")
    u = row(db.upload, "upload", uid)
    if u["state"] != "ready" or u["format"] == "ensemble":
        raise Problem(
            UPLOAD_NOT_USABLE,
            f"upload {uid} is {u['state']} ({u['format'] or 'no format'}); a job needs a complete, valid BTF",
        )
    return u


def data_point_values(u: dict, patch: int) -> int:
    meta = json.loads(u["meta"])
    return patch * patch * meta["lights"] * meta["views"]


@router.post("", status_code=202, response_model=JobOut, openapi_extra=body(JOB_BODY))
def create(data: JSONBody, response: Response, db: DB, settings: SettingsDep) -> JobOut:
    """Queue a compress job: the same options, checks and messages as ``sparsebtf compress``."""
    if not isinstance(data, dict):
        raise ParameterError(f"a job is a JSON object, not {type(data).__name__}")
    rest = {k: v for k, v in data.items() if k != "upload_id"}
    job = Job.from_json(rest, http_kind="compress")
    u = ready_btf(db, data.get("upload_id"))
    job.check_data(data_point_values(u, job.patch))
    meta = json.loads(u["meta"])
    job.check_table(meta["lights"], meta["views"], meta["height"], meta["width"])
    if job.ensemble is None and job.codec != "pca":
        limits.check_training(job, settings)  # without an ensemble the job trains one
    elif job.ensemble is not None:
        from sparsebtf.compress import check_ensembles
        from sparsebtf.ensemble import load_ensembles

        ens = db.ensemble(job.ensemble)
        if ens is None:
            raise Problem(UNKNOWN["ensemble"], f"no ensemble named {job.ensemble!r}")
        # the pipeline's own check, now rather than a minute into the job
        check_ensembles(load_ensembles(ens["path"]), (job.patch, job.patch, meta["lights"], meta["views"]))
    params = {**job.options_json(), "kind": "compress", "upload_id": u["id"], "tau_resolved": list(job.tau_resolved)}
    j = db.new_job(u["id"], params)
    response.headers["Location"] = f"/v1/jobs/{j['id']}"
    return job_out(j)


@router.get("", response_model=list[JobOut])
def list_jobs(db: DB) -> list[JobOut]:
    return [job_out(j) for j in db.jobs()]


@router.get("/{jid}", response_model=JobOut)
async def get(jid: str, db: DB) -> JobOut:  # async: polls never wait for the thread pool
    return job_out(row(db.job, "job", jid))


@router.delete("/{jid}", status_code=204)
def delete(jid: str, db: DB, layout: Paths) -> Response:
    """Cancel a queued or running job; delete a finished one and its files. A running job's
    ``finished`` is set by its worker when it has stopped (at its next batch or training update)."""
    j = row(db.job, "job", jid)
    if j["state"] in TERMINAL:
        _decoder.cache_clear()  # no memory map may keep the deleted archive's disk space
        shutil.rmtree(layout.job_dir(jid), ignore_errors=True)
        db.delete_job(jid)
    else:
        db.update_job(jid, state="cancelled", **({"finished": time.time()} if j["state"] == "queued" else {}))
    return Response(status_code=204)


@router.post("/{jid}/retry", response_model=JobOut)
def retry(jid: str, db: DB) -> JobOut:
    """Queue a failed or cancelled job again under the same id. It resumes from what it had
    finished (its checkpoint stays until it succeeds): after a lost Dask scheduler, say."""
    j = row(db.job, "job", jid)
    if j["state"] not in ("failed", "cancelled") or j["finished"] is None:
        state = j["state"] if j["finished"] is not None or j["state"] != "cancelled" else "cancelled but still stopping"
        raise Problem(JOB_NOT_RETRYABLE, f"job {jid} is {state}; only a failed or cancelled job is retried")
    p = json.loads(j["params"])
    for uid in {j["upload_id"], *p.get("upload_ids", [])}:
        if db.upload(uid) is None:
            raise Problem(JOB_NOT_RETRYABLE, f"job {jid} reads upload {uid}, which is gone")
    db.retry(jid)
    return job_out(row(db.job, "job", jid))


@router.get("/{jid}/events")
async def events(jid: str, request: Request, db: DB) -> StreamingResponse:
    """Server-sent events: the job's state whenever it changes, until it ends."""
    row(db.job, "job", jid)

    async def stream():
        last = None
        while True:
            j = db.job(jid)
            if j is None:
                return
            out = job_out(j).model_dump_json()
            if out != last:
                yield f"data: {out}\n\n"
                last = out
            if j["state"] in TERMINAL or await request.is_disconnected():
                return
            await asyncio.sleep(0.5)

    return StreamingResponse(stream(), media_type="text/event-stream")


def result(db: TenantStore, layout: Layout, jid: str, name: str) -> Path:
    j = row(db.job, "job", jid)
    if j["state"] != "succeeded":
        raise Problem(JOB_NOT_FINISHED, f"job {jid} is {j['state']}; results exist once it has succeeded")
    path = layout.result(jid, name)
    if not path.exists():
        raise Problem(NO_SUCH_RESULT, f"job {jid} ({json.loads(j['params']).get('kind', 'compress')}) has no {name}")
    return path


@router.get(
    "/{jid}/archive", responses={206: {"description": "the requested byte range"}, 304: {"description": "not modified"}}
)
def archive(jid: str, request: Request, db: DB, layout: Paths) -> Response:
    """The .sbtf (or, from the PCA codec, the DFMF .btf): Range requests (206), ETag and If-None-Match (304)."""
    from sparsebtf.decode import output_suffix

    path = result(db, layout, jid, "archive.sbtf")
    name = f"{jid}{output_suffix(path)}"
    _check_range(request.headers.get("range"), path.stat().st_size)
    resp = FileResponse(path, media_type="application/octet-stream", filename=name, stat_result=path.stat())
    tags = [t.strip() for t in request.headers.get("if-none-match", "").split(",")]
    if resp.headers.get("etag") in tags or "*" in tags:
        return Response(status_code=304, headers={"ETag": resp.headers["etag"]})
    return resp


def _check_range(header: str | None, size: int) -> None:
    """A bad Range header as a problem (Starlette's own answer to it is plain text), parsed by
    the same parser FileResponse then uses."""
    from starlette.responses import MalformedRangeHeader, RangeNotSatisfiable

    if header is None or len(header) > 1024:
        if header is not None:
            raise Problem(BAD_RANGE, f"Range header of {len(header)} characters (at most 1024)")
        return
    try:
        FileResponse._parse_range_header(header, size)
    except MalformedRangeHeader as err:
        raise Problem(BAD_RANGE, f"Range header {header[:64]!r}: {err.content}") from None
    except RangeNotSatisfiable:
        raise Problem(
            RANGE_NOT_SATISFIABLE, f"Range {header[:64]!r} is outside the {size} bytes of the archive"
        ) from None


@router.get("/{jid}/report")
def report(jid: str, db: DB, layout: Paths) -> JSONResponse:
    return JSONResponse(json.loads(result(db, layout, jid, "report.json").read_text()))


@router.get("/{jid}/report.png")
def report_png(jid: str, db: DB, layout: Paths) -> FileResponse:
    return FileResponse(result(db, layout, jid, "report.png"), media_type="image/png")


@router.post("/{jid}/subset", openapi_extra=body(SCENE_BODY))
async def subset_archive(jid: str, scene: JSONBody, db: DB, layout: Paths) -> Response:
    """The job's archive pruned to a scene, checked as ``sparsebtf subset`` checks a scene file."""
    from sparsebtf.subset import check_scene, subset

    path = result(db, layout, jid, "archive.sbtf")
    scene = check_scene(scene)
    with tempfile.TemporaryDirectory() as tmp:
        out = await run_in_threadpool(subset, path, scene, Path(tmp) / "subset.sbtf")
        data = out.read_bytes()
    return Response(data, media_type="application/octet-stream")


@router.get("/{jid}/images")
async def images(
    jid: str,
    db: DB,
    layout: Paths,
    settings: SettingsDep,
    light: int | None = Query(None, ge=0, lt=2**31),
    view: int | None = Query(None, ge=0, lt=2**31),
    theta_l: float | None = None,
    phi_l: float | None = None,
    theta_v: float | None = None,
    phi_v: float | None = None,
    interp: str = Query("gaussian", description="nearest, bilinear or gaussian"),
    crop: str | None = Query(None, description="x,y,w,h", max_length=64),
    format: Literal["exr", "png", "f32"] = "exr",
) -> Response:
    """One angular image (sampled, or interpolated at any direction); directions, interpolation
    and crop are checked by the library, as for ``sparsebtf decompress``. ``f32``: raw
    little-endian float32 RGB rows, shape in ``X-Image-Shape`` (what the console tone-maps)."""
    from sparsebtf.decode import parse_crop
    from sparsebtf.directions import check_interp

    path = result(db, layout, jid, "archive.sbtf")
    box = parse_crop(crop)
    check_interp(interp)  # refused even where a sampled image needs no interpolation
    if light is not None and view is not None:
        args: tuple = ("sample", light, view)
    elif None not in (theta_l, phi_l, theta_v, phi_v):
        args = ("dirs", theta_l, phi_l, theta_v, phi_v)
    else:
        raise Problem(MISSING_DIRECTION, "give light and view indices, or theta_l, phi_l, theta_v, phi_v in degrees")
    img = await run_in_threadpool(_render, path, args, interp, box, settings.backend)
    return await run_in_threadpool(image_response, img, format)


@router.get("/{jid}/texel")
async def texel(
    jid: str,
    db: DB,
    layout: Paths,
    settings: SettingsDep,
    x: int = Query(ge=0, lt=2**31),
    y: int = Query(ge=0, lt=2**31),
    format: Literal["exr", "png", "f32"] = "f32",
) -> Response:
    """One texel's decoded light x view table, as an image of L rows and V columns (RGB)."""
    path = result(db, layout, jid, "archive.sbtf")

    def table():
        with _RENDERING:
            return _decoder(str(path), path.stat().st_mtime_ns, settings.backend).texel(y, x)

    return await run_in_threadpool(image_response, await run_in_threadpool(table), format)


@functools.cache
def _image_backend(name: str | None):
    """One backend for every image the API decodes: with OpenCL, the angular kernel decodes
    straight from the sparse coefficients (about 11x faster than numpy for one image, 35x per
    image in a batch of 16: BENCHMARKS.md, decode)."""
    from sparsebtf.backends import get_backend

    return get_backend(name)


#: The image backend's device buffers are reused from call to call: one image at a time.
_RENDERING = threading.Lock()


@functools.lru_cache(maxsize=8)
def _decoder(path: str, mtime_ns: int, backend: str | None):
    """Decoders of recently viewed archives: each keeps per-coefficient offsets prepared on its
    first image, so further images of the same job decode about 4x faster."""
    from sparsebtf.decode import open_decoder

    return open_decoder(path, _image_backend(backend))


def _render(path: Path, args: tuple, interp: str, crop, backend: str | None):
    with _RENDERING:
        dec = _decoder(str(path), path.stat().st_mtime_ns, backend)
        return (
            dec.angular_image(args[1], args[2], crop)
            if args[0] == "sample"
            else dec.interpolated_image(*args[1:], interp, crop)
        )


def image_response(img, fmt: str) -> Response:
    """An (H, W, 3) image as EXR, PNG or raw float32 (``X-Image-Shape: H,W,3``)."""
    import numpy as np

    from sparsebtf.formats.images import write_exr, write_png

    if fmt == "f32":
        data = np.ascontiguousarray(img, dtype="<f4").tobytes()
        shape = ",".join(map(str, img.shape))
        return Response(data, media_type="application/octet-stream", headers={"X-Image-Shape": shape})
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / f"img.{fmt}"
        (write_exr if fmt == "exr" else write_png)(out, img)
        return Response(out.read_bytes(), media_type="image/x-exr" if fmt == "exr" else "image/png")
