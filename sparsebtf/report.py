"""A compress job's error report: metrics against the input, storage, timings, the training trace
and the error-vs-sparsity curves, as JSON with a PNG beside it (error against run time and
against sparsity, PSNR spread over the angular images)."""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import TYPE_CHECKING

from . import defaults
from .allocation import at_cap
from .backends import Dispatch
from .compress import sparsity_report
from .decode import Decoder, open_decoder
from .metrics import evaluate, seams
from .spec import Job
from .store import BTFStore

if TYPE_CHECKING:
    from .pipeline import RunResult


def build_report(job: Job, res: RunResult, store: BTFStore, timings: dict[str, float], backend: Dispatch) -> dict:
    """The report of one compress job's output (see the module docstring), whichever codec
    wrote it; sigma against PCA when the BTF is small enough for the baseline
    (:data:`sparsebtf.defaults.PCA_AUTO_SAMPLES`); with codec auto, both codecs' measured figures.

    >>> from sparsebtf.pipeline import run
    >>> res = run(Job.from_json({"inputs": [str(write(tiny, tmp / "m.npy"))], "output": str(tmp / "m.sbtf"),
    ...     "report": str(tmp / "r.json"), "tau": [20, 4, 4], "patch": 3, "dictionaries": 2, "samples": 2,
    ...     "max_outer": 1, "max_inner": 1, "backend": "numpy"}))   # run() builds the report
    >>> sorted(k for k in res.report if k in ("mse", "pu2_psnr", "sigma_pca", "storage"))
    ['mse', 'pu2_psnr', 'sigma_pca', 'storage']
    """
    dec = open_decoder(res.output, backend)
    t = time.perf_counter()
    dec.angular_image(0, 0)
    one_image = time.perf_counter() - t
    m = store.meta
    small = m.height * m.width * m.n_light * m.n_view <= defaults.PCA_AUTO_SAMPLES
    report = evaluate(dec, store, pca=job.pca == "on" or (job.pca == "auto" and small))
    report["storage"] = dec.storage()
    m = store.meta  # the sampled directions, for pickers that show them
    report["directions"] = {
        k: {"theta_deg": d.theta_deg.tolist(), "phi_deg": d.phi_deg.tolist()}
        for k, d in (("light", m.light), ("view", m.view))
    }
    filtered = isinstance(dec, Decoder) and "deblock" in dec.archive.header
    report["seams"] = seams(dec, store, Decoder(res.output, backend, deblock=False) if filtered else None)
    report["timings"] = {**timings, "decode_one_image": one_image}
    hidden = ("inputs", "output", "report", "workdir", "scheduler")  # paths, and a service's own address
    report["job"] = {k: v for k, v in job.to_json().items() if k not in hidden}
    if res.executor is not None:  # where the batches ran and what moved (the address is the operator's)
        report["executor"] = {k: v for k, v in res.executor.items() if k != "scheduler"}
    if res.codecs is not None:
        report["codecs"] = res.codecs
    if res.settings is not None:
        report["settings"] = res.settings
    if res.pca is not None:
        report["codec"] = res.pca.summary()
        report["backend"] = {"name": "numpy", "fallback_batches": 0}
        _targets(report, job, res.pca.predicted_mse, res.pca.target_met)
        dec.close()
        return report
    result = res.encode
    report["codec"] = {"codec": "sparsebtf"}
    # The fitted border filter (sparsebtf.deblock): every error figure above includes it.
    report["deblock"] = {"applied": "deblock" in dec.archive.header, **dec.archive.header.get("deblock", {})}
    base = dec.archive.base  # the shared angular base (sparsebtf.angular_base), in every error figure too
    report["base"] = {"applied": base is not None, **(base.summary() if base is not None else {})}
    if base is None:
        report["base"]["why_not"] = (
            f"normalise {job.normalise}, domain {job.domain}: a base needs linear, unnormalised"
            if job.normalise == "on" or job.domain != "linear"
            else "base 0: asked for, or the trial's choice (settings)"
        )
    report["sparsity"] = sparsity_report(result, store, job.params())
    report["timings"]["write_archive"] = result.write_seconds
    report["backend"] = {"name": result.backend, "fallback_batches": result.fallbacks}
    if result.allocation is not None:
        a = result.allocation
        report["allocation"] = {
            "mode": "global",
            "coefficients": a.coefficients,
            "payload_bytes": a.payload_bytes,
            "patches_at_cap": at_cap(a, result.candidates[0]),
        }
        _targets(report, job, a.predicted_mse, a.target_met)
    if res.training is not None:
        report["training_trace"] = {c: v["trace"] for c, v in res.training.items()}
    dec.close()
    return report


