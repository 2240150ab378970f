"""The job store: SQLite (WAL) with uploads, jobs and ensembles; one short transaction per call."""

from __future__ import annotations

import json
import sqlite3
import threading
import time
import uuid
from pathlib import Path
from typing import Any

SCHEMA = """
CREATE TABLE IF NOT EXISTS uploads (
    id TEXT PRIMARY KEY, created REAL, filename TEXT, size INTEGER, sha256 TEXT,
    received INTEGER DEFAULT 0, state TEXT, format TEXT, meta TEXT, error TEXT, owner TEXT DEFAULT '',
    touched REAL);
CREATE TABLE IF NOT EXISTS jobs (
    id TEXT PRIMARY KEY, created REAL, upload_id TEXT, params TEXT, state TEXT, stage TEXT,
    progress REAL DEFAULT 0, started REAL, finished REAL, timings TEXT DEFAULT '{}', error TEXT,
    worker INTEGER, heartbeat REAL, fallbacks TEXT DEFAULT '{}', owner TEXT DEFAULT '');
CREATE TABLE IF NOT EXISTS ensembles (name TEXT PRIMARY KEY, created REAL, path TEXT, info TEXT);
"""
#: Columns added since the first schema: a data directory from before gets them on open.
ADDED = (
    ("jobs", "fallbacks", "TEXT DEFAULT '{}'"),
    ("jobs", "owner", "TEXT DEFAULT ''"),
    ("uploads", "owner", "TEXT DEFAULT ''"),
    ("uploads", "touched", "REAL"),
)
TERMINAL = ("succeeded", "failed", "cancelled")


