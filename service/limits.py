"""The service's limits on what one request may cost, in one place: how much a job may train,
and how many upload bytes a token may hold (``Settings.quota_bytes``)."""

from __future__ import annotations

from sparsebtf.errors import ParameterError
from sparsebtf.spec import Job

from .config import Settings
from .problems import QUOTA_EXCEEDED, Problem
from .store import TenantStore


def check_training(job: Job, settings: Settings, uploads: int = 1) -> None:
    """Refuse a job that would train past the service's limits (a compress job without an
    ensemble trains one first); the message names the option, the limit and its setting."""
    checks = (
        ("upload_ids", uploads, settings.max_train_uploads, "uploads", "MAX_TRAIN_UPLOADS"),
        (
            "samples" if job.samples_per_material is None else "samples_per_material x uploads",
            job.training_samples(uploads),
            settings.max_train_samples,
            "samples",
            "MAX_TRAIN_SAMPLES",
        ),
        (
            "max_outer x max_inner",
            job.max_outer * job.max_inner,
            settings.max_train_steps,
            "annealing steps",
            "MAX_TRAIN_STEPS",
        ),
    )
    for name, value, limit, what, env in checks:
        if value > limit:
            raise ParameterError(f"{name} = {value}: this service trains with at most {limit} {what} (SPARSEBTF_{env})")


def room(settings: Settings, db: TenantStore, upload: dict | None = None) -> int | None:
    """Bytes the token may still add, counting ``upload`` as empty (it is being rewritten); None: no quota."""
    if settings.quota_bytes is None:
        return None
    held = db.held_bytes()
    if upload is not None:
        held -= max(upload["size"] or 0, upload["received"])
    return settings.quota_bytes - held


def quota_problem(settings: Settings, wanted: int) -> Problem:
    return Problem(
        QUOTA_EXCEEDED,
        f"{wanted} more bytes would pass this token's quota of {settings.quota_bytes} bytes; delete uploads first",
    )
