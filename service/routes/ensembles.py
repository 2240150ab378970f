"""Ensembles: register an uploaded ``.sbens`` by name, or train one from BTF uploads as a job
(the job specification's training options, as ``sparsebtf train`` takes them)."""

from __future__ import annotations

import json
import shutil

from fastapi import APIRouter, Response
from pydantic import ValidationError

from sparsebtf.errors import ParameterError
from sparsebtf.spec import Job

from .. import limits
from ..config import Settings
from ..deps import DB, JSONBody, Paths, SettingsDep, row
from ..problems import MISMATCHED_UPLOADS, UPLOAD_NOT_AN_ENSEMBLE, Problem
from ..schemas import ENSEMBLE_BODY, PROBLEMS, EnsembleImport, EnsembleOut, JobOut, body, job_out
from .jobs import data_point_values, ready_btf

router = APIRouter(prefix="/v1/ensembles", tags=["ensembles"], responses=PROBLEMS)
NAME_RULE = "1 to 64 letters, digits, '_', '.' or '-', not starting with '.' or '-'"


@router.get("", response_model=list[EnsembleOut])
def list_ensembles(db: DB) -> list[EnsembleOut]:
    return [EnsembleOut(name=e["name"], info=json.loads(e["info"])) for e in db.ensembles()]


def _name(data: dict) -> str:
    name = data.get("name")
    try:
        return EnsembleImport.model_validate({"name": name, "upload_id": "0" * 32}).name
    except ValidationError:
        raise ParameterError(f"name = {name!r}: expected {NAME_RULE}") from None


@router.post(
    "",
    status_code=201,
    response_model=EnsembleOut | JobOut,
    openapi_extra=body(ENSEMBLE_BODY),
    responses={
        201: {"model": EnsembleOut, "description": "ensemble registered"},
        202: {"model": JobOut, "description": "training job queued"},
    },
)
def create(data: JSONBody, response: Response, db: DB, layout: Paths, settings: SettingsDep):
    """``{"name", "upload_id"}`` registers an uploaded ensemble (201); ``{"name", "train": {...}}``
    queues a training job (202 and its Location)."""
    if not isinstance(data, dict):
        raise ParameterError(f"an ensemble request is a JSON object, not {type(data).__name__}")
    extra = sorted(set(data) - {"name", "upload_id", "train"})
    if extra or ("train" in data) == ("upload_id" in data):
        raise ParameterError(
            'give {"name", "upload_id"} to register an uploaded ensemble, or {"name", "train"} '
            "to train one" + (f" (unknown field {extra[0]!r})" if extra else "")
        )
    name = _name(data)
    if "train" in data:
        return _train(name, data["train"], response, db, settings)
    u = row(db.upload, "upload", str(data["upload_id"]))
    if u["state"] != "ready" or u["format"] != "ensemble":
        raise Problem(
            UPLOAD_NOT_AN_ENSEMBLE,
            f"upload {u['id']} is {u['state']} ({u['format']}); upload a .sbens with kind 'ensemble'",
        )
    shutil.copyfile(layout.upload_data(u["id"]), layout.ensemble(name))
    db.add_ensemble(name, str(layout.ensemble(name)), json.loads(u["meta"]))
    response.headers["Location"] = f"/v1/ensembles/{name}"
    return EnsembleOut(name=name, info=json.loads(u["meta"]))


def _train(name: str, train: object, response: Response, db: DB, settings: Settings) -> JobOut:
    if not isinstance(train, dict):
        raise ParameterError(f"train: expected a JSON object of training options, not {type(train).__name__}")
    ids = train.get("upload_ids")
    if not isinstance(ids, list) or not 1 <= len(ids) <= 64:
        raise ParameterError(f"upload_ids = {ids!r}: expected a list of 1 to 64 upload ids")
    job = Job.from_json({k: v for k, v in train.items() if k != "upload_ids"}, http_kind="train")
    limits.check_training(job, settings, len(ids))
    uploads = [ready_btf(db, uid) for uid in ids]
    sizes = {data_point_values(u, job.patch) for u in uploads}
    if len(sizes) > 1:
        raise Problem(MISMATCHED_UPLOADS, "training uploads must share the light and view sampling")
    job.check_data(sizes.pop())
    j = db.new_job(uploads[0]["id"], {**job.options_json(), "kind": "train", "name": name, "upload_ids": ids})
    response.status_code = 202
    response.headers["Location"] = f"/v1/jobs/{j['id']}"
    return job_out(j)
