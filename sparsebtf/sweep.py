"""Error against run time: the real pipeline for each setting, measured stage by stage.

One ingest and one training per input (timed, with the training trace); then, for every backend
and preset, encoding, archive writing, decoding one angular image and a full decode, each timed,
with the archive's storage and the error figures of :func:`sparsebtf.metrics.evaluate`.
"""
from __future__ import annotations

import csv
import json
import time
from pathlib import Path

import numpy as np

from .archive import write_archive
from .backends import get_backend
from .compress import PRESETS, Params, archive_header, encode_store, encode_summary, sparsity_report
from .decode import Decoder
from .formats import open_source
from .metrics import evaluate
from .store import ingest
from .train import TrainConfig, sample_points, train

FIELDS = ("backend", "preset", "train_iterations", "total_s", "tau_y", "tau_u", "tau_v", "eps", "storage_bytes", "ingest_s", "train_s", "encode_s",
          "archive_s", "decode_image_s", "decode_full_s", "mse", "psnr", "pu2_psnr", "sigma_pca", "sigma_pca_shared_dictionaries")


def sweep(path: str | Path, out: str | Path, presets: list[int], backends: list[str], eps: float = 1e-5,
          train_iterations: list[int] | int = 3, samples: int = 8, k: int = 8, progress=None) -> dict:
    """Every (training length, backend, preset): training is one run, snapshotted at each listed
    iteration count, so 'run time' covers both how long the dictionaries were trained and how
    many coefficients each patch keeps."""
    iters = sorted({int(i) for i in np.atleast_1d(train_iterations)})
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    t = time.perf_counter()
    src = open_source(path)
    store = ingest(src, out / "store", 10)
    src.close()
    t_ingest = time.perf_counter() - t
    t = time.perf_counter()
    pts = sample_points([store], samples, 0)
    snaps: dict[int, dict] = {i: {} for i in iters}
    spent: dict[int, float] = {i: 0.0 for i in iters}
    traces = {}
    for c, x in pts.items():
        cfg = TrainConfig(k=k, sparsity=min(PRESETS[min(presets)][0 if c == "Y" else 1], x[0].size),
                          max_outer=max(iters), max_inner=1, seed=0, snapshot_at=tuple(iters))
        res = train(x, cfg, get_backend(backends[0]))
        traces[c] = res.trace
        for i in iters:
            e, secs = res.snapshots.get(i, (res.ensemble, res.trace[-1]["elapsed"]))
            snaps[i][c] = e
            spent[i] += secs
    rows, curves = [], {}
    for it_count in iters:
        ens16 = {c: e.rounded_float16() for c, e in snaps[it_count].items()}
        analysis = {c: e.analysis() for c, e in ens16.items()}
        t_train = spent[it_count]
        rows += _encode_rows(store, out, ens16, analysis, backends, presets, eps, it_count, t_ingest, t_train, curves, progress)
    del t
    result = {"input": str(path), "rows": rows, "training_trace": traces, "sparsity": curves}
    (out / "sweep.json").write_text(json.dumps(result, indent=1))
    with open(out / "sweep.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=FIELDS)
        w.writeheader()
        w.writerows(rows)
    plot(result, out / "sweep.png")
    store.close()
    return result


def _encode_rows(store, out: Path, ens16: dict, analysis: dict, backends: list[str], presets: list[int], eps: float,
                 it_count: int, t_ingest: float, t_train: float, curves: dict, progress) -> list[dict]:
    rows = []
    for name in backends:
        be = get_backend(name)
        for preset in presets:
            params = Params.make(preset=preset, eps=eps)
            t = time.perf_counter()
            res = encode_store(store, analysis, params, be)
            t_enc = time.perf_counter() - t
            arc = out / f"{name}-{preset}-it{it_count}.sbtf"
            t = time.perf_counter()
            write_archive(arc, archive_header(store.meta, store.patch, params, ens16, encode_summary(store, res)), ens16, res.channels)
            t_arc = time.perf_counter() - t
            dec = Decoder(arc)
            t = time.perf_counter()
            dec.angular_image(0, 0)
            t_img = time.perf_counter() - t
            t = time.perf_counter()
            dec.patches(np.arange(dec.archive.n_patches))
            t_full = time.perf_counter() - t
            rep = evaluate(dec, store)
            rows.append({"backend": name, "preset": preset, "train_iterations": it_count,
                         "total_s": t_ingest + t_train + t_enc + t_arc, "tau_y": params.tau[0], "tau_u": params.tau[1],
                         "tau_v": params.tau[2], "eps": eps, "storage_bytes": dec.archive.storage()["total_bytes"],
                         "ingest_s": t_ingest, "train_s": t_train, "encode_s": t_enc, "archive_s": t_arc,
                         "decode_image_s": t_img, "decode_full_s": t_full, "mse": rep["mse"], "psnr": rep["psnr"],
                         "pu2_psnr": rep["pu2_psnr"], "sigma_pca": rep["sigma_pca"],
                         "sigma_pca_shared_dictionaries": rep["sigma_pca_shared_dictionaries"]})
            curves[f"{name}-{preset}-it{it_count}"] = sparsity_report(res, store, params)
            if progress:
                progress(rows[-1])
    return rows


def pareto(points: list[tuple[float, float]]) -> list[int]:
    """Indices of the points not dominated in (time, error), both to be minimised."""
    keep = []
    for i, (t, e) in enumerate(points):
        if not any((t2 <= t and e2 <= e) and (t2 < t or e2 < e) for t2, e2 in points):
            keep.append(i)
    return keep


def plot(result: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = result["rows"]
    fig, ax = plt.subplots(1, 3, figsize=(15, 4.2))
    for name in sorted({r["backend"] for r in rows}):
        for preset in sorted({r["preset"] for r in rows}):
            rs = sorted((r for r in rows if r["backend"] == name and r["preset"] == preset), key=lambda r: r["total_s"])
            ax[0].plot([r["total_s"] for r in rs], [r["mse"] for r in rs], "o-", label=f"{name} SparseBTF({preset})")
        last = max(r["train_iterations"] for r in rows)
        rs = sorted((r for r in rows if r["backend"] == name and r["train_iterations"] == last), key=lambda r: r["preset"])
        ax[1].plot([r["storage_bytes"] / 1e6 for r in rs], [r["mse"] for r in rs], "o-", label=f"{name}, {last} training steps")
    front = pareto([(r["total_s"], r["mse"]) for r in rows])
    ax[0].plot([rows[i]["total_s"] for i in front], [rows[i]["mse"] for i in front], "k*", ms=12, label="Pareto front")
    ax[0].set(xlabel="run time: ingest + training + encode + write (s)", ylabel="MSE", yscale="log",
              title="error against run time (points: training steps)")
    ax[1].set(xlabel="archive size (MB)", ylabel="MSE", yscale="log", title="error against storage")
    for c, tr in result["training_trace"].items():
        ax[2].plot([x["elapsed"] for x in tr], [x["objective"] for x in tr], "o-", label=f"training {c}")
    ax[2].set(xlabel="training time (s)", ylabel="mean representation error", yscale="log", title="training trace")
    for a in ax:
        a.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
