"""Error against run time: the real pipeline for each setting, measured stage by stage.

One ingest and one training per input (timed, with the training trace); then, for every backend,
preset and screening level (``--screen``), encoding, archive writing, decoding one angular image and a full decode, each timed,
with the archive's storage and the error figures of :func:`sparsebtf.metrics.evaluate`.
"""

from __future__ import annotations

import contextlib
import csv
import itertools
import json
import shutil
import time
from pathlib import Path

import numpy as np

from . import defaults
from .decode import Decoder
from .errors import ParameterError
from .pipeline import data_point, open_executor, run, working_store
from .spec import Job, check_scheduler, parse

FIELDS = (
    "backend",
    "preset",
    "screen",
    "train_iterations",
    "total_s",
    "tau_y",
    "tau_u",
    "tau_v",
    "eps",
    "storage_bytes",
    "ingest_s",
    "train_s",
    "encode_s",
    "archive_s",
    "decode_image_s",
    "decode_full_s",
    "mse",
    "psnr",
    "pu2_psnr",
    "sigma_pca",
    "sigma_pca_shared_dictionaries",
)


def _listed(name: str, values: str | list) -> list:
    """Comma-separated text or a list, each item checked as the job option ``name``."""
    items = values.split(",") if isinstance(values, str) else list(values)
    if not items:
        raise ParameterError(f"{name}: give at least one value")
    return [parse(name, v) for v in items]


