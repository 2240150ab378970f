"""Streaming training at scale: peak memory against the number of training patches, the update's
rate against the same process's sgemm, and how closely ``time_budget`` is kept.

Synthesises ``--materials`` at ``--size`` x ``--size`` texels and ``--sampling`` directions into
working stores, then trains (all three channels, ``--dictionaries`` K, random start, one update) on
each of ``--samples`` patches drawn over all materials, each run in a fresh process so its peak RSS
(``ru_maxrss``) is its own; the training sets stream from disk (``sparsebtf.trainset``). The
``in memory`` row holds the smallest sample in memory instead, as training did before. The last
row trains the largest sample for up to ``--budget`` seconds and reports the time it took. Two last
tables time an update's projection and selection on one warm batch, numpy and OpenCL, of random
points and of real patches (``--no-runs``: only these).

    python bench/train.py --size 160 --materials fabric,leather,metal,uniform --samples 64,1024
    python bench/train.py --size 20 --materials fabric,leather --sampling ubo2014 --dictionaries 8 --no-runs
"""

from __future__ import annotations

import argparse
import json
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench.common import median_time, recompact_limited, round_robin  # noqa: E402
from sparsebtf import defaults  # noqa: E402
from sparsebtf.backends import get_backend  # noqa: E402
from sparsebtf.compress import channels_of  # noqa: E402
from sparsebtf.directions import builtin  # noqa: E402
from sparsebtf.pipeline import train_ensembles  # noqa: E402
from sparsebtf.spec import Job  # noqa: E402
from sparsebtf.store import BTFStore, ingest  # noqa: E402
from sparsebtf.synth import SynthSource  # noqa: E402
from sparsebtf.train import TRAIN_MEMORY  # noqa: E402


def sgemm_gflops(n: int = 2048) -> float:
    a = np.random.default_rng(0).standard_normal((n, n)).astype(np.float32)
    return 2 * n**3 / median_time(lambda: a @ a, 3) / 1e9


def parts(
    dims: tuple[int, ...],
    k: int,
    batch: int,
    tau: int,
    backends: list[str],
    repeats: int = 5,
    x: np.ndarray | None = None,
    what: str = "random points",
) -> None:
    """An update's device work on one batch of points (random unless ``x``), per backend: the
    projection, the selection (timed after a projection, less the projection's median), and
    ``train_sums`` (projection, selection and the fibre sums: what one batch of an update costs),
    each rate against an sgemm timed round robin with them. On OpenCL, ``train_sums`` also runs
    with the selection's second compaction bounded at 4 allowances (``RECOMPACT_LIMIT`` before the
    fifteenth session), where a badly estimated tensor sends the batch to the exact cuts."""
    from sparsebtf.backends import opencl
    from sparsebtf.ensemble import random_orthonormal
    from sparsebtf.train import memberships

    rng = np.random.default_rng(0)
    x = rng.standard_normal((batch, *dims)).astype(np.float32) if x is None else x
    ens = random_orthonormal(rng, k, dims)
    m = rng.random((2048, 2048), dtype=np.float32)
    flops = 2 * int(np.prod(dims)) * sum(dims) * k * batch
    n = int(np.prod(dims))

    def weights(tails: np.ndarray) -> np.ndarray:
        return memberships(tails / n, 1.0)

    stages, names, fell = {"sgemm": lambda: m @ m}, [], {}
    for name in backends:
        try:
            be = get_backend(name)
        except Exception as err:  # a benchmark reports what it could not run
            print(f"{name:<10} not run ({err})")
            continue
        names.append(name)
        stages[f"{name} project"] = lambda be=be: be.project(x, ens)
        stages[f"{name} select"] = lambda be=be: be.select(be.project(x, ens), tau, 0.0)  # less project
        stages[f"{name} train_sums"] = lambda be=be: be.train_sums(x, ens, tau, weights)
        if name == "opencl":
            names.append("opencl limit 4")
            stages["opencl limit 4 project"] = stages["opencl project"]
            stages["opencl limit 4 train_sums"] = lambda be=be: recompact_limited(
                4, be.train_sums, x, ens, tau, weights
            )
            for label, limit in (("opencl", opencl.RECOMPACT_LIMIT), ("opencl limit 4", 4)):
                before = be.selection_fallbacks
                recompact_limited(limit, be.train_sums, x, ens, tau, weights)
                fell[label] = be.selection_fallbacks - before
    t = round_robin(stages, repeats)
    rate = 2 * 2048**3 / t["sgemm"] / 1e9
    print(
        f"\none batch of {batch} {what} {dims}, K = {k}, tau {tau} (medians of {repeats} rounds; sgemm {rate:.0f} GFLOP/s)"
    )
    print(
        f"{'backend':<16}{'project s':>10}{'of sgemm':>9}{'select s':>9}{'train_sums s':>13}{'of sgemm':>9}"
        f"{'exact cuts':>11}"
    )
    for name in names:
        tp, tt = t[f"{name} project"], t[f"{name} train_sums"]
        ts = t[f"{name} select"] - tp if f"{name} select" in t else float("nan")
        print(
            f"{name:<16}{tp:>10.3f}{flops / tp / 1e9 / rate:>9.2f}{ts:>9.3f}{tt:>13.3f}{flops / tt / 1e9 / rate:>9.2f}"
            f"{fell.get(name, ''):>11}"
        )


