"""Scale-out on Dask: 1 against 2 workers on this machine, the scheduler's per-task overhead, the
bytes each task moves with and without a shared store, the archive bytes against a local run,
and from those measured figures the projected time of one UBO2014 material and of 100 on 1 to
256 workers.

    .venv/bin/python bench/scale.py [--size 40] [--batch 1] [--repeats 3] [--backend numpy]

The material is a synthetic fabric at 151 x 151 directions, encoded with the released
dictionaries (../shared/reference-data, K = 8 per channel) when present, else random ones. The
clusters are real ``dask scheduler`` / ``dask worker`` processes on 127.0.0.1, one thread per
worker; "shipped" runs give the client a relative store path that the workers (started in
another folder) do not see, so every batch travels with its task. Every configuration runs in
each repeat, interleaved, and the table shows medians.
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from tests.blas import ONE_BLAS_THREAD  # noqa: E402

# This process encodes with one BLAS thread, as the workers do, so that every configuration's
# coefficients can be compared bit for bit (tests/blas.py).
os.environ.update(ONE_BLAS_THREAD)

import numpy as np  # noqa: E402

from sparsebtf.backends import get_backend  # noqa: E402
from sparsebtf.cluster import DaskExecutor  # noqa: E402
from sparsebtf.compress import Params, encode_store  # noqa: E402
from sparsebtf.ensemble import import_reference_bin, random_orthonormal, save_ensembles  # noqa: E402
from sparsebtf.store import BTFStore  # noqa: E402
from tests.cluster_helpers import Cluster  # noqa: E402

REFERENCE = Path(__file__).resolve().parents[2] / "shared" / "reference-data"
UBO_PATCHES = 1600  # 400 x 400 texels in 10 x 10 patches
UBO_STORE_BYTES = 400 * 400 * 151 * 151 * 3 * 4  # the float32 working store of one material
NETWORK = 1.25e9  # bytes/s into the client: an assumed 10 Gb/s link
WORKERS = (1, 2, 4, 8, 16, 32, 64, 128, 256)


def _noop(i: int) -> int:
    return i


def ensembles(dims) -> tuple[dict, str]:
    if all((REFERENCE / f"DictEnsOrth4D{c}.bin").exists() for c in "YUV") and dims[2:] == (151, 151):
        return {c: import_reference_bin(REFERENCE / f"DictEnsOrth4D{c}.bin") for c in "YUV"}, "released, K=8"
    rng = np.random.default_rng(0)
    return {c: random_orthonormal(rng, 8, dims) for c in "YUV"}, "random, K=8"


def cli(*args: str) -> float:
    t = time.perf_counter()
    subprocess.run([sys.executable, "-m", "sparsebtf.cli", *args], check=True, capture_output=True)
    return time.perf_counter() - t


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--size", type=int, default=40, help="texels per side")
    ap.add_argument("--batch", type=int, default=1, help="patches per task")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--backend", default="numpy")
    a = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="sbtf-scale-"))
    (tmp / "elsewhere").mkdir()
    print(f"# {a.size} x {a.size} fabric, 151 x 151 directions, batch {a.batch}, backend {a.backend}; in {tmp}")
    cli("synth", str(tmp / "m.npy"), "--material", "fabric", "--size", str(a.size), "--sampling", "ubo2014")
    cli("convert", str(tmp / "m.npy"), str(tmp / "m.btf"))
    (tmp / "m.npy").unlink()
    from sparsebtf.pipeline import working_store

    t = time.perf_counter()
    working_store(tmp / "m.btf", 10, tmp / "store").close()
    t_ingest = time.perf_counter() - t
    store = BTFStore(tmp / "store")
    dims = (10, 10, store.meta.n_light, store.meta.n_view)
    ens, which = ensembles(dims)
    with open(tmp / "e.sbens", "wb") as f:
        save_ensembles(f, ens)
    print(
        f"# dictionaries: {which}; {store.n_patches} patches; ingest {t_ingest:.2f} s "
        f"({store.n_patches * 3 * store.patch_values * 4 / t_ingest / 1e6:.0f} MB/s of store)"
    )

    # Byte identity through the CLI, as a user runs it.
    common = ["--ensemble", str(tmp / "e.sbens"), "--normalise", "off", "--domain", "linear", "--preset", "32"]
    common += ["--backend", a.backend, "--batch", str(a.batch), "--pca", "off"]
    t_cli_local = cli("compress", str(tmp / "m.btf"), "-o", str(tmp / "local.sbtf"), *common)
    t_cli_dask = cli("compress", str(tmp / "m.btf"), "-o", str(tmp / "dask.sbtf"), *common, "--scheduler", "local:2")
    same = (tmp / "local.sbtf").read_bytes() == (tmp / "dask.sbtf").read_bytes()
    print(
        f"compress (CLI, whole job): local {t_cli_local:.1f} s, --scheduler local:2 {t_cli_dask:.1f} s; "
        f"archives byte-identical: {same} ({(tmp / 'local.sbtf').stat().st_size} bytes)"
    )

    params = Params.make(preset=32, batch=a.batch)
    analysis = {c: e.rounded_float16().analysis() for c, e in ens.items()}
    backend = get_backend(a.backend)
    one, two = (
        Cluster(tmp / "c1", 1, cwd=tmp / "elsewhere").start(),
        Cluster(tmp / "c2", 2, cwd=tmp / "elsewhere").start(),
    )
    rows: dict[str, list] = {}
    try:
        with DaskExecutor(one.address) as ex1, DaskExecutor(two.address) as ex2:
            os.chdir(tmp)
            relative = BTFStore("store")  # the workers run in tmp/elsewhere: they do not see it
            configs = {
                "local (this process)": (store, None),
                "dask, 1 worker, shared store": (store, ex1),
                "dask, 2 workers, shared store": (store, ex2),
                "dask, 2 workers, batches shipped": (relative, ex2),
            }
            for rep in range(a.repeats + 1):  # the first round warms every worker up and is not counted
                for name, (st, ex) in configs.items():
                    before = dict(ex.stats) if ex is not None else None
                    t = time.perf_counter()
                    res = encode_store(st, analysis, params, backend, executor=ex)
                    wall = time.perf_counter() - t
                    d = (
                        {k: ex.stats[k] - before[k] for k in ("tasks", "bytes_sent", "bytes_received", "task_seconds")}
                        if ex
                        else None
                    )
                    if rep:
                        rows.setdefault(name, []).append((wall, d, res.channels["Y"].values.sum()))
            # The scheduler's own round trip: tasks that do nothing.
            futs = ex1.client.map(_noop, range(400), pure=False)
            ex1.client.gather(futs)
            t = time.perf_counter()
            futs = ex1.client.map(_noop, range(400), pure=False)
            ex1.client.gather(futs)
            noop = (time.perf_counter() - t) / 400
            relative.close()
    finally:
        one.stop()
        two.stop()
        store.close()

    med = {n: statistics.median(r[0] for r in v) for n, v in rows.items()}
    sums = {n: {r[2] for r in v} for n, v in rows.items()}
    assert len(set().union(*sums.values())) == 1, "a configuration encoded differently"
    base = med["local (this process)"]
    print()
    print(
        f"{'configuration':36} {'encode s':>9} {'vs local':>9} {'tasks':>6} {'task s':>7} {'sent/task':>10} {'back/task':>10}"
    )
    for n, v in rows.items():
        d = v[-1][1]
        if d is None:
            print(f"{n:36} {med[n]:9.2f} {1.0:9.2f} {'':>6} {'':>7} {'':>10} {'':>10}")
            continue
        print(
            f"{n:36} {med[n]:9.2f} {base / med[n]:9.2f} {d['tasks']:6d} {d['task_seconds'] / d['tasks']:7.3f} "
            f"{d['bytes_sent'] / d['tasks'] / 1e6:8.2f}MB {d['bytes_received'] / d['tasks'] / 1e6:8.3f}MB"
        )
    t1, t2 = med["dask, 1 worker, shared store"], med["dask, 2 workers, shared store"]
    eff = t1 / (2 * t2)
    one_rows = rows["dask, 1 worker, shared store"]  # one thread: tasks run one after another
    task_s = statistics.median(r[1]["task_seconds"] / r[1]["tasks"] for r in one_rows)
    overhead = statistics.median((r[0] - r[1]["task_seconds"]) / r[1]["tasks"] for r in one_rows)
    shipped = rows["dask, 2 workers, batches shipped"][-1][1]
    ship_bytes = shipped["bytes_sent"] / shipped["tasks"]
    back_bytes = shipped["bytes_received"] / shipped["tasks"]
    print()
    print(f"efficiency 1 -> 2 workers on this 2-core machine: {eff:.2f} (T1 / (2 T2), the client on the same cores)")
    print(
        f"per-task overhead: {overhead * 1e3:.1f} ms per task at 1 worker (median of wall - task time; client included); "
        f"a no-op task round trip {noop * 1e3:.2f} ms"
    )

    tasks = -(-UBO_PATCHES // a.batch)
    ingest_ubo = t_ingest * UBO_PATCHES / store.n_patches
    print()
    print("Projected encode time (minutes) of one UBO2014 material (1600 patches) and of 100, from the figures above.")
    print(
        f"Assumptions: each worker a core as fast as one worker here ({task_s:.3f} s per task of {a.batch} patch(es));"
    )
    print(f"the measured 2-worker efficiency {eff:.2f} holds at every size; the client's cost per task")
    print(f"({overhead * 1e3:.1f} ms: scheduling, results, the global allocation) is serial and added (Amdahl);")
    print(f"shipped batches ({ship_bytes / 1e6:.1f} MB each) and results ({back_bytes / 1e6:.2f} MB) cross one")
    print(
        f"{NETWORK * 8 / 1e9:.0f} Gb/s link into the client; 100 materials run one after another (one service worker)."
    )
    print(
        f"Ingest of one material here: {ingest_ubo / 60:.1f} min ({UBO_STORE_BYTES / 1e9:.0f} GB of float32 store), not included."
    )
    print(f"{'workers':>8} {'1 shared':>10} {'1 shipped':>10} {'100 shared':>11} {'100 shipped':>12}")
    for w in WORKERS:
        compute = tasks * task_s / (w * (eff if w > 1 else 1.0))
        serial = tasks * overhead
        net_shared = tasks * back_bytes / NETWORK
        net_shipped = tasks * (ship_bytes + back_bytes) / NETWORK
        one_shared = max(compute, net_shared) + serial
        one_shipped = max(compute, net_shipped) + serial
        print(
            f"{w:8d} {one_shared / 60:10.2f} {one_shipped / 60:10.2f} {100 * one_shared / 60:11.1f} {100 * one_shipped / 60:12.1f}"
        )


if __name__ == "__main__":
    main()