def _targets(report: dict, job: Job, predicted: float, met: bool | None) -> None:
    """Each target the job set beside the value achieved (measured on the decoded output)."""
    report.setdefault("allocation", {}).update(
        predicted_mse=predicted,
        target_met=met,
        target_mse=job.target_mse,
        achieved_mse=report["mse"],
        target_psnr=job.target_psnr,
        achieved_psnr=report["psnr"],
        target_pu2_psnr=job.target_pu2_psnr,
        achieved_pu2_psnr=report["pu2_psnr"],
    )


def write_report(report: dict, path: str | Path) -> None:
    """A report as JSON at ``path`` with its picture (:func:`report_png`) beside it, as ``.png``.

    >>> rep = {"per_image": {"psnr": dict(min=20, p25=25, median=30, p75=35, max=40)}, "timings": {}, "mse": 0.1}
    >>> write_report(rep, tmp / "r.json")
    >>> (tmp / "r.json").exists(), (tmp / "r.png").read_bytes()[:4]
    (True, b'\\x89PNG')
    """
    path = Path(path)
    path.write_text(json.dumps(report, indent=1, default=float))
    report_png(report, path.with_suffix(".png"))


def _trace_panel(ax, traces: dict[str, list[dict]], title: str) -> None:
    """Training objective against seconds, one line per channel (log axis when it can be)."""
    for c, t in traces.items():
        ax.plot([r["elapsed"] for r in t], [r["objective"] for r in t], "o-", label=f"training {c}")
    ax.set_xlabel("seconds")
    ax.set_ylabel("mean representation error")
    if any(r["objective"] > 0 for t in traces.values() for r in t):  # a log axis needs a positive value
        ax.set_yscale("log")
    ax.set_title(title)
    if traces:
        ax.legend()


def training_report(training: dict, timings: dict, info: dict, settings: dict | None = None) -> dict:
    """What a training run reports: the dictionaries (``info``: K and dims per channel), the
    stage timings, per channel how training stopped and its trace (objective against time), and
    the trial behind its auto settings (``settings``: what was chosen and each candidate's error).

    >>> rep = training_report({"Y": {"stopped": "binary", "trace": [], "iterations": 0}}, {"train": 1.0}, {})
    >>> rep["training_trace"]["Y"]["stopped"]
    'binary'
    """
    traces = {c: {"stopped": v["stopped"], "trace": v["trace"]} for c, v in training.items()}
    return {"info": info, "timings": timings, "training_trace": traces, "settings": settings}


def write_training_report(report: dict, path: str | Path) -> None:
    """A training report as JSON at ``path`` and its objective-against-time plot beside it (.png).

    >>> rec = [{"elapsed": 0.5, "objective": 0.2}, {"elapsed": 1.0, "objective": 0.1}]
    >>> write_training_report(training_report({"Y": {"stopped": "binary", "trace": rec}}, {}, {}), tmp / "t.json")
    >>> (tmp / "t.png").read_bytes()[:4]
    b'\\x89PNG'
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    path = Path(path)
    path.write_text(json.dumps(report, indent=1, default=float))
    fig, ax = plt.subplots(figsize=(7, 4))
    traces = {c: v["trace"] for c, v in report["training_trace"].items()}
    stops = ", ".join(f"{c}: {v['stopped']}" for c, v in report["training_trace"].items())
    _trace_panel(ax, traces, f"training (stopped {stops})")
    fig.tight_layout()
    fig.savefig(path.with_suffix(".png"), dpi=80)
    plt.close(fig)


def report_png(report: dict, path: Path) -> None:
    """Three panels: PSNR per angular image, training objective against time, error against tau.

    >>> rep = {"per_image": {"psnr": dict(min=20, p25=25, median=30, p75=35, max=40)}, "timings": {}, "mse": 0.1,
    ...        "sparsity": {"Y": {"tau": [0, 1, 2], "mse": [1.0, 0.5, 0.2], "chosen_tau": 2}}}
    >>> report_png(rep, tmp / "p.png")
    >>> (tmp / "p.png").read_bytes()[:4]
    b'\\x89PNG'
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 3, figsize=(15, 4))
    q = report["per_image"]["psnr"]
    ax[0].boxplot([[q["min"], q["p25"], q["median"], q["p75"], q["max"]]], whis=(0, 100))
    ax[0].set_title("PSNR per angular image (dB)")
    _trace_panel(
        ax[1],
        report.get("training_trace") or {},
        f"error vs run time (encode {report['timings'].get('encode', 0):.1f} s, MSE {report['mse']:.3g})",
    )
    for c, sp in report.get("sparsity", {}).items():
        ax[2].plot(sp["tau"], sp["mse"], label=f"{c} (chosen tau {sp['chosen_tau']})")
    positive = any(v > 0 for sp in report.get("sparsity", {}).values() for v in sp["mse"])
    ax[2].set(
        xlabel="coefficients per patch (tau)",
        ylabel="MSE per element",
        xscale="symlog",
        yscale="log" if positive else "linear",
        title="error vs sparsity (this job's coefficients)",
    )
    if report.get("sparsity"):
        ax[2].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)
