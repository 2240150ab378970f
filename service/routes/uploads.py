"""Uploads: create, then PUT the whole body or PATCH chunks (Content-Range, resumable from HEAD's
offset); once complete the upload is checked (:mod:`..validation`) and becomes ready or invalid.

One request at a time writes an upload (:func:`_writer`): a second PUT, PATCH or DELETE while one
streams gets 409, and the state and offset are checked after the claim, so no write can start
from a stale offset or land after the checksum was verified - a ready upload is read-only."""

from __future__ import annotations

import asyncio
import logging
import re
import shutil
import time
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Literal

from fastapi import APIRouter, Query, Request, Response
from fastapi.concurrency import run_in_threadpool
from pydantic import ValidationError

from .. import limits
from ..config import Settings
from ..deps import DB, JSONBody, Paths, SettingsDep, row
from ..paths import Layout
from ..problems import (
    BAD_CONTENT_RANGE,
    BODY_STALLED,
    CHUNK_TOO_LONG,
    CONTENT_RANGE_MISMATCH,
    INCOMPLETE_CHUNK,
    INVALID_PARAMETER,
    UPLOAD_BUSY,
    UPLOAD_COMPLETE,
    UPLOAD_IN_USE,
    UPLOAD_TOO_LARGE,
    Problem,
)
from ..schemas import PROBLEMS, UploadIn, UploadOut, body, upload_out
from ..store import JobStore, TenantStore
from ..validation import finalize

log = logging.getLogger("sparsebtf.service")
router = APIRouter(prefix="/v1/uploads", tags=["uploads"], responses=PROBLEMS)
CONTENT_RANGE = re.compile(r"^bytes (\d{1,19})-(\d{1,19})/(\d{1,19}|\*)$")


@router.post("", status_code=201, response_model=UploadOut, openapi_extra=body(UploadIn.model_json_schema()))
def create(response: Response, data: JSONBody, settings: SettingsDep, db: DB, layout: Paths) -> UploadOut:
    try:
        spec = UploadIn.model_validate(data or {})
    except ValidationError as err:
        raise Problem(
            INVALID_PARAMETER, "; ".join(f"{'.'.join(map(str, e['loc'])) or 'body'}: {e['msg']}" for e in err.errors())
        ) from None
    if spec.size is not None and spec.size > settings.max_upload_bytes:
        raise Problem(
            UPLOAD_TOO_LARGE, f"declared size {spec.size} exceeds the limit of {settings.max_upload_bytes} bytes"
        )
    free = limits.room(settings, db)
    if free is not None and (spec.size or 0) > free:
        raise limits.quota_problem(settings, spec.size or 0)
    u = db.new_upload(spec.filename, spec.size, spec.sha256.lower() if spec.sha256 else None)
    layout.upload_dir(u["id"]).mkdir(parents=True)
    layout.upload_data(u["id"]).touch()
    layout.upload_kind(u["id"]).write_text(spec.kind)
    response.headers["Location"] = f"/v1/uploads/{u['id']}"
    return upload_out(u)


async def receive(
    request: Request, settings: Settings, layout: Layout, db: TenantStore, u: dict, start: int, limit: int | None
) -> int:
    """Append the request body at ``start``; returns the new offset (what arrived is kept)."""
    got, free = start, limits.room(settings, db, u)
    with open(layout.upload_data(u["id"]), "r+b") as f:
        f.seek(start)
        f.truncate()
        chunks = request.stream().__aiter__()
        try:
            while True:
                try:  # a client that stops sending must not hold the upload (and a descriptor) forever
                    chunk = await asyncio.wait_for(chunks.__anext__(), settings.body_timeout)
                except StopAsyncIteration:
                    break
                except TimeoutError:
                    raise Problem(
                        BODY_STALLED,
                        f"no bytes for {settings.body_timeout:g} s; {got} bytes are kept, HEAD gives the offset",
                    ) from None
                if got + len(chunk) > settings.max_upload_bytes:
                    raise Problem(UPLOAD_TOO_LARGE, f"upload exceeds the limit of {settings.max_upload_bytes} bytes")
                if free is not None and max(got + len(chunk), u["size"] or 0) > free:
                    raise limits.quota_problem(settings, got + len(chunk))
                if limit is not None and got + len(chunk) > limit:
                    raise Problem(CHUNK_TOO_LONG, f"more bytes than Content-Range announced (ends at {limit})")
                f.write(chunk)
                got += len(chunk)
        finally:
            f.flush()
            db.update_upload(u["id"], received=got, touched=time.time())
    return got


#: Uploads a request is writing now. The service is one process and the check-and-add below has no
#: await in it, so the event loop makes it atomic.
WRITING: set[str] = set()


@contextmanager
def _writer(uid: str) -> Iterator[None]:
    """Claim the right to write upload ``uid`` for one request."""
    if uid in WRITING:
        raise Problem(UPLOAD_BUSY, f"upload {uid} is being written by another request; HEAD gives the offset")
    WRITING.add(uid)
    try:
        yield
    finally:
        WRITING.discard(uid)


def _receiving(db: TenantStore, uid: str) -> dict:
    u = row(db.upload, "upload", uid)
    if u["state"] != "receiving":
        raise Problem(UPLOAD_COMPLETE, f"upload {uid} is {u['state']}; create a new upload")
    return u


