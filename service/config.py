"""Service settings: environment variables (``SPARSEBTF_*``), overridden by ``sparsebtf serve`` flags."""
from __future__ import annotations

import os
from dataclasses import dataclass, field, fields
from pathlib import Path

from sparsebtf.errors import ParameterError
from sparsebtf.train import STARTS


def _env(name: str, default: str) -> str:
    return os.environ.get(f"SPARSEBTF_{name}", default)


@dataclass
class Settings:
    data_dir: Path = field(default_factory=lambda: Path(_env("DATA", "./sparsebtf-data")))
    host: str = field(default_factory=lambda: _env("HOST", "127.0.0.1"))
    port: int = field(default_factory=lambda: int(_env("PORT", "8000")))
    workers: int = field(default_factory=lambda: int(_env("WORKERS", "1")))
    token: str | None = field(default_factory=lambda: os.environ.get("SPARSEBTF_TOKEN") or None)
    max_upload_bytes: int = field(default_factory=lambda: int(_env("MAX_UPLOAD_BYTES", str(64 * 2**30))))
    max_members: int = field(default_factory=lambda: int(_env("MAX_MEMBERS", "100000")))
    max_unpacked_bytes: int = field(default_factory=lambda: int(_env("MAX_UNPACKED_BYTES", str(64 * 2**30))))
    max_image_pixels: int = field(default_factory=lambda: int(_env("MAX_IMAGE_PIXELS", str(8192 * 8192))))
    batch: int = field(default_factory=lambda: int(_env("BATCH", "4")))
    backend: str = field(default_factory=lambda: _env("BACKEND", "auto"))
    train_samples: int = field(default_factory=lambda: int(_env("TRAIN_SAMPLES", "32")))
    train_outer: int = field(default_factory=lambda: int(_env("TRAIN_OUTER", "6")))
    train_inner: int = field(default_factory=lambda: int(_env("TRAIN_INNER", "2")))
    train_init: str = field(default_factory=lambda: _env("TRAIN_INIT", "random"))

    def __post_init__(self) -> None:
        self.data_dir = Path(self.data_dir).resolve()
        if self.train_init not in STARTS:
            raise ParameterError(f"SPARSEBTF_TRAIN_INIT must be {' or '.join(STARTS)}, got {self.train_init!r}")

    def to_env(self) -> dict[str, str]:
        """The settings as environment variables, for worker processes."""
        env = {}
        for f in fields(self):
            v = getattr(self, f.name)
            if v is not None:
                key = "DATA" if f.name == "data_dir" else f.name.upper()
                env[f"SPARSEBTF_{key}"] = str(v)
        return env
