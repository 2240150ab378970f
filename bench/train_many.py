"""Training at scale: one ensemble trained on many full-size patches of several synthetic
materials, through ``sparsebtf train`` (streaming Algorithm 1, optionally on Dask), then measured
against the released ensemble on materials of other seeds (never seen in training) by
``bench/sigma.py``.

    .venv/bin/python bench/train_many.py [--materials fabric,leather,brick,metal] [--size 160]
        [--per-material 256] [-K 8] [--max-outer 2] [--max-inner 1] [--scheduler local:2]
        [--eval-size 50] [--eval-seeds 1] [--presets 32] [--keep DIR]

Each training material (seed 201) is ingested straight from the synthesiser into a working store
(no source file); the training points go to one file per channel (the pipeline's streaming
training set). Disk: about 2 x 27 MB per training patch (the stores and the points).
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from sparsebtf.defaults import PRESETS  # noqa: E402
from sparsebtf.directions import builtin  # noqa: E402
from sparsebtf.store import ingest  # noqa: E402
from sparsebtf.synth import SynthSource  # noqa: E402

HERE = Path(__file__).resolve().parent


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--materials", default="fabric,leather,brick,metal")
    ap.add_argument("--size", type=int, default=160, help="texels per side of each training material")
    ap.add_argument("--per-material", type=int, default=256)
    ap.add_argument("-K", type=int, default=8)
    ap.add_argument("--max-outer", type=int, default=2)
    ap.add_argument("--max-inner", type=int, default=1)
    ap.add_argument("--preset", type=int, default=32, help="training sparsity: this preset's tau")
    ap.add_argument("--scheduler", default=None)
    ap.add_argument("--eval-size", type=int, default=50)
    ap.add_argument("--eval-seeds", default="1")
    ap.add_argument("--presets", default="32", help="evaluation presets")
    ap.add_argument("--keep", default=None, help="a folder to keep the ensemble and report in")
    a = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="sbtf-many-"))
    keep = Path(a.keep) if a.keep else tmp
    keep.mkdir(parents=True, exist_ok=True)
    ds = builtin("ubo2014")
    stores = []
    try:
        t0 = time.perf_counter()
        for m in a.materials.split(","):
            st = ingest(SynthSource(m, a.size, ds, ds, seed=201), tmp / f"store-{m}", 10)
            stores.append(str(st.path))
            st.close()
            print(f"ingested {m}: {time.perf_counter() - t0:.0f} s", flush=True)
        out = keep / "many.sbens"
        cmd = [sys.executable, "-m", "sparsebtf.cli", "train", *stores, "-o", str(out), "-K", str(a.K)]
        cmd += ["--samples-per-material", str(a.per_material), "--max-outer", str(a.max_outer)]
        cmd += ["--max-inner", str(a.max_inner), "--train-sparsity", ",".join(map(str, PRESETS[a.preset]))]
        cmd += ["--normalise", "off", "--domain", "linear", "--report", str(keep / "many.json"), "--json"]
        cmd += ["--checkpoint", str(tmp / "ck")] + (["--scheduler", a.scheduler] if a.scheduler else [])
        t = time.perf_counter()
        res = subprocess.run(cmd, capture_output=True, text=True)
        if res.returncode:
            raise SystemExit(res.stderr)
        info = json.loads(res.stdout)
        print(f"trained in {time.perf_counter() - t:.0f} s: {out}")
        for c, v in info["channels"].items():
            print(
                f"  {c}: {v['points']} points, {v['iterations']} updates, objective {v['objective']:.4g}, {v['seconds']:.0f} s"
            )
        if info.get("executor"):
            ex = info["executor"]
            print(f"  on Dask {ex['scheduler']}: {ex['workers']} workers, {ex['tasks']} tasks")
        shutil.rmtree(tmp / "ck", ignore_errors=True)
        for s in stores:
            shutil.rmtree(s, ignore_errors=True)
        for ens in ("released", str(out)):
            print(flush=True)
            subprocess.run(
                [sys.executable, str(HERE / "sigma.py"), "--size", str(a.eval_size), "--seeds", a.eval_seeds]
                + ["--materials", a.materials, "--presets", a.presets, "--ensemble", ens, "--normalise", "off"]
                + ["--allocate", "global"],
                check=True,
            )
    finally:
        if keep != tmp:
            shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
