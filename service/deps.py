"""Dependencies of the routes: the app's settings, the token check (which runs before any body
is read and names the tenant), the job store as that tenant sees it, the data layout and the
capped JSON body."""

from __future__ import annotations

import hashlib
import hmac
import json
from typing import Annotated, Any

from fastapi import Depends, Request

from .config import Settings
from .paths import Layout
from .problems import INVALID_JSON, JSON_TOO_LARGE, UNAUTHORIZED, UNKNOWN, Problem
from .store import TenantStore


def get_settings(request: Request) -> Settings:
    return request.app.state.settings


SettingsDep = Annotated[Settings, Depends(get_settings)]


def owner_of(token: str) -> str:
    """The tenant a token names, as stored in the rows: a hash, never the token itself."""
    return hashlib.sha256(token.encode()).hexdigest()[:16]


async def auth(request: Request, settings: SettingsDep) -> str:
    """Bearer-token check (constant-time, every token compared) when tokens are set; the tenant's
    id ('' without tokens). Routers list it first, so it runs before any body is read."""
    if not settings.tokens:
        return ""
    got = request.headers.get("authorization", "").encode()
    matches = [hmac.compare_digest(got, f"Bearer {t}".encode()) for t in settings.tokens]
    if not any(matches):
        raise Problem(UNAUTHORIZED, "a valid bearer token is required")
    return owner_of(settings.tokens[matches.index(True)])


def get_db(request: Request, owner: Annotated[str, Depends(auth)]) -> TenantStore:
    return TenantStore(request.app.state.db, owner)


def get_layout(request: Request) -> Layout:
    return request.app.state.layout


DB = Annotated[TenantStore, Depends(get_db)]
Paths = Annotated[Layout, Depends(get_layout)]


async def json_body(request: Request, settings: SettingsDep) -> Any:
    """The request's JSON, read up to ``max_json_bytes`` (413 past it, without reading on)."""
    cap = settings.max_json_bytes
    declared = request.headers.get("content-length", "")
    if declared.isdigit() and len(declared) < 20 and int(declared) > cap:
        raise Problem(JSON_TOO_LARGE, f"JSON bodies are limited to {cap} bytes (Content-Length {declared})")
    chunks, size = [], 0
    async for chunk in request.stream():
        size += len(chunk)
        if size > cap:
            raise Problem(JSON_TOO_LARGE, f"JSON bodies are limited to {cap} bytes")
        chunks.append(chunk)
    try:
        return json.loads(b"".join(chunks) or b"null")
    except (ValueError, RecursionError) as err:
        raise Problem(INVALID_JSON, f"the request body is not JSON ({str(err)[:200]})") from None


JSONBody = Annotated[Any, Depends(json_body)]


def row(getter, what: str, key: str) -> dict:
    """The stored row, or a 404 problem naming the id."""
    found = getter(key)
    if found is None:
        raise Problem(UNKNOWN[what], f"no {what} with id {key!r}")
    return found
