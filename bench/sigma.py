"""SparseBTF against the PCA baseline at equal storage on the synthetic materials (sigma = e / e_PCA).

Per material: synthesise (UBO2014 sampling), encode at each SparseBTF(n) of ``--presets`` (with
per-angular-image normalisation unless ``--normalise off``), and report sigma twice: with the
ensemble's bytes charged to this material (the seed's storage formula), and without them (the fair figure when one ensemble serves many
materials, as the released one does). The ensemble is ``--ensemble released`` (trained on 18 real
UBO2014 materials, from ../shared/reference-data) or ``trained``: Algorithm 1 (K = 8, 4 outer
iterations) on 16 patches of another texture of the same material (seed 101, 40 x 40 texels),
at the preset's tau, so the material encoded was never seen in training.

    python bench/sigma.py [--size 30] [--seeds 1,2] [--materials fabric,leather,metal,uniform]
                          [--presets 32,256] [--ensemble released|trained|FILE] [--init random|hosvd]
                          [--normalise on|off] [--allocate patch,global] [--codec sparsebtf,pca,auto]
                          [--domain linear,log] [--budget-bytes N]

``pu2-psnr`` pools the PU2 error of all angular images (dominated by the worst, grazing ones);
``pu2 med`` is the median image's PU2-PSNR, the statistic of the seed's Figure 3.
``--domain linear,log`` adds log-domain rows (ensembles trained in the same domain).
``--pictures DIR`` writes DIR/<material>-<size>.png per material and seed: the original and every
row's decoding at the frontal and the most grazing direction (as ``bench/pictures.py``).
``--codec`` runs the codecs side by side: ``pca`` (the per-RGB-channel truncated SVD written as
DFMF .btf, at the preset's storage; no ensemble, no normalisation) and ``auto`` (both, the lower
measured error kept) beside ``sparsebtf``; the alloc column then names the codec for those rows.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

from common import image_grid, view_pair

from sparsebtf.decode import Decoder, open_decoder
from sparsebtf.defaults import PRESETS
from sparsebtf.directions import builtin
from sparsebtf.ensemble import import_reference_bin, save_ensembles
from sparsebtf.metrics import evaluate
from sparsebtf.pipeline import run
from sparsebtf.spec import Job
from sparsebtf.store import BTFStore, ingest
from sparsebtf.synth import SynthSource

REFERENCE = Path(__file__).resolve().parents[2] / "shared" / "reference-data"


def ensemble_file(
    tmp: Path, other: Path | None, n: int, init: str, normalise: bool, domain: str, base: int | str = 0
) -> Path:
    """The released ensemble as a file (``other`` is None), or one trained by the pipeline on the
    store ``other`` at SparseBTF(n)'s tau, on patches in the domain and normalised as the encoded
    material will be, less ``base`` components of its own shared base (recorded in the file, so
    the encode takes as many of the encoded material's own; ``auto``: as many as the train job's
    trial chooses)."""
    if other is None:
        out = tmp / "released.sbens"
        if not out.exists():
            save_ensembles(out, {c: import_reference_bin(REFERENCE / f"DictEnsOrth4D{c}.bin") for c in "YUV"})
        return out
    job = Job.from_json(
        {
            "kind": "train",
            "inputs": [str(other)],
            "output": str(tmp / f"{other.name}-{n}-{domain}-{base}.sbens"),
            "dictionaries": 8,
            "samples": 16,
            "max_outer": 4,
            "max_inner": 2,
            "init": init,
            "normalise": normalise,
            "domain": domain,
            "train_sparsity": list(PRESETS[n]),
            "base": base,
        }
    )
    return run(job).output


def base_components(report: dict) -> int:
    """How many shared-base components the archive holds (its report's ``base``)."""
    base = report.get("base") or {}
    return sum(base.get("components", {}).values()) if base.get("applied") else 0


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--size", type=int, default=30)
    ap.add_argument("--seeds", default="1,2")
    ap.add_argument("--materials", default="fabric,leather,metal,uniform")
    ap.add_argument("--presets", default="32", help="SparseBTF(n) presets, comma-separated")
    ap.add_argument(
        "--ensemble",
        default="released",
        help="released, trained (on another texture of each material), or a .sbens file (bench/train_many.py)",
    )
    ap.add_argument("--init", choices=("random", "hosvd"), default="random", help="training start (--ensemble trained)")
    ap.add_argument("--normalise", choices=("on", "off"), default="on", help="per-angular-image mean/std normalisation")
    ap.add_argument("--allocate", default="patch", help="allocations side by side: patch, global, or patch,global")
    ap.add_argument("--codec", default="sparsebtf", help="codecs side by side: sparsebtf, pca, auto")
    ap.add_argument("--domain", default="linear", help="encoding domains side by side: linear, log")
    ap.add_argument(
        "--train-base",
        default="0",
        help="--ensemble trained: train less a shared base of N components, side by side (e.g. 0,3,auto); "
        "the encode then takes N of its material's own (0: whole patches, the encode's trial may still add one; "
        "auto: the train job's trial picks N, its default)",
    )
    ap.add_argument(
        "--budget-bytes", type=int, default=None, help="SparseBTF rows at this payload instead of the preset's storage"
    )
    ap.add_argument(
        "--deblock",
        choices=("on", "off", "both"),
        default="on",
        help="the fitted border filter; both: each SparseBTF archive measured with it and without it (same archive)",
    )
    ap.add_argument("--pictures", default=None, help="a folder for one original-against-decoded PNG per material")
    a = ap.parse_args()
    normalise = a.normalise == "on"
    ds = builtin("ubo2014")
    given = Path(a.ensemble) if a.ensemble not in ("released", "trained") else None
    if given is not None and not given.is_file():
        raise SystemExit(f"--ensemble {a.ensemble}: not released, trained or an ensemble file")
    released = a.ensemble == "released"
    presets = [int(n) for n in a.presets.split(",")]
    runs = [
        (codec, alloc, dom, tb)
        for codec in a.codec.split(",")
        for alloc in (a.allocate.split(",") if codec != "pca" else ["-"])
        for dom in (a.domain.split(",") if codec != "pca" else ["linear"])
        for tb in (
            [v if v == "auto" else int(v) for v in a.train_base.split(",")]
            if codec != "pca" and a.ensemble == "trained"
            else [0]
        )
    ]
    if released and not (REFERENCE / "DictEnsOrth4DY.bin").exists():
        raise SystemExit(f"--ensemble released needs {REFERENCE}; use --ensemble trained")
    where = (
        "released (18 real materials)"
        if released
        else f"the file {given}"
        if given is not None
        else f"trained on another texture of each material, {a.init} start"
    )
    print(
        f"{a.size} x {a.size} texels, UBO2014 151 x 151, {'normalised' if normalise else 'not normalised'}, ensemble: {where}"
    )
    print(
        f"{'material':<10}{'seed':>5}{'preset':>7}{'alloc':>20}{'mse':>12}{'psnr':>7}{'pu2-psnr':>9}{'pu2 med':>8}{'pca mse':>12}{'sigma':>9}"
        f"{'pca mse*':>12}{'sigma*':>9}{'bytes':>10}{'base':>6}{'s':>7}"
    )
    rows = []
    with tempfile.TemporaryDirectory() as tmp_name:
        tmp = Path(tmp_name)
        for m in a.materials.split(","):
            other = None
            if not released and given is None:
                other = tmp / f"{m}-train"
                ingest(SynthSource(m, 40, ds, ds, seed=101), other, 10).close()
            for seed in (int(s) for s in a.seeds.split(",")):
                store = tmp / f"{m}{seed}"
                ingest(SynthSource(m, a.size, ds, ds, seed=seed), store, 10).close()
                shown = {name: [] for name in view_pair(ds)}
                for n in presets:
                    for codec, alloc, dom, tb in runs:
                        method = {}
                        if codec != "pca":
                            ens = str(given or ensemble_file(tmp, other, n, a.init, normalise, dom, tb))
                            method = {"normalise": normalise, "ensemble": ens, "allocate": alloc, "domain": dom}
                            method["deblock"] = "off" if a.deblock == "off" else "on"
                            if a.budget_bytes is not None:
                                method["budget_bytes"] = a.budget_bytes
                        t0 = time.perf_counter()
                        job = Job.from_json(
                            {
                                "inputs": [str(store)],
                                "output": str(tmp / f"{m}{seed}-{n}.out"),
                                "report": str(tmp / f"{m}{seed}-{n}.json"),
                                "preset": n,
                                "pca": "on",
                                "codec": codec,
                                **method,
                            }
                        )
                        r = run(job).report
                        alloc = alloc if codec == "sparsebtf" else f"{codec}:{r['codec']['codec']}"
                        alloc += f"/{dom}" if dom != "linear" else ""
                        alloc += f"/train-base {tb}" if tb else ""
                        rows.append((m, n, alloc, r["sigma_pca"], r["sigma_pca_shared_dictionaries"]))
                        if a.pictures:
                            dec = open_decoder(job.output)
                            for name, (li, vi) in view_pair(ds).items():
                                label = f"{alloc} ({n}), PSNR {r['psnr']:.1f}"
                                shown[name].append((label, dec.angular_image(li, vi)))
                            dec.close()
                        seconds = time.perf_counter() - t0
                        shown_rows = [(alloc, r)]
                        if a.deblock == "both" and codec != "pca":  # the same archive, decoded without the filter
                            with BTFStore(store) as st:
                                raw = evaluate(Decoder(job.output, deblock=False), st, pca=False)
                            for key in ("pca", "pca_shared_dictionaries", "storage", "base"):
                                raw[key] = r[key]
                            raw["sigma_pca"] = raw["mse"] / r["pca"]["mse"]
                            raw["sigma_pca_shared_dictionaries"] = raw["mse"] / r["pca_shared_dictionaries"]["mse"]
                            shown_rows.insert(0, (alloc + "/nofilter", raw))
                            rows.insert(
                                -1, (m, n, alloc + "/nofilter", raw["sigma_pca"], raw["sigma_pca_shared_dictionaries"])
                            )
                        for label, r in shown_rows:
                            print(
                                f"{m:<10}{seed:>5}{n:>7}{label:>20}{r['mse']:>12.3e}{r['psnr']:>7.2f}{r['pu2_psnr']:>9.2f}"
                                f"{r['per_image']['pu2_psnr']['median']:>8.2f}{r['pca']['mse']:>12.3e}{r['sigma_pca']:>9.2f}{r['pca_shared_dictionaries']['mse']:>12.3e}"
                                f"{r['sigma_pca_shared_dictionaries']:>9.2f}{r['storage']['total_bytes']:>10}"
                                f"{base_components(r):>6}{seconds:>7.0f}",
                                flush=True,
                            )
                if a.pictures:
                    with BTFStore(store) as st:
                        for name, (li, vi) in view_pair(ds).items():
                            shown[name].insert(0, ("original", st.angular_image(li, vi)))
                    out = Path(a.pictures) / f"{m}-{a.size}.png"
                    image_grid(out, shown, f"{m}, {a.size} x {a.size} texels, seed {seed}: original and decoded")
                    print(f"wrote {out}", flush=True)
    print("* without the ensemble's bytes (shared by many materials)")
    for m, n, alloc in dict.fromkeys(r[:3] for r in rows):
        s = [r for r in rows if r[:3] == (m, n, alloc)]
        print(
            f"median {m:<10} SparseBTF({n:<3}) {alloc:<13} sigma {statistics.median(r[3] for r in s):.2f}, "
            f"without dictionaries {statistics.median(r[4] for r in s):.2f}"
        )


if __name__ == "__main__":
    main()