class JobStore:
    def __init__(self, path: str | Path):
        self.path = str(path)
        self._local = threading.local()
        c = self._conn()
        c.execute("PRAGMA journal_mode=WAL")
        c.executescript(SCHEMA)
        for table, column, decl in ADDED:
            if column not in {r["name"] for r in c.execute(f"PRAGMA table_info({table})")}:
                c.execute(f"ALTER TABLE {table} ADD COLUMN {column} {decl}")

    def _conn(self) -> sqlite3.Connection:
        """One connection per thread (autocommit; WAL lets readers run beside the worker's writes)."""
        c = getattr(self._local, "conn", None)
        if c is None:
            c = sqlite3.connect(self.path, timeout=30, isolation_level=None, check_same_thread=True)
            c.execute("PRAGMA synchronous=NORMAL")
            c.row_factory = sqlite3.Row
            self._local.conn = c
        return c

    def _one(self, sql: str, args: tuple = ()) -> dict | None:
        with self._conn() as c:
            row = c.execute(sql, args).fetchone()
            return dict(row) if row else None

    def _all(self, sql: str, args: tuple = ()) -> list[dict]:
        with self._conn() as c:
            return [dict(r) for r in c.execute(sql, args).fetchall()]

    def _exec(self, sql: str, args: tuple = ()) -> int:
        with self._conn() as c:
            return c.execute(sql, args).rowcount

    # uploads
    def new_upload(self, filename: str | None, size: int | None, sha256: str | None, owner: str = "") -> dict:
        uid, now = uuid.uuid4().hex, time.time()
        self._exec(
            "INSERT INTO uploads (id, created, filename, size, sha256, state, owner, touched) VALUES (?,?,?,?,?,?,?,?)",
            (uid, now, filename, size, sha256, "receiving", owner, now),
        )
        return self.upload(uid)  # type: ignore[return-value]

    def upload(self, uid: str) -> dict | None:
        return self._one("SELECT * FROM uploads WHERE id=?", (uid,))

    def update_upload(self, uid: str, **kv: Any) -> None:
        self._exec(f"UPDATE uploads SET {', '.join(f'{k}=?' for k in kv)} WHERE id=?", (*kv.values(), uid))

    def delete_upload(self, uid: str) -> None:
        self._exec("DELETE FROM uploads WHERE id=?", (uid,))

    def held_bytes(self, owner: str) -> int:
        """Upload bytes ``owner`` holds: each upload's declared size, or what arrived if more."""
        r = self._one("SELECT SUM(MAX(COALESCE(size, 0), received)) AS n FROM uploads WHERE owner=?", (owner,))
        return int(r["n"] or 0) if r else 0

    def active_uploads(self) -> set[str]:
        """Uploads some queued or running job reads (a training job reads several)."""
        used = set()
        for j in self._all("SELECT upload_id, params FROM jobs WHERE state IN ('queued', 'running')"):
            used |= {j["upload_id"], *json.loads(j["params"]).get("upload_ids", [])}
        return used

    def stale_uploads(self, before: float) -> list[str]:
        """Uploads last used before ``before`` (epoch seconds) that no active job reads."""
        rows = self._all("SELECT id FROM uploads WHERE COALESCE(touched, created) < ?", (before,))
        active = self.active_uploads()
        return [r["id"] for r in rows if r["id"] not in active]

    # jobs
    def new_job(self, upload_id: str, params: dict, owner: str = "") -> dict:
        jid, now = uuid.uuid4().hex, time.time()
        used = {upload_id, *params.get("upload_ids", [])}
        with self._conn() as c:
            c.execute(
                "INSERT INTO jobs (id, created, upload_id, params, state, stage, owner) VALUES (?,?,?,?,?,?,?)",
                (jid, now, upload_id, json.dumps(params), "queued", "queued", owner),
            )
            c.execute(f"UPDATE uploads SET touched=? WHERE id IN ({','.join('?' * len(used))})", (now, *used))
        return self.job(jid)  # type: ignore[return-value]

    def job(self, jid: str) -> dict | None:
        return self._one("SELECT * FROM jobs WHERE id=?", (jid,))

    def jobs(self) -> list[dict]:
        return self._all("SELECT * FROM jobs ORDER BY created")

    def update_job(self, jid: str, **kv: Any) -> None:
        self._exec(f"UPDATE jobs SET {', '.join(f'{k}=?' for k in kv)} WHERE id=?", (*kv.values(), jid))

    def delete_job(self, jid: str) -> None:
        self._exec("DELETE FROM jobs WHERE id=?", (jid,))

    def claim(self, worker: int) -> dict | None:
        """Atomically take the oldest queued job."""
        with self._conn() as c:
            c.execute("BEGIN IMMEDIATE")
            row = c.execute("SELECT id FROM jobs WHERE state='queued' ORDER BY created LIMIT 1").fetchone()
            if row is None:
                c.execute("COMMIT")
                return None
            c.execute(
                "UPDATE jobs SET state='running', worker=?, heartbeat=?, started=COALESCE(started, ?) WHERE id=?",
                (worker, time.time(), time.time(), row["id"]),
            )
            c.execute("COMMIT")
        return self.job(row["id"])

    def running_on(self, worker: int) -> str | None:
        """The id of the job ``worker`` is running, if any."""
        row = self._one("SELECT id FROM jobs WHERE state='running' AND worker=?", (worker,))
        return row["id"] if row else None

    def requeue(self, jid: str) -> int:
        """A running job back to the queue (its checkpoint stays, so it resumes)."""
        return self._exec("UPDATE jobs SET state='queued', worker=NULL WHERE id=? AND state='running'", (jid,))

    def retry(self, jid: str) -> int:
        """A failed or cancelled job back to the queue: its checkpoint stays, so it resumes."""
        return self._exec(
            "UPDATE jobs SET state='queued', worker=NULL, error=NULL, finished=NULL "
            "WHERE id=? AND state IN ('failed', 'cancelled') AND finished IS NOT NULL",
            (jid,),
        )

    def requeue_running(self) -> int:
        """At start-up no worker is alive: jobs left running by a killed service go back to the queue."""
        return self._exec("UPDATE jobs SET state='queued', worker=NULL WHERE state='running'")

    def counts(self) -> dict[str, int]:
        return {r["state"]: r["n"] for r in self._all("SELECT state, COUNT(*) AS n FROM jobs GROUP BY state")}

    # ensembles
    def add_ensemble(self, name: str, path: str, info: dict) -> None:
        self._exec("INSERT OR REPLACE INTO ensembles VALUES (?,?,?,?)", (name, time.time(), path, json.dumps(info)))

    def ensembles(self) -> list[dict]:
        return self._all("SELECT * FROM ensembles ORDER BY name")

    def ensemble(self, name: str) -> dict | None:
        return self._one("SELECT * FROM ensembles WHERE name=?", (name,))


class TenantStore:
    """The job store as one token sees it: its own uploads and jobs (another token's answer as
    unknown), new rows owned by it; ensembles and everything else are shared."""

    def __init__(self, db: JobStore, owner: str):
        self._db, self.owner = db, owner

    def __getattr__(self, name: str) -> Any:
        return getattr(self._db, name)

    def _own(self, found: dict | None) -> dict | None:
        return found if found is not None and found["owner"] == self.owner else None

    def upload(self, uid: str) -> dict | None:
        return self._own(self._db.upload(uid))

    def job(self, jid: str) -> dict | None:
        return self._own(self._db.job(jid))

    def jobs(self) -> list[dict]:
        return [j for j in self._db.jobs() if j["owner"] == self.owner]

    def new_upload(self, filename: str | None, size: int | None, sha256: str | None) -> dict:
        return self._db.new_upload(filename, size, sha256, self.owner)

    def new_job(self, upload_id: str, params: dict) -> dict:
        return self._db.new_job(upload_id, params, self.owner)

    def held_bytes(self) -> int:
        return self._db.held_bytes(self.owner)