def child(a: argparse.Namespace) -> None:
    """One training run; prints a JSON line."""
    stores = [BTFStore(p) for p in a.stores.split(",")]
    job = Job.from_json(
        {
            "kind": "train",
            "inputs": ["-"],
            "dictionaries": a.dictionaries,
            "samples": a.n,
            "max_outer": a.max_outer,
            "max_inner": a.max_inner,
            "init": "random",
            "normalise": "off",
            "domain": "linear",
            "backend": a.backend,
            **({"time_budget": a.budget} if a.budget else {}),
        }
    )
    rate = sgemm_gflops()
    backend = get_backend(a.backend)
    t = time.perf_counter()
    _, info = train_ensembles(job, stores, backend, workdir=Path(a.workdir) if a.workdir else None)
    wall = time.perf_counter() - t
    dims = (stores[0].patch, stores[0].patch, stores[0].meta.n_light, stores[0].meta.n_view)
    flops = 2 * int(np.prod(dims)) * sum(dims) * a.dictionaries  # projection of one point, all K
    updates = [r for c in info.values() for r in c["trace"]]
    first = [c["trace"][0]["elapsed"] for c in info.values() if c["trace"]]
    print(
        json.dumps(
            {
                "wall": wall,
                "rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
                "points": info["Y"]["points"],
                "updates": len(updates),
                "update_s": float(np.median(first)) if first else None,
                "update_gflops": info["Y"]["points"] * flops / np.median(first) / 1e9 if first else None,
                "sgemm_gflops": rate,
                "train_s": sum(c["seconds"] for c in info.values()),
            }
        )
    )


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--size", type=int, default=160)
    ap.add_argument("--materials", default="fabric,leather,metal,uniform")
    ap.add_argument("--sampling", default="ubo2003")
    ap.add_argument("--samples", default="64,1024")
    ap.add_argument("--dictionaries", type=int, default=4)
    ap.add_argument("--backend", default="numpy")
    ap.add_argument("--budget", type=float, default=60.0, help="time budget of the last row (0: no budget row)")
    ap.add_argument("--no-runs", dest="runs", action="store_false", help="only the one-batch tables")
    ap.add_argument("--repeats", type=int, default=5, help="rounds of the one-batch tables")
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--stores", help=argparse.SUPPRESS)
    ap.add_argument("--n", type=int, help=argparse.SUPPRESS)
    ap.add_argument("--workdir", help=argparse.SUPPRESS)
    ap.add_argument("--max-outer", type=int, default=1, help=argparse.SUPPRESS)
    ap.add_argument("--max-inner", type=int, default=1, help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.child:
        return child(a)
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        t = time.perf_counter()
        paths = []
        for m in a.materials.split(","):
            ingest(SynthSource(m, a.size, builtin(a.sampling), seed=1), tmp / m, 10).close()
            paths.append(str(tmp / m))
        print(f"stores: {len(paths)} x {a.size} x {a.size} texels, {a.sampling}, {time.perf_counter() - t:.0f} s")
        sizes = [int(s) for s in a.samples.split(",")]
        runs = [(f"{min(sizes)} in memory", min(sizes), None, 1, 1, 0.0)]
        runs += [(f"{n} streamed", n, str(tmp / f"w{n}"), 1, 1, 0.0) for n in sizes]
        if a.budget:
            runs.append((f"{max(sizes)} budget {a.budget:g} s", max(sizes), str(tmp / "wb"), 6, 2, a.budget))
        if a.runs:
            print(
                f"{'run':<22}{'points':>7}{'updates':>8}{'peak RSS MiB':>13}{'update s':>9}"
                f"{'GFLOP/s':>8}{'sgemm':>7}{'ratio':>6}{'train s':>8}{'wall s':>7}"
            )
        for name, n, wd, outer, inner, budget in runs if a.runs else []:
            cmd = [sys.executable, __file__, "--child", "--stores", ",".join(paths), "--n", str(n)]
            cmd += ["--dictionaries", str(a.dictionaries), "--backend", a.backend]
            cmd += ["--max-outer", str(outer), "--max-inner", str(inner), "--budget", str(budget)]
            if wd:
                cmd += ["--workdir", wd]
                Path(wd).mkdir()
            out = subprocess.run(cmd, capture_output=True, text=True, check=True).stdout.strip().splitlines()[-1]
            r = json.loads(out)
            if wd:
                shutil.rmtree(wd)  # the training sets: as large as the sample
            ratio = r["update_gflops"] / r["sgemm_gflops"] if r["update_gflops"] else float("nan")
            print(
                f"{name:<22}{r['points']:>7}{r['updates']:>8}{r['rss_mib']:>13.0f}{r['update_s'] or 0:>9.1f}"
                f"{r['update_gflops'] or 0:>8.1f}{r['sgemm_gflops']:>7.1f}{ratio:>6.2f}{r['train_s']:>8.1f}{r['wall']:>7.1f}"
            )
        stores = [BTFStore(p) for p in paths]
        dims = (stores[0].patch, stores[0].patch, stores[0].meta.n_light, stores[0].meta.n_view)
        batch = max(1, TRAIN_MEMORY // (a.dictionaries * int(np.prod(dims)) * 4))
        # Real patches, as training reads them: one patch of each material in turn, per channel.
        real = np.stack(
            [channels_of(stores[i % len(stores)].read_patches(i // len(stores), 1))[:, 0] for i in range(batch)]
        )
        for st in stores:
            st.close()
    parts(dims, a.dictionaries, batch, 885, ["numpy", "opencl"], a.repeats)
    for c, tau in zip("YU", defaults.PRESETS[defaults.PRESET]):
        x = real[:, "YUV".index(c)]
        parts(dims, a.dictionaries, batch, tau, ["numpy", "opencl"], a.repeats, x=x, what=f"real {c} patches")


if __name__ == "__main__":
    main()
