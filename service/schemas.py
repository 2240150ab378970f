"""Request and response payloads. Job and training bodies are the job specification's own
schema (:func:`sparsebtf.spec.json_schema`): the HTTP API accepts what the CLI accepts."""

from __future__ import annotations

import json
from typing import Literal

from pydantic import BaseModel, Field

from sparsebtf.spec import json_schema

from .problems import PROBLEM

ID_PATTERN = r"^[0-9a-f]{32}$"
NAME_PATTERN = r"^[A-Za-z0-9_][A-Za-z0-9_.-]{0,63}$"


class ProblemOut(BaseModel):
    """RFC 9457 problem details."""

    type: str = Field(
        "about:blank",
        description="the kind of problem: <service>/problems/<slug>, a page saying what it means "
        "(GET /problems/ lists them), or about:blank (an unknown route, a wrong method)",
    )
    title: str
    status: int
    detail: str
    instance: str = ""


PROBLEMS = {
    code: {
        "model": ProblemOut,
        "description": "problem details",
        "content": {PROBLEM: {"schema": ProblemOut.model_json_schema()}},
    }
    for code in (400, 401, 404, 409, 413, 422)
}


class UploadIn(BaseModel):
    model_config = {"extra": "forbid"}
    size: int | None = Field(default=None, ge=0, le=2**62)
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
    created: float = Field(description="epoch seconds")
    started: float | None = Field(None, description="epoch seconds a worker first took it")
    finished: float | None = Field(
        None, description="epoch seconds it ended; a cancelled running job gets it when its worker has stopped"
    )


class EnsembleImport(BaseModel):
    """Register an uploaded ``.sbens`` under a name."""

    model_config = {"extra": "forbid"}
    name: str = Field(pattern=NAME_PATTERN)
    upload_id: str = Field(pattern=ID_PATTERN)


class EnsembleOut(BaseModel):
    name: str
    info: dict


def upload_out(u: dict) -> UploadOut:
    return UploadOut(
        id=u["id"],
        state=u["state"],
        offset=u["received"],
        size=u["size"],
        filename=u["filename"],
        format=u["format"],
        meta=json.loads(u["meta"]) if u["meta"] else None,
        error=u["error"],
    )


def job_out(j: dict) -> JobOut:
    t = json.loads(j["timings"] or "{}")
    eta = t.pop("encode_eta", None) if j["state"] == "running" else None
    t.pop("encode_eta", None)
    return JobOut(
        id=j["id"],
        upload_id=j["upload_id"],
        state=j["state"],
        stage=j["stage"],
        progress=j["progress"],
        eta_seconds=eta,
        timings=t,
        params=json.loads(j["params"]),
        error=j["error"],
        created=j["created"],
        started=j["started"],
        finished=j["finished"],
    )


def body(schema: dict) -> dict:
    """``openapi_extra`` documenting a JSON request body that the route reads itself."""
    return {"requestBody": {"required": True, "content": {"application/json": {"schema": schema}}}}


JOB_BODY = json_schema("compress", {"upload_id": {"type": "string", "pattern": ID_PATTERN}})
TRAIN_BODY = json_schema(
    "train",
    {
        "upload_ids": {
            "type": "array",
            "minItems": 1,
            "maxItems": 64,
            "items": {"type": "string", "pattern": ID_PATTERN},
        }
    },
)
ENSEMBLE_BODY = {
    "oneOf": [
        EnsembleImport.model_json_schema(),
        {
            "type": "object",
            "additionalProperties": False,
            "required": ["name", "train"],
            "properties": {"name": {"type": "string", "pattern": NAME_PATTERN}, "train": TRAIN_BODY},
        },
    ]
}
SCENE_BODY = {
    "type": "object",
    "description": "rect [x, y, w, h], interp, lights/views [[theta, phi], ...], light_indices/view_indices",
    "properties": {
        "rect": {"type": "array", "items": {"type": "integer", "minimum": 0}, "minItems": 4, "maxItems": 4},
        "interp": {"type": "string", "enum": ["nearest", "bilinear", "gaussian"]},
        "light_indices": {"type": "array", "items": {"type": "integer", "minimum": 0}},
        "view_indices": {"type": "array", "items": {"type": "integer", "minimum": 0}},
    },
    "additionalProperties": False,
}
