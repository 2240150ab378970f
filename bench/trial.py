"""What the auto-settings trial costs and chooses: per material, ``choose_settings`` on a fresh
store (UBO2014 sampling), printing the trial's wall time, its choice and every candidate's MSE
and PU2-PSNR on the sampled patches.

    python bench/trial.py [--size 40] [--materials fabric,leather] [--backend numpy]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from sparsebtf.backends import get_backend
from sparsebtf.directions import builtin
from sparsebtf.pipeline import choose_settings
from sparsebtf.spec import Job
from sparsebtf.store import ingest
from sparsebtf.synth import SynthSource


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--size", type=int, default=40)
    ap.add_argument("--materials", default="fabric,leather")
    ap.add_argument("--backend", default="numpy")
    a = ap.parse_args()
    ds = builtin("ubo2014")
    print(f"{'material':<10}{'trial s':>9}  chosen          candidates (domain/normalise: MSE, PU2-PSNR)")
    with tempfile.TemporaryDirectory() as tmp_name:
        tmp = Path(tmp_name)
        for m in a.materials.split(","):
            st = ingest(SynthSource(m, a.size, ds, ds, seed=1), tmp / m, 10)
            job = Job.from_json({"inputs": [str(st.path)], "output": "-", "backend": a.backend})
            t0 = time.perf_counter()
            _, info = choose_settings(job, [st], get_backend(a.backend), tmp / f"ws-{m}")
            took = time.perf_counter() - t0
            chosen = f"{info['chosen']['domain']}/{info['chosen']['normalise']}"
            rows = ", ".join(
                f"{r['domain']}/{r['normalise']}: {r['mse']:.3g}, {r['pu2_psnr']:.2f}" for r in info["trial"]
            )
            print(f"{m:<10}{took:>9.0f}  {chosen:<15} {rows}", flush=True)
            st.close()


if __name__ == "__main__":
    main()
