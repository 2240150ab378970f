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
    received INTEGER DEFAULT 0, state TEXT, format TEXT, meta TEXT, error TEXT);
CREATE TABLE IF NOT EXISTS jobs (
    id TEXT PRIMARY KEY, created REAL, upload_id TEXT, params TEXT, state TEXT, stage TEXT,
    progress REAL DEFAULT 0, started REAL, finished REAL, timings TEXT DEFAULT '{}', error TEXT,
    worker INTEGER, heartbeat REAL, fallbacks TEXT DEFAULT '{}');
CREATE TABLE IF NOT EXISTS ensembles (name TEXT PRIMARY KEY, created REAL, path TEXT, info TEXT);
"""
TERMINAL = ("succeeded", "failed", "cancelled")


class JobStore:
    def __init__(self, path: str | Path):
        self.path = str(path)
        self._local = threading.local()
        c = self._conn()
        c.execute("PRAGMA journal_mode=WAL")
        c.executescript(SCHEMA)
        if "fallbacks" not in {r["name"] for r in c.execute("PRAGMA table_info(jobs)")}:  # a data directory from before
            c.execute("ALTER TABLE jobs ADD COLUMN fallbacks TEXT DEFAULT '{}'")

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
    def new_upload(self, filename: str | None, size: int | None, sha256: str | None) -> dict:
        uid = uuid.uuid4().hex
        self._exec(
            "INSERT INTO uploads (id, created, filename, size, sha256, state) VALUES (?,?,?,?,?,?)",
            (uid, time.time(), filename, size, sha256, "receiving"),
        )
        return self.upload(uid)  # type: ignore[return-value]

    def upload(self, uid: str) -> dict | None:
        return self._one("SELECT * FROM uploads WHERE id=?", (uid,))

    def update_upload(self, uid: str, **kv: Any) -> None:
        self._exec(f"UPDATE uploads SET {', '.join(f'{k}=?' for k in kv)} WHERE id=?", (*kv.values(), uid))

    def delete_upload(self, uid: str) -> None:
        self._exec("DELETE FROM uploads WHERE id=?", (uid,))

    # jobs
    def new_job(self, upload_id: str, params: dict) -> dict:
        jid = uuid.uuid4().hex
        self._exec(
            "INSERT INTO jobs (id, created, upload_id, params, state, stage) VALUES (?,?,?,?,?,?)",
            (jid, time.time(), upload_id, json.dumps(params), "queued", "queued"),
        )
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
