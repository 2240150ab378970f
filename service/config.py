"""Service settings (pydantic-settings): ``SPARSEBTF_*`` environment variables, overridden by
``sparsebtf serve`` flags. One object, built once at the edge and handed to the app and, pickled,
to each worker process; nothing re-reads the environment after that."""

from __future__ import annotations

from pathlib import Path

from pydantic import AliasChoices, Field, field_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

from sparsebtf import defaults


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="SPARSEBTF_", populate_by_name=True, extra="ignore")

    data_dir: Path = Field(
        Path("./sparsebtf-data"),
        validation_alias=AliasChoices("data_dir", "SPARSEBTF_DATA"),
        description="uploads, jobs and jobs.sqlite",
    )
    host: str = "127.0.0.1"
    port: int = Field(8000, ge=0, le=65535)
    workers: int = Field(1, ge=1, le=256, description="encoding worker processes")
    token: str | None = Field(
        None,
        description="bearer token required on every route but /healthz; several, comma-separated, are "
        "tenants: each sees only its own uploads and jobs and has its own quota",
    )
    max_upload_bytes: int = Field(64 * 2**30, ge=1)
    max_json_bytes: int = Field(1 << 20, ge=1024, description="largest JSON request body")
    max_members: int = Field(100_000, ge=1, description="members of a zip/tar image set")
    max_unpacked_bytes: int = Field(64 * 2**30, ge=1, description="decompressed bytes of an image set")
    max_image_pixels: int = Field(8192 * 8192, ge=1, description="pixels of one angular image")
    body_timeout: float = Field(
        60.0, gt=0, le=86400, description="seconds a request body may stall between chunks before a 408 (bytes kept)"
    )
    job_seconds: float = Field(
        24 * 3600.0, gt=0, description="wall-clock limit of one job; past it the job fails at its next batch"
    )
    quota_bytes: int | None = Field(
        None, ge=1, description="upload bytes one token may hold at once (declared or received); none: no quota"
    )
    upload_ttl: float = Field(
        7 * 86400.0,
        gt=0,
        description="seconds after its last use (creation, a chunk, a job) that an upload no active job "
        "uses is deleted",
    )
    max_train_samples: int = Field(1024, ge=1, description="training patches a job may sample (samples)")
    max_train_steps: int = Field(64, ge=1, description="annealing steps a job may run (max_outer x max_inner)")
    max_train_uploads: int = Field(16, ge=1, le=64, description="uploads one training job may read")
    batch: int = Field(defaults.BATCH, ge=1, le=4096, description="patches per encode batch (and checkpoint)")
    backend: str | None = Field(None, description="jobs' backend when the job names none (numpy, opencl, auto)")
    dask_scheduler: str | None = Field(
        None,
        description="run jobs' batches on Dask: tcp://HOST:PORT of a scheduler, or local:N to start N local "
        "worker processes with the service; none: in the service's own workers",
    )

    @property
    def tokens(self) -> tuple[str, ...]:
        """The accepted bearer tokens (``token`` split at commas)."""
        return tuple(t.strip() for t in (self.token or "").split(",") if t.strip())

    @field_validator("data_dir")
    @classmethod
    def _absolute(cls, v: Path) -> Path:
        return Path(v).resolve()

    @field_validator("token", "backend", "dask_scheduler")
    @classmethod
    def _empty_is_none(cls, v: str | None) -> str | None:
        return v or None

    @field_validator("backend")
    @classmethod
    def _known_backend(cls, v: str | None) -> str | None:
        from sparsebtf.spec import parse

        return parse("backend", v)

    @field_validator("dask_scheduler")
    @classmethod
    def _known_scheduler(cls, v: str | None) -> str | None:
        from sparsebtf.spec import check_scheduler

        check_scheduler(v)
        return v
