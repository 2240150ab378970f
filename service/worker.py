"""Worker processes: claim queued jobs from SQLite and run them stage by stage.

A job's directory holds everything a restart needs: the working store (reused once complete), the
trained ensemble (written atomically), encode checkpoints (one file per finished batch), then the
archive and the report. A worker killed at any point leaves a job that resumes where it stopped.
"""
from __future__ import annotations

import ctypes
import json
import os
import shutil
import signal
import time
import traceback
from pathlib import Path

from sparsebtf.errors import SparseBTFError

from .config import Settings
from .store import JobStore


def job_dir(settings: Settings, jid: str) -> Path:
    return settings.data_dir / "jobs" / jid


def upload_path(settings: Settings, uid: str) -> Path:
    return settings.data_dir / "uploads" / uid / "data"


class Cancelled(Exception):
    pass


def _die_with_parent() -> None:
    """Linux: deliver SIGKILL to this worker when the service process dies (even by SIGKILL)."""
    try:
        libc = ctypes.CDLL("libc.so.6", use_errno=True)
        libc.prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    except OSError:
        pass


def _store_for(settings: Settings, uid: str, path: Path, progress):
    """The job's working store of an upload: reused once complete, else (re)ingested."""
    from sparsebtf.formats import open_source
    from sparsebtf.store import BTFStore, ingest

    if (path / "meta.json").exists():
        st = BTFStore(path)
        if st.complete:
            return st
        st.close()
    shutil.rmtree(path, ignore_errors=True)
    src = open_source(upload_path(settings, uid))
    try:
        return ingest(src, path, 10, progress)
    finally:
        src.close()


def run_training(settings: Settings, db: JobStore, job: dict) -> None:
    """A training job: learn an ensemble from one or many uploads and register it by name."""
    from sparsebtf.backends import get_backend
    from sparsebtf.compress import normalisation_stats
    from sparsebtf.ensemble import save_ensembles
    from sparsebtf.train import TrainConfig, sample_points, train

    jid, p = job["id"], json.loads(job["params"])
    d = job_dir(settings, jid)
    d.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    db.update_job(jid, stage="ingest", progress=0.0)
    stores = [_store_for(settings, uid, d / f"store-{i}", None) for i, uid in enumerate(p["upload_ids"])]
    t_ingest = time.perf_counter() - t0
    norms = [normalisation_stats(st) for st in stores] if p.get("normalise") else None
    pts = sample_points(stores, p["samples"], p["seed"], norms)
    ens, traces = {}, {}
    backend = get_backend(settings.backend)
    t0 = time.perf_counter()
    for ci, (c, x) in enumerate(pts.items()):
        db.update_job(jid, stage=f"train {c}", progress=0.1 + 0.3 * ci)
        cfg = TrainConfig(k=p["dictionaries"], sparsity=min(p["train_sparsity"], x[0].size), max_outer=p["max_outer"],
                          max_inner=p["max_inner"], seed=p["seed"], init=p.get("init", "random"))
        res = train(x, cfg, backend, progress=lambda r, ci=ci, m=cfg.max_outer: db.update_job(
            jid, progress=0.1 + 0.3 * ci + 0.3 * min(1.0, (r["outer"] + 1) / m), heartbeat=time.time()))
        ens[c], traces[c] = res.ensemble, {"stopped": res.stopped, "trace": res.trace}
        if db.job(jid)["state"] == "cancelled":
            raise Cancelled
    dest = settings.data_dir / "ensembles" / f"{p['name']}.sbens"
    save_ensembles(dest.with_suffix(".tmp"), ens)
    os.replace(dest.with_suffix(".tmp"), dest)
    info = {c: {"k": e.k, "dims": list(e.dims)} for c, e in ens.items()}
    db.add_ensemble(p["name"], str(dest), info)
    timings = {"ingest": t_ingest, "train": time.perf_counter() - t0}
    (d / "report.json").write_text(json.dumps({"ensemble": p["name"], "info": info, "timings": timings,
                                               "training_trace": traces}, default=float))
    for st in stores:
        st.close()
    db.update_job(jid, state="succeeded", stage="done", progress=1.0, finished=time.time(), timings=json.dumps(timings))


