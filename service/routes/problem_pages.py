"""The pages of the problem types: what each ``type`` URI of a problem response resolves to
(RFC 9457 asks that a problem type's URI give human-readable documentation). Public, like the
API's own description."""

from __future__ import annotations

import html
import re

from fastapi import APIRouter
from fastapi.responses import HTMLResponse
from starlette.exceptions import HTTPException

from ..problems import ProblemType, all_types

router = APIRouter(prefix="/problems", tags=["system"])
STYLE = "body{font:16px/1.5 system-ui,sans-serif;max-width:46em;margin:2em auto;padding:0 1em}code{font-size:90%}"


def _page(title: str, body: str) -> HTMLResponse:
    return HTMLResponse(
        f"<!doctype html><html lang=en><meta charset=utf-8><title>{html.escape(title)} - sparsebtf</title>"
        f"<style>{STYLE}</style><h1>{html.escape(title)}</h1>{body}</html>"
    )


def _about(kind: ProblemType) -> str:
    """What the kind means, as HTML: escaped, `code` spans as code."""
    return re.sub(r"`([^`]+)`", r"<code>\1</code>", html.escape(kind.about, quote=False))


def _item(kind: ProblemType) -> str:
    return f"<dt><a href='{kind.slug}'>{html.escape(kind.title)}</a> ({kind.status})</dt><dd>{_about(kind)}</dd>"


@router.get("/", response_class=HTMLResponse)
def index() -> HTMLResponse:
    """Every kind of problem the service answers with, its HTTP status and what it means."""
    items = "".join(_item(k) for k in all_types().values())
    intro = (
        "<p>Every error of the sparsebtf service is <code>application/problem+json</code> (RFC 9457). Its "
        "<code>type</code> is one of these pages; its <code>detail</code> names the field, the value and the fault. "
        "Problems of no kind listed here (an unknown route, a wrong method) are <code>about:blank</code>.</p>"
    )
    return _page("Problem types", f"{intro}<dl>{items}</dl>")


@router.get("/{slug}", response_class=HTMLResponse, responses={404: {"description": "no such problem type"}})
def page(slug: str) -> HTMLResponse:
    """One kind of problem: its title, HTTP status and what it means."""
    kind = all_types().get(slug)
    if kind is None:
        raise HTTPException(404, f"no problem type {slug!r}; /problems/ lists them")
    return _page(
        kind.title, f"<p>HTTP status {kind.status}.</p><p>{_about(kind)}</p><p><a href='./'>All problem types</a></p>"
    )
