"""One whole material through the encode, as issue 17's "one UBO2014 material in 6 minutes"
counts it: a synthetic BTF at UBO2014's size (400 x 400 texels, 151 x 151 directions) ingested
once into a working store, then :func:`sparsebtf.compress.encode_store` (reading the store,
YUV, the projections, the selection and the global allocation at SparseBTF(32)) with the
released ensembles (K = 8 per channel), once per ``--screens`` level, in turn.

A whole material takes minutes per run, so each level runs ``--repeats`` times (default once),
round robin, and the table shows medians; the encodes after the first compare their choices
with the first level's. The store (44 GB at full size, float32) is kept at ``--store`` and reused
by later runs with the same material, size and seed; its ingest is timed only when it is made.

    python bench/material.py --store /tmp/leather-400 --material leather --screens 0,1,2
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from sparsebtf import defaults  # noqa: E402
from sparsebtf.backends import get_backend  # noqa: E402
from sparsebtf.compress import Params, encode_store  # noqa: E402
from sparsebtf.directions import builtin  # noqa: E402
from sparsebtf.ensemble import import_reference_bin  # noqa: E402
from sparsebtf.store import BTFStore, ingest  # noqa: E402
from sparsebtf.synth import SynthSource  # noqa: E402

REFERENCE = Path(__file__).resolve().parents[2] / "shared" / "reference-data"


def working_store(path: Path, material: str, size: int, seed: int) -> BTFStore:
    """The store at ``path`` if it holds this material, else a fresh ingest (timed, with a bar)."""
    tag = {"material": material, "size": size, "seed": seed}
    marker = path / "bench-material.json"
    if marker.exists() and json.loads(marker.read_text()) == tag:
        return BTFStore(path)
    if path.exists():
        raise SystemExit(f"{path} exists and holds something else: remove it or pick another --store")
    source = SynthSource(material, size, builtin("ubo2014"), seed=seed)
    bar = tqdm(total=1, unit="patch", desc="ingest")

    def progress(done: int, total: int) -> None:
        bar.total = total
        bar.update(done - bar.n)

    t0 = time.perf_counter()
    store = ingest(source, path, 10, progress)
    bar.close()
    print(f"ingest: {time.perf_counter() - t0:.0f} s for {store.n_patches} patches")
    marker.write_text(json.dumps(tag))
    return store


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--store", type=Path, required=True)
    ap.add_argument("--material", default="leather")
    ap.add_argument("--size", type=int, default=400)
    ap.add_argument("--seed", type=int, default=11)
    ap.add_argument("--screens", default="1,2,0", help="screening levels (0: Algorithm 2 on all K)")
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--backend", default="opencl")
    a = ap.parse_args()
    if not REFERENCE.exists():
        raise SystemExit(f"{REFERENCE} is absent: this benchmark encodes with the released ensembles")
    store = working_store(a.store, a.material, a.size, a.seed)
    ens = {c: import_reference_bin(REFERENCE / f"DictEnsOrth4D{c}.bin") for c in "YUV"}
    be = get_backend(a.backend)
    screens = [int(s) for s in a.screens.split(",")]
    times: dict[int, list[float]] = {s: [] for s in screens}
    results = {}
    for _ in range(a.repeats):
        for s in screens:
            params = Params(tuple(defaults.PRESETS[defaults.PRESET]), screen=s)
            results[s] = encode_store(store, ens, params, be)
            times[s].append(results[s].seconds)
            print(f"screen {s}: {results[s].seconds:.0f} s", flush=True)
    first = results[screens[0]]
    print(
        f"\n{a.material} {a.size} x {a.size}, {store.n_patches} patches x 3 channels, backend {be.name}, "
        f"SparseBTF({defaults.PRESET}), global allocation; medians of {a.repeats}"
    )
    print(f"{'screen':>7}{'encode s':>10}{'minutes':>9}{'same dictionary':>17}{'predicted MSE':>15}")
    for s in screens:
        med = float(np.median(times[s]))
        r = results[s]
        same = np.mean([np.mean(r.channels[c].dictionary == first.channels[c].dictionary) for c in "YUV"])
        print(f"{s:>7}{med:>10.0f}{med / 60:>9.1f}{same:>17.3f}{r.allocation.predicted_mse:>15.4e}")
    store.close()


if __name__ == "__main__":
    main()
