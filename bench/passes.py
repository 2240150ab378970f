"""The error passes (``linear_mse``, ``evaluate``) by patch batch: 4 patches at a time (what the
report used before) against the default sized by bytes (``metrics.PASS_BYTES``), side by side,
medians of ``--repeats`` runs, on a synthetic material encoded once.

    python bench/passes.py --size 40 --sampling ubo2014
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from sparsebtf import metrics  # noqa: E402
from sparsebtf.decode import open_decoder  # noqa: E402
from sparsebtf.directions import builtin  # noqa: E402
from sparsebtf.formats import write  # noqa: E402
from sparsebtf.pipeline import run  # noqa: E402
from sparsebtf.spec import Job  # noqa: E402
from sparsebtf.store import BTFStore  # noqa: E402
from sparsebtf.synth import SynthSource  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--size", type=int, default=40)
    ap.add_argument("--sampling", default="ubo2014")
    ap.add_argument("--repeats", type=int, default=3)
    a = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        d = Path(tmp)
        src = write(SynthSource("leather", a.size, builtin(a.sampling), seed=1), d / "m.btf")
        job = {"inputs": [str(src)], "output": str(d / "m.sbtf"), "tau": [200, 20, 20], "dictionaries": 2}
        job |= {"samples": 2, "max_outer": 1, "max_inner": 1, "normalise": "off", "domain": "linear"}
        run(Job.from_json(job | {"backend": "numpy"}), checkpoint=d / "ck")
        st, dec = BTFStore(d / "ck" / "store"), open_decoder(d / "m.sbtf")
        auto = max(1, metrics.PASS_BYTES // (st.patch_values * 12))
        print(f"{a.size} x {a.size} texels, {a.sampling}: a patch is {st.patch_values * 12 / 2**20:.0f} MiB")
        print(f"{'pass':<12}{'batch 4 s':>10}{f'batch {auto} s':>12}{'ratio':>7}")
        for name, fn in (
            ("linear_mse", lambda b: metrics.linear_mse(dec, st, b)),
            ("evaluate", lambda b: metrics.evaluate(dec, st, b, pca=False)),
        ):
            times: dict[int | None, list[float]] = {4: [], None: []}
            for _ in range(a.repeats):  # interleaved: both see the same machine
                for b in (4, None):
                    t = time.perf_counter()
                    fn(b)
                    times[b].append(time.perf_counter() - t)
            m4, ma = statistics.median(times[4]), statistics.median(times[None])
            print(f"{name:<12}{m4:>10.2f}{ma:>12.2f}{m4 / ma:>7.2f}")
        st.close()


if __name__ == "__main__":
    main()
