"""The data directory's layout, in one place: every path the service and its workers use."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path


@dataclass(frozen=True)
class Layout:
    root: Path

    @property
    def db(self) -> Path:
        return self.root / "jobs.sqlite"

    def upload_dir(self, uid: str) -> Path:
        return self.root / "uploads" / uid

    def upload_data(self, uid: str) -> Path:
        return self.upload_dir(uid) / "data"

    def upload_kind(self, uid: str) -> Path:
        return self.upload_dir(uid) / "kind"

    def job_dir(self, jid: str) -> Path:
        return self.root / "jobs" / jid

    def job_work(self, jid: str) -> Path:
        """The pipeline's checkpoint directory of a job (working store, ensemble, batches)."""
        return self.job_dir(jid) / "work"

    def result(self, jid: str, name: str) -> Path:
        """A job's result file: archive.sbtf, report.json, report.png."""
        return self.job_dir(jid) / name

    def ensemble(self, name: str) -> Path:
        return self.root / "ensembles" / f"{name}.sbens"

    def create(self) -> None:
        for sub in ("uploads", "jobs", "ensembles"):
            (self.root / sub).mkdir(parents=True, exist_ok=True)
