"""Dependencies of the routes: the app's settings, job store and data layout, the token check
(which runs before any body is read) and the capped JSON body."""

from __future__ import annotations

import hmac
import json
from typing import Annotated, Any

from fastapi import Depends, Request

from .config import Settings
from .paths import Layout
from .problems import Problem
from .store import JobStore


def get_settings(request: Request) -> Settings:
    return request.app.state.settings


def get_db(request: Request) -> JobStore:
    return request.app.state.db


def get_layout(request: Request) -> Layout:
    return request.app.state.layout


SettingsDep = Annotated[Settings, Depends(get_settings)]
DB = Annotated[JobStore, Depends(get_db)]
Paths = Annotated[Layout, Depends(get_layout)]


async def auth(request: Request, settings: SettingsDep) -> None:
    """Bearer-token check (constant-time) when a token is set; routers list it first."""
    if settings.token:
        got = request.headers.get("authorization", "")
        if not hmac.compare_digest(got.encode(), f"Bearer {settings.token}".encode()):
            raise Problem(401, "Unauthorized", "a valid bearer token is required")


async def json_body(request: Request, settings: SettingsDep) -> Any:
    """The request's JSON, read up to ``max_json_bytes`` (413 past it, without reading on)."""
    cap = settings.max_json_bytes
    declared = request.headers.get("content-length", "")
    if declared.isdigit() and len(declared) < 20 and int(declared) > cap:
        raise Problem(413, "Request too large", f"JSON bodies are limited to {cap} bytes (Content-Length {declared})")
    chunks, size = [], 0
    async for chunk in request.stream():
        size += len(chunk)
        if size > cap:
            raise Problem(413, "Request too large", f"JSON bodies are limited to {cap} bytes")
        chunks.append(chunk)
    try:
        return json.loads(b"".join(chunks) or b"null")
    except (ValueError, RecursionError) as err:
        raise Problem(400, "Invalid JSON", f"the request body is not JSON ({str(err)[:200]})") from None


JSONBody = Annotated[Any, Depends(json_body)]


def row(getter, what: str, key: str) -> dict:
    """The stored row, or a 404 problem naming the id."""
    found = getter(key)
    if found is None:
        raise Problem(404, f"Unknown {what}", f"no {what} with id {key!r}")
    return found