def sweep(
    path: str | Path,
    out: str | Path,
    presets: str | list[int],
    backends: str | list[str],
    eps: float | str = defaults.EPS,
    train_iterations: str | list[int] | int = 3,
    samples: int | str = 8,
    k: int = defaults.DICTIONARIES,
    progress=None,
    keep_store: bool = False,
    scheduler: str | None = None,
    screens: str | list[int] = "0",
) -> dict:
    """Every (training length, backend, preset, screen) through :func:`sparsebtf.pipeline.run`: one
    ingest, one training job per length (train_s is what that training took), then one compress
    job per backend and preset with its report, plus decoding one image and the whole BTF. Every
    argument is checked before any work starts; the working store is removed at the end unless
    ``keep_store``. With ``scheduler`` every job's batches run on that Dask cluster (one client,
    or one ``local:N`` cluster, for the whole sweep).

    >>> res = sweep(write(tiny, tmp / "m.npy"), tmp / "sw", "16", "bad-backend")
    Traceback (most recent call last):
    ...
    sparsebtf.errors.ParameterError: backend = 'bad-backend': must be one of numpy, opencl, auto
    """
    presets = _listed("preset", presets)
    backends = _listed("backend", backends)
    screens = _listed("screen", screens)
    iters = sorted(
        set(_listed("max_outer", [train_iterations] if isinstance(train_iterations, int) else train_iterations))
    )
    eps, samples, scheduler = parse("eps", eps), parse("samples", samples), parse("scheduler", scheduler)
    check_scheduler(scheduler)
    values = int(np.prod(data_point(path, defaults.PATCH)))
    for preset in presets:
        Job.from_json({"inputs": [str(path)], "preset": preset}).check_data(values)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    t = time.perf_counter()
    store = working_store(path, defaults.PATCH, out / "store")
    t_ingest = time.perf_counter() - t
    with contextlib.ExitStack() as stack:
        stack.callback(store.close)
        if not keep_store:
            stack.callback(shutil.rmtree, out / "store", ignore_errors=True)
        executor = stack.enter_context(open_executor(scheduler))
        rows, curves, traces = [], {}, {}
        train_tau = list(defaults.PRESETS[min(presets)])
        for it_count in iters:
            job = Job.from_json(
                {
                    "kind": "train",
                    "inputs": [str(store.path)],
                    "output": str(out / f"ensemble-it{it_count}.sbens"),
                    "dictionaries": k,
                    "samples": samples,
                    "train_sparsity": train_tau,
                    "max_outer": it_count,
                    "max_inner": 1,
                    "backend": backends[0],
                }
            )
            res = run(job, executor=executor)
            traces = {c: v["trace"] for c, v in res.training.items()}
            rows += _encode_rows(
                store,
                out,
                res.output,
                backends,
                presets,
                screens,
                eps,
                it_count,
                t_ingest,
                res.timings["train"],
                curves,
                progress,
                executor,
            )
    result = {"input": str(path), "rows": rows, "training_trace": traces, "sparsity": curves}
    (out / "sweep.json").write_text(json.dumps(result, indent=1))
    with open(out / "sweep.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=FIELDS)
        w.writeheader()
        w.writerows(rows)
    plot(result, out / "sweep.png")
    return result


def _encode_rows(
    store,
    out: Path,
    ensemble: Path,
    backends: list[str],
    presets: list[int],
    screens: list[int],
    eps: float,
    it_count: int,
    t_ingest: float,
    t_train: float,
    curves: dict,
    progress,
    executor=None,
) -> list[dict]:
    rows = []
    for name, preset, screen in itertools.product(backends, presets, screens):
        tag = f"{name}-{preset}-it{it_count}" + (f"-screen{screen}" if screen else "")
        arc = out / f"{tag}.sbtf"
        job = Job.from_json(
            {
                "inputs": [str(store.path)],
                "output": str(arc),
                "report": str(arc.with_suffix(".json")),
                "preset": preset,
                "eps": eps,
                "ensemble": str(ensemble),
                "backend": name,
                "screen": screen,
            }
        )
        res = run(job, executor=executor)
        rep, params = res.report, job.params()
        dec = Decoder(arc)
        t = time.perf_counter()
        dec.patches(np.arange(dec.archive.n_patches))
        t_full = time.perf_counter() - t
        dec.close()
        t_enc, t_arc = res.encode.seconds, res.encode.write_seconds
        rows.append(
            {
                "backend": name,
                "preset": preset,
                "screen": screen,
                "train_iterations": it_count,
                "total_s": t_ingest + t_train + t_enc + t_arc,
                "tau_y": params.tau[0],
                "tau_u": params.tau[1],
                "tau_v": params.tau[2],
                "eps": eps,
                "storage_bytes": rep["storage"]["total_bytes"],
                "ingest_s": t_ingest,
                "train_s": t_train,
                "encode_s": t_enc,
                "archive_s": t_arc,
                "decode_image_s": rep["timings"]["decode_one_image"],
                "decode_full_s": t_full,
                "mse": rep["mse"],
                "psnr": rep["psnr"],
                "pu2_psnr": rep["pu2_psnr"],
                "sigma_pca": rep["sigma_pca"],
                "sigma_pca_shared_dictionaries": rep["sigma_pca_shared_dictionaries"],
            }
        )
        curves[tag] = rep["sparsity"]
        if progress:
            progress(rows[-1])
    return rows


def pareto(points: list[tuple[float, float]]) -> list[int]:
    """Indices of the points not dominated in (time, error), both to be minimised.

    >>> pareto([(1.0, 5.0), (2.0, 3.0), (3.0, 4.0)])
    [0, 1]
    """
    keep = []
    for i, (t, e) in enumerate(points):
        if not any((t2 <= t and e2 <= e) and (t2 < t or e2 < e) for t2, e2 in points):
            keep.append(i)
    return keep


def plot(result: dict, path: Path) -> None:
    """The sweep's picture: error against run time (with the Pareto front), error against storage,
    and the training trace.

    >>> rows = [dict(backend="numpy", preset=16, train_iterations=1, total_s=1.0, mse=0.1, storage_bytes=1e5)]
    >>> plot({"rows": rows, "training_trace": {"Y": [{"elapsed": 0.1, "objective": 0.2}]}}, tmp / "sweep.png")
    >>> (tmp / "sweep.png").read_bytes()[:4]
    b'\\x89PNG'
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = result["rows"]
    fig, ax = plt.subplots(1, 3, figsize=(15, 4.2))
    last = max(r["train_iterations"] for r in rows)
    for name in sorted({r["backend"] for r in rows}):
        for preset, screen in sorted({(r["preset"], r.get("screen", 0)) for r in rows}):
            rs = sorted(
                (r for r in rows if (r["backend"], r["preset"], r.get("screen", 0)) == (name, preset, screen)),
                key=lambda r: r["total_s"],
            )
            label = f"{name} SparseBTF({preset})" + (f", screen {screen}" if screen else "")
            ax[0].plot([r["total_s"] for r in rs], [r["mse"] for r in rs], "o-", label=label)
        rs = sorted(
            (r for r in rows if r["backend"] == name and r["train_iterations"] == last and not r.get("screen", 0)),
            key=lambda r: r["preset"],
        )
        ax[1].plot(
            [r["storage_bytes"] / 1e6 for r in rs], [r["mse"] for r in rs], "o-", label=f"{name}, {last} training steps"
        )
    front = pareto([(r["total_s"], r["mse"]) for r in rows])
    ax[0].plot([rows[i]["total_s"] for i in front], [rows[i]["mse"] for i in front], "k*", ms=12, label="Pareto front")
    ax[0].set(
        xlabel="run time: ingest + training + encode + write (s)",
        ylabel="MSE",
        yscale="log",
        title="error against run time (points: training steps)",
    )
    ax[1].set(xlabel="archive size (MB)", ylabel="MSE", yscale="log", title="error against storage")
    for c, tr in result["training_trace"].items():
        ax[2].plot([x["elapsed"] for x in tr], [x["objective"] for x in tr], "o-", label=f"training {c}")
    ax[2].set(xlabel="training time (s)", ylabel="mean representation error", yscale="log", title="training trace")
    for a in ax:
        a.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