def run_job(settings: Settings, db: JobStore, job: dict) -> None:
    from sparsebtf.backends import get_backend
    from sparsebtf.compress import Params, compress, normalisation_stats, sparsity_report
    from sparsebtf.decode import Decoder
    from sparsebtf.ensemble import load_ensembles, save_ensembles
    from sparsebtf.metrics import evaluate
    from sparsebtf.train import TrainConfig, sample_points, train

    jid = job["id"]
    p = json.loads(job["params"])
    if p.get("kind") == "train":
        return run_training(settings, db, job)
    d = job_dir(settings, jid)
    d.mkdir(parents=True, exist_ok=True)
    timings = json.loads(job["timings"] or "{}")

    def stage(name: str, progress: float) -> float:
        db.update_job(jid, stage=name, progress=progress, heartbeat=time.time())
        return time.perf_counter()

    def cancelled() -> bool:
        j = db.job(jid)
        return j is None or j["state"] == "cancelled"

    def done(name: str, t0: float) -> None:
        timings[name] = timings.get(name, 0.0) + time.perf_counter() - t0
        db.update_job(jid, timings=json.dumps(timings))

    params = Params.make(tau=tuple(p["tau"]), eps=p.get("eps", 1e-5), normalise=p.get("normalise", False),
                         batch=settings.batch)  # tau resolved at submission
    backend = get_backend(p.get("backend") or settings.backend)
    t0 = stage("ingest", 0.0)
    st = _store_for(settings, job["upload_id"], d / "store",
                    lambda a, b: db.update_job(jid, progress=0.1 * a / b, heartbeat=time.time()))
    done("ingest", t0)
    if cancelled():
        raise Cancelled
    t0 = stage("train", 0.1)
    if p.get("ensemble"):
        ens = load_ensembles(settings.data_dir / "ensembles" / f"{p['ensemble']}.sbens")
    elif (d / "ensemble.sbens").exists():
        ens = load_ensembles(d / "ensemble.sbens")
    else:
        pts = sample_points([st], settings.train_samples, 0, [normalisation_stats(st)] if params.normalise else None)
        ens, traces = {}, {}
        for c, x in pts.items():
            cfg = TrainConfig(k=8, sparsity=min(params.tau[0] if c == "Y" else params.tau[1], x[0].size),
                              max_outer=settings.train_outer, max_inner=settings.train_inner, seed=0,
                              init=settings.train_init)
            res = train(x, cfg, backend)
            ens[c], traces[c] = res.ensemble, res.trace
        (d / "train_trace.json").write_text(json.dumps(traces))
        save_ensembles(d / "ensemble.tmp", ens)
        os.replace(d / "ensemble.tmp", d / "ensemble.sbens")
    done("train", t0)
    t0 = stage("encode", 0.2)
    start = time.perf_counter()

    def enc_progress(a: int, b: int) -> None:
        frac = a / b
        db.update_job(jid, progress=0.2 + 0.7 * frac, heartbeat=time.time(),
                      timings=json.dumps({**timings, "encode_eta": (time.perf_counter() - start) * (1 - frac) / max(frac, 1e-9)}))

    try:
        _, encoded = compress(st, d / "archive.sbtf", ens, params, backend, enc_progress, d / "checkpoints", cancelled)
    except InterruptedError as err:
        raise Cancelled from err
    done("encode", t0)
    t0 = stage("report", 0.9)
    dec = Decoder(d / "archive.sbtf")
    tt = time.perf_counter()
    dec.angular_image(0, 0)
    timings["decode_one_image"] = time.perf_counter() - tt
    report = evaluate(dec, st, pca=st.meta.height * st.meta.width * st.meta.n_light * st.meta.n_view * 12 <= 2**30)
    report["storage"] = dec.archive.storage()
    report["sparsity"] = sparsity_report(encoded, st, params)
    done("report", t0)
    report["timings"] = timings
    if (d / "train_trace.json").exists():
        report["training_trace"] = json.loads((d / "train_trace.json").read_text())
    (d / "report.json").write_text(json.dumps(report, indent=1, default=float))
    _report_png(report, d / "report.png")
    st.close()
    shutil.rmtree(d / "checkpoints", ignore_errors=True)
    db.update_job(jid, state="succeeded", stage="done", progress=1.0, finished=time.time(), timings=json.dumps(timings))


def _report_png(report: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 3, figsize=(15, 4))
    q = report["per_image"]["psnr"]
    ax[0].boxplot([[q["min"], q["p25"], q["median"], q["p75"], q["max"]]], whis=(0, 100))
    ax[0].set_title("PSNR per angular image (dB)")
    tr = report.get("training_trace") or {}
    for c, t in tr.items():
        ax[1].plot([r["elapsed"] for r in t], [r["objective"] for r in t], label=f"training {c}")
    ax[1].set_xlabel("seconds")
    ax[1].set_ylabel("mean representation error")
    ax[1].set_yscale("log")
    ax[1].set_title(f"error vs run time (encode {report['timings'].get('encode', 0):.1f} s, MSE {report['mse']:.3g})")
    if tr:
        ax[1].legend()
    for c, sp in report.get("sparsity", {}).items():
        ax[2].plot(sp["tau"], sp["mse"], label=f"{c} (chosen tau {sp['chosen_tau']})")
    ax[2].set(xlabel="coefficients per patch (tau)", ylabel="MSE per element", xscale="symlog", yscale="log",
              title="error vs sparsity (this job's coefficients)")
    ax[2].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)


def worker_main(env: dict[str, str], index: int) -> None:
    """Entry point of one worker process."""
    _die_with_parent()
    os.nice(10)  # encoding yields the CPU to the API: polls stay fast while a job runs
    os.environ.update(env)
    settings = Settings()
    db = JobStore(settings.data_dir / "jobs.sqlite")
    parent = os.getppid()
    while os.getppid() == parent:
        job = db.claim(index)
        if job is None:
            time.sleep(0.2)
            continue
        try:
            run_job(settings, db, job)
        except Cancelled:
            db.update_job(job["id"], state="cancelled", finished=time.time())
        except SparseBTFError as err:
            db.update_job(job["id"], state="failed", error=str(err), finished=time.time())
        except Exception as err:  # never lose the worker: record the failure, keep serving
            (job_dir(settings, job["id"]) / "error.log").write_text(traceback.format_exc())
            db.update_job(job["id"], state="failed", error=f"internal error: {type(err).__name__}: {err}", finished=time.time())