@router.put("/{uid}", response_model=UploadOut)
async def put(uid: str, request: Request, settings: SettingsDep, db: DB, layout: Paths) -> UploadOut:
    with _writer(uid):
        u = _receiving(db, uid)
        await receive(request, settings, layout, db, u, 0, None)
        return await run_in_threadpool(finalize, settings, layout, db, db.upload(uid))


def _parse_range(header: str, u: dict, settings: Settings) -> tuple[int, int, int | None]:
    m = CONTENT_RANGE.match(header)
    if not m:
        raise Problem(BAD_CONTENT_RANGE, "PATCH needs 'Content-Range: bytes START-END/TOTAL'")
    start, end = int(m[1]), int(m[2])
    total = None if m[3] == "*" else int(m[3])
    if end < start or (total is not None and end >= total):
        raise Problem(BAD_CONTENT_RANGE, f"range {start}-{end} is empty or past the total {total}")
    if start != u["received"]:
        kind = "a gap" if start > u["received"] else "an overlap"
        raise Problem(
            CONTENT_RANGE_MISMATCH,
            f"chunk starts at {start} but the upload holds {u['received']} bytes ({kind}); HEAD gives the offset",
        )
    if total is not None and u["size"] is not None and total != u["size"]:
        raise Problem(BAD_CONTENT_RANGE, f"Content-Range total {total} differs from the declared size {u['size']}")
    if total is not None and total > settings.max_upload_bytes:
        raise Problem(UPLOAD_TOO_LARGE, f"total {total} exceeds the limit of {settings.max_upload_bytes} bytes")
    return start, end, total


@router.patch("/{uid}", response_model=UploadOut)
async def patch(uid: str, request: Request, settings: SettingsDep, db: DB, layout: Paths) -> UploadOut:
    with _writer(uid):
        u = _receiving(db, uid)
        start, end, total = _parse_range(request.headers.get("content-range", ""), u, settings)
        if total is not None and u["size"] is None:
            db.update_upload(uid, size=total)
        got = await receive(request, settings, layout, db, u, start, end + 1)
        u = db.upload(uid)
        if got != end + 1:
            raise Problem(INCOMPLETE_CHUNK, f"chunk {start}-{end} arrived with {got - start} bytes; resume at {got}")
        if u["size"] is not None and got == u["size"]:
            return await run_in_threadpool(finalize, settings, layout, db, u)
        return upload_out(u)


@router.head("/{uid}")
def head(uid: str, db: DB) -> Response:
    u = row(db.upload, "upload", uid)
    h = {"Upload-Offset": str(u["received"]), "Cache-Control": "no-store"}
    if u["size"] is not None:
        h["Upload-Length"] = str(u["size"])
    return Response(status_code=200, headers=h)


@router.get("/{uid}", response_model=UploadOut)
def get(uid: str, db: DB) -> UploadOut:
    return upload_out(row(db.upload, "upload", uid))


@router.get("/{uid}/images")
async def images(
    uid: str,
    db: DB,
    layout: Paths,
    light: int = Query(ge=0, lt=2**31),
    view: int = Query(ge=0, lt=2**31),
    crop: str | None = Query(None, description="x,y,w,h", max_length=64),
    format: Literal["exr", "png", "f32"] = "exr",
) -> Response:
    """One sampled angular image of a ready BTF upload, as measured: the original the console
    shows beside a job's decoded image (same formats as a job's images)."""
    from sparsebtf.decode import parse_crop

    from .jobs import image_response, ready_btf

    ready_btf(db, uid)
    box = parse_crop(crop)
    img = await run_in_threadpool(_original, layout.upload_data(uid), light, view, box)
    return await run_in_threadpool(image_response, img, format)


def _original(path, light: int, view: int, box):
    from sparsebtf.decode import check_image, check_rect
    from sparsebtf.formats import open_source

    src = open_source(path)
    try:
        check_image(src.meta, light, view)
        if box is not None:
            x, y, w, h = box
            check_rect(src.meta, y, y + h, x, x + w)
        img = src.angular_image(light, view)
    finally:
        src.close()
    return img if box is None else img[y : y + h, x : x + w]


@router.delete("/{uid}", status_code=204)
async def delete(uid: str, db: DB, layout: Paths) -> Response:
    """Delete an upload no request is writing and no job uses (it holds the write claim meanwhile)."""
    with _writer(uid):
        row(db.upload, "upload", uid)
        if uid in db.active_uploads():
            raise Problem(UPLOAD_IN_USE, f"upload {uid} has an active job; cancel it first")
        await run_in_threadpool(shutil.rmtree, layout.upload_dir(uid), True)
        db.delete_upload(uid)
        return Response(status_code=204)


async def expire(settings: Settings, db: JobStore, layout: Layout) -> int:
    """One expiry round: uploads unused for ``settings.upload_ttl`` seconds, not being written
    and read by no active job, are deleted with their files. Returns how many."""
    gone = 0
    for uid in db.stale_uploads(time.time() - settings.upload_ttl):
        if uid in WRITING:
            continue
        with _writer(uid):
            await run_in_threadpool(shutil.rmtree, layout.upload_dir(uid), True)
            db.delete_upload(uid)
            gone += 1
    return gone


async def expire_forever(settings: Settings, db: JobStore, layout: Layout) -> None:
    """The app's expiry task: a round every quarter of the TTL (at most a minute apart)."""
    while True:
        await asyncio.sleep(min(settings.upload_ttl / 4, 60.0))
        try:
            await expire(settings, db, layout)
        except Exception:  # a busy database or a file in use: the next round tries again
            log.exception("upload expiry round failed")
