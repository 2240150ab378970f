"""Peak RSS while ingesting and patch-iterating a large BTF (target: < 1 GB, independent of size).

Writes a synthetic .npy BTF of about --gb gigabytes with the streaming writer, then, in fresh
child processes, ingests it into a working store and iterates every patch batch, reporting each
child's peak RSS (ru_maxrss) beside the input size.

    python bench/ingest_memory.py --gb 4 --dir /tmp/sbtf-bench
"""

from __future__ import annotations

import argparse
import subprocess
import sys
from pathlib import Path

CHILD = r"""
import resource, sys, time
from sparsebtf.formats import open_source
from sparsebtf.store import BTFStore, ingest
mode, src, store = sys.argv[1:4]
t = time.perf_counter()
if mode == "ingest":
    ingest(open_source(src), store, 10)
else:
    s = BTFStore(store)
    total = 0.0
    for first, blk in s.iter_batches(4):
        total += float(blk[:, 0, 0, 0, 0, 0].sum())
print(time.perf_counter() - t, resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)
"""


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--gb", type=float, default=4.0)
    ap.add_argument("--dir", default="/tmp/sbtf-bench")
    a = ap.parse_args()
    d = Path(a.dir)
    d.mkdir(parents=True, exist_ok=True)
    # ubo2014 sampling: one texel is 151 x 151 x 3 float32 = 273,612 bytes
    texels = int(a.gb * 2**30 / (151 * 151 * 3 * 4))
    side = int(texels**0.5)
    src = d / f"big{side}.npy"
    if not src.exists():
        from sparsebtf.directions import builtin
        from sparsebtf.formats.npyfmt import write_npy
        from sparsebtf.synth import SynthSource

        write_npy(SynthSource("leather", side, builtin("ubo2014"), seed=0), src)
    size = src.stat().st_size
    print(f"input {src.name}: {side} x {side} texels, 151 x 151 directions, {size / 2**30:.2f} GiB")
    print(f"{'step':<16}{'seconds':>10}{'peak RSS MiB':>14}{'RSS / input':>13}")
    for mode in ("ingest", "iterate"):
        out = subprocess.run(
            [sys.executable, "-c", CHILD, mode, str(src), str(d / "store")], capture_output=True, text=True, check=True
        )
        secs, rss_kb = out.stdout.split()
        print(f"{mode:<16}{float(secs):>10.1f}{int(rss_kb) / 1024:>14.0f}{int(rss_kb) * 1024 / size:>13.3f}")


if __name__ == "__main__":
    main()
