"""Worker processes: claim queued jobs from SQLite and run them through the library's pipeline.

A job's ``work`` directory is the pipeline's checkpoint: the working store, the trained ensemble
and one file per encoded batch, so a worker killed at any point leaves a job that resumes where
it stopped (the archive byte-identical to an uninterrupted run).
"""

from __future__ import annotations

import ctypes
import json
import logging
import os
import shutil
import signal
import time
import traceback
from dataclasses import replace

from sparsebtf.errors import SparseBTFError
from sparsebtf.pipeline import Step, run
from sparsebtf.spec import Job

from .config import Settings
from .paths import Layout
from .store import JobStore

log = logging.getLogger("sparsebtf.worker")


class TimeLimitError(Exception):
    """A job ran past ``Settings.job_seconds``: raised at its next cancellation check."""


def _die_with_parent() -> None:
    """Linux: deliver SIGKILL to this worker when the service process dies (even by SIGKILL)."""
    try:
        libc = ctypes.CDLL("libc.so.6", use_errno=True)
        libc.prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    except OSError:
        pass


def job_spec(settings: Settings, layout: Layout, job: dict) -> Job:
    """The stored job as a pipeline job, with the paths of this data directory."""
    p = json.loads(job["params"])
    kind = p["kind"]
    spec = Job.from_json(
        {k: v for k, v in p.items() if k not in ("kind", "upload_id", "upload_ids", "name", "tau_resolved")},
        http_kind=kind,
    )
    d = layout.job_dir(job["id"])
    spec = replace(spec, scheduler=settings.dask_scheduler)
    if kind == "train":
        return spec.with_paths(inputs=[layout.upload_data(u) for u in p["upload_ids"]], output=d / "ensemble.sbens")
    spec = replace(spec, batch=settings.batch, backend=spec.backend or settings.backend)
    return spec.with_paths(
        inputs=[layout.upload_data(job["upload_id"])],
        output=d / "archive.sbtf",
        report=d / "report.json",
        ensemble=layout.ensemble(spec.ensemble) if spec.ensemble else None,
    )


def run_job(settings: Settings, layout: Layout, db: JobStore, job: dict) -> None:
    """Run one claimed job to its end state; progress, stage, ETA and timings go to the job's row."""
    jid = job["id"]
    spec = job_spec(settings, layout, job)
    layout.job_dir(jid).mkdir(parents=True, exist_ok=True)
    earlier = json.loads(job["timings"] or "{}")

    def progress(step: Step) -> None:
        timings = {k: earlier.get(k, 0.0) + v for k, v in step.timings.items()}
        if step.stage == "encode" and step.eta is not None:
            timings["encode_eta"] = step.eta
        db.update_job(jid, stage=step.stage, progress=step.fraction, heartbeat=time.time(), timings=json.dumps(timings))

    deadline = time.monotonic() + settings.job_seconds

    def cancelled() -> bool:
        if time.monotonic() > deadline:
            raise TimeLimitError(f"the job's time limit of {settings.job_seconds:g} s was reached")
        j = db.job(jid)
        return j is None or j["state"] == "cancelled"

    res = run(spec, progress, layout.job_work(jid), cancelled)
    if cancelled():  # cancelled after its last check: it must not end as succeeded
        raise InterruptedError("job cancelled")
    timings = {k: earlier.get(k, 0.0) + v for k, v in res.timings.items()}
    if spec.kind == "train":
        p = json.loads(job["params"])
        _register(layout, db, p["name"], res, timings, layout.job_dir(jid))
    shutil.rmtree(layout.job_work(jid), ignore_errors=True)  # the store is the size of the BTF: not kept
    db.update_job(
        jid,
        state="succeeded",
        stage="done",
        progress=1.0,
        finished=time.time(),
        timings=json.dumps(timings),
        fallbacks=json.dumps(res.fallbacks),
    )


def _register(layout: Layout, db: JobStore, name: str, res, timings: dict, d) -> None:
    """A trained ensemble goes under its name; the job's report holds its training trace."""
    from sparsebtf.ensemble import load_ensembles
    from sparsebtf.report import training_report, write_training_report

    dest = layout.ensemble(name)
    tmp = dest.with_name(dest.name + ".tmp")
    shutil.copyfile(res.output, tmp)
    os.replace(tmp, dest)
    info = {c: {"k": e.k, "dims": list(e.dims)} for c, e in load_ensembles(dest).items()}
    db.add_ensemble(name, str(dest), info)
    report = {"ensemble": name, **training_report(res.training or {}, timings, info, res.settings)}
    write_training_report(report, d / "report.json")


def _public(msg: str, settings: Settings, layout: Layout, job: dict) -> str:
    """A job's error as a client may read it: its inputs named by upload id, no server path."""
    p = json.loads(job["params"])
    for uid in {job["upload_id"], *p.get("upload_ids", [])}:
        msg = msg.replace(str(layout.upload_data(uid)), f"upload {uid}")
    return msg.replace(str(layout.job_dir(job["id"])), "the job").replace(str(settings.data_dir), "<data>")


def _finish(layout: Layout, db: JobStore, jid: str, state: str, error: str | None = None) -> None:
    """Record a job's end; a job deleted meanwhile (its row gone) is left alone."""
    if db.job(jid) is not None:
        db.update_job(jid, state=state, error=error, finished=time.time())


def worker_main(settings: Settings, index: int) -> None:
    """Entry point of one worker process: the settings come from the parent, pickled."""
    _die_with_parent()
    os.nice(10)  # encoding yields the CPU to the API: polls stay fast while a job runs
    layout = Layout(settings.data_dir)
    db = JobStore(layout.db)
    parent = os.getppid()
    while os.getppid() == parent:
        job = db.claim(index)
        if job is None:
            time.sleep(0.2)
            continue
        try:
            run_job(settings, layout, db, job)
        except InterruptedError:
            _finish(layout, db, job["id"], "cancelled")
        except TimeLimitError as err:
            _finish(layout, db, job["id"], "failed", str(err))
        except SparseBTFError as err:
            _finish(layout, db, job["id"], "failed", _public(str(err), settings, layout, job))
        except Exception as err:  # never lose the worker: record the failure, keep serving
            log.error("job %s failed:\n%s", job["id"], traceback.format_exc())
            _finish(
                layout,
                db,
                job["id"],
                "failed",
                f"internal error ({type(err).__name__}); the service log has the details",
            )
