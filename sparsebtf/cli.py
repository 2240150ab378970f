"""The ``sparsebtf`` command line. Errors print one line and exit non-zero (``--debug``: traceback)."""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import re
import shutil
import sys
import tempfile
from collections.abc import Iterator
from importlib.metadata import entry_points
from pathlib import Path

import numpy as np

from . import defaults, directions, spec
from .errors import ParameterError, SparseBTFError
from .synth import MATERIALS


# -- helpers --------------------------------------------------------------------------------------
class Bar:
    """A tqdm progress bar on stderr, silent with --json or when stderr is not a terminal in CI.

    >>> bar = Bar("encode patches", enabled=False)
    >>> bar(3, 10); bar.close()
    """

    def __init__(self, desc: str, enabled: bool):
        self.desc, self.enabled, self._bar = desc, enabled and sys.stderr.isatty(), None

    def __call__(self, done: int, total: int) -> None:
        if not self.enabled:
            return
        if self._bar is None:
            from tqdm import tqdm

            self._bar = tqdm(
                total=total,
                desc=self.desc,
                unit="patch" if "patch" in self.desc else "it",
                file=sys.stderr,
                leave=False,
            )
        self._bar.n = done
        self._bar.refresh()

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()


def parse_sampling(spec: str) -> directions.DirectionSet:
    """``ubo2014``, ``ubo2003``, ``rings:T1/T2/..:N1/N2/..`` or a JSON file with theta_deg/phi_deg.

    >>> len(parse_sampling("ubo2003")), len(parse_sampling("rings:0/40:1/5"))
    (81, 6)
    """
    if spec.startswith("rings:"):
        try:
            _, th, ns = spec.split(":")
            thetas, counts = [float(t) for t in th.split("/")], [int(n) for n in ns.split("/")]
        except ValueError as err:
            raise ParameterError(f"bad --sampling {spec!r}: expected rings:THETA/THETA/..:COUNT/COUNT/..") from err
        return directions.ring_set("rings", thetas, counts)
    if spec.endswith(".json"):
        return directions.DirectionSet.read_json(spec)
    return directions.builtin(spec)


@contextlib.contextmanager
def opened_store(path: str, patch: int, show: bool) -> Iterator:
    """A working store of ``path`` for commands that read a BTF whole (``report``): the store
    itself, or a temporary ingest removed afterwards.

    >>> with opened_store(str(write(tiny, tmp / "m.npy")), 3, show=False) as st:
    ...     st.n_patches
    4
    """
    from .pipeline import working_store

    with tempfile.TemporaryDirectory(prefix="sbtf-store-") as tmp:
        bar = Bar("ingest patches", show)
        st = working_store(path, patch, Path(tmp) / "store", bar)
        bar.close()
        try:
            yield st
        finally:
            st.close()


class StageBars:
    """A pipeline ``progress`` callback: one bar per stage (see :class:`Bar`; silent off a terminal).

    >>> from sparsebtf.pipeline import Step
    >>> bars = StageBars(enabled=False)
    >>> bars(Step("encode", 2, 4, 0.5, None, {}))
    >>> bars.stage
    'encode'
    """

    def __init__(self, enabled: bool):
        self.enabled, self.bar, self.stage = enabled, None, ""

    def __call__(self, step) -> None:
        if step.stage != self.stage:
            self.close()
            self.stage, self.bar = (
                step.stage,
                Bar(step.stage + (" patches" if step.stage in ("ingest", "encode") else ""), self.enabled),
            )
        self.bar(int(step.done), int(step.total))

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


#: The file that marks a folder as a ``--checkpoint`` of this tool (so no other folder is ever
#: removed); it holds the job that made it, and only that job may resume from it.
CHECKPOINT_MARK = "sparsebtf-checkpoint"


def run_job(job, show: bool, checkpoint: str | None = None):
    """Run a pipeline job with progress bars on a terminal. With ``checkpoint`` (a folder, empty
    or an earlier run's) the run resumes from what a killed run left there; it is removed once
    the run succeeds.

    >>> from sparsebtf.spec import Job
    >>> job = Job.from_json({"kind": "train", "inputs": [str(write(tiny, tmp / "m.npy"))], "output": str(tmp / "e.sbens"),
    ...                      "patch": 3, "dictionaries": 2, "samples": 2, "max_outer": 1, "train_sparsity": [8]})
    >>> run_job(job, show=False).output.name
    'e.sbens'
    """
    from .pipeline import run

    if checkpoint is not None:
        ck, this = Path(checkpoint), job.to_json()
        mark = ck / CHECKPOINT_MARK
        if ck.exists() and any(ck.iterdir()) and not mark.exists():
            raise ParameterError(
                f"checkpoint = {checkpoint}: a folder that is not empty and not a sparsebtf checkpoint"
            )
        if mark.exists():  # its state is only valid for the job that made it
            before = json.loads(mark.read_text())
            diff = sorted(k for k in (set(before) | set(this)) - {"scheduler"} if before.get(k) != this.get(k))
            if diff:
                raise ParameterError(
                    f"checkpoint = {checkpoint}: made by a different command ({diff[0]} = {before.get(diff[0])!r}, "
                    f"now {this.get(diff[0])!r}); rerun that command, or remove the folder"
                )
        ck.mkdir(parents=True, exist_ok=True)
        mark.write_text(json.dumps(this))
    bars = StageBars(show)
    try:
        res = run(job, progress=bars, checkpoint=checkpoint)
    finally:
        bars.close()
    if checkpoint is not None:
        shutil.rmtree(checkpoint, ignore_errors=True)
    return res


def emit(obj: dict, as_json: bool, text: str | None = None) -> None:
    """Print a command's result: JSON with ``--json`` (or when there is no text), else the text.

    >>> emit({"out": "m.sbtf"}, as_json=False, text="wrote m.sbtf")
    wrote m.sbtf
    """
    print(json.dumps(obj, indent=2) if as_json or text is None else text)


# -- commands -------------------------------------------------------------------------------------
def cmd_synth(a: argparse.Namespace) -> None:
    from .formats import write
    from .synth import SynthSource

    light = parse_sampling(a.sampling)
    view = parse_sampling(a.view_sampling) if a.view_sampling else light
    src = SynthSource(a.material, a.size, light, view, seed=a.seed)
    bar = Bar("synth", not a.json)
    out = write(src, a.out, progress=bar)
    bar.close()
    m = src.meta
    emit(
        {"out": str(out), "height": m.height, "width": m.width, "lights": m.n_light, "views": m.n_view},
        a.json,
        f"wrote {out}: {m.width} x {m.height} texels, {m.n_light} lights x {m.n_view} views ({a.material}, seed {a.seed})",
    )


def cmd_convert(a: argparse.Namespace) -> None:
    from .formats import open_source, write

    spec.check_outputs([a.input], [(f"output {a.output}", a.output)])
    src = open_source(a.input)
    bar = Bar("convert", not a.json)
    out = write(src, a.output, progress=bar)
    bar.close()
    emit({"out": str(out)}, a.json, f"wrote {out}")


def cmd_train(a: argparse.Namespace) -> None:
    from .spec import from_arguments

    job = from_arguments(a, "train", inputs=a.inputs, output=a.output)
    if a.report:
        spec.check_outputs(a.inputs, spec.report_files(a.report))
    res = run_job(job, not a.json, a.checkpoint)
    info = {c: {k: v for k, v in d.items() if k != "trace"} for c, d in (res.training or {}).items()}
    if a.report:
        from .ensemble import load_ensembles
        from .report import training_report, write_training_report

        dicts = {c: {"k": e.k, "dims": list(e.dims)} for c, e in load_ensembles(res.output).items()}
        write_training_report(training_report(res.training or {}, res.timings, dicts, res.settings), a.report)
    emit(
        {"out": str(res.output), "channels": info, "timings": res.timings, "executor": res.executor},
        a.json,
        f"wrote {res.output}: K={job.dictionaries} per channel; "
        + "; ".join(f"{c}: {_trained(v)}" for c, v in info.items())
        + (_why(res.settings) if res.settings else "")
        + _ran_on(res.executor),
    )


def _ran_on(ex: dict | None) -> str:
    """Where a run's batches ran, in words (nothing for this process).

    >>> _ran_on({"scheduler": "local:2", "workers": 2, "tasks": 12, "shared": True})
    '; on Dask local:2 (2 workers, 12 tasks, the store read by the workers from a shared filesystem)'
    """
    if ex is None:
        return ""
    how = {True: "read by the workers from a shared filesystem", False: "sent to the workers with each task"}
    where = f", the store {how[ex['shared']]}" if ex["shared"] is not None else ""
    workers = f"{ex['workers']} worker{'s' if ex['workers'] != 1 else ''}"
    return f"; on Dask {ex['scheduler']} ({workers}, {ex['tasks']} tasks{where})"


def _trained(v: dict) -> str:
    """One channel's training in words.

    >>> _trained({"iterations": 0, "objective": None, "stopped": "time_budget"})
    'no update finished within the time budget (the start kept)'
    """
    if v["objective"] is None:
        return "no update finished within the time budget (the start kept)"
    return f"{v['iterations']} iterations, objective {v['objective']:.3g} (stopped: {v['stopped']})"


def cmd_compress(a: argparse.Namespace) -> None:
    from .decode import open_decoder, output_suffix
    from .spec import from_arguments

    job = from_arguments(a, "compress", inputs=[a.input], output=a.output, report=a.report, workdir=a.workdir)
    res = run_job(job, not a.json, a.checkpoint)
    suffix = output_suffix(res.output)
    if res.output.suffix in (".sbtf", ".btf") and res.output.suffix != suffix:  # codec auto picked the other
        res.output = res.output.rename(res.output.with_suffix(suffix))
    s = open_decoder(res.output).storage()
    backend = res.encode.backend if res.encode is not None else "numpy"
    codec = "pca" if res.pca is not None else "sparsebtf"
    obj = {
        "out": str(res.output),
        "codec": codec,
        "storage": s,
        "timings": res.timings,
        "backend": backend,
        "fallbacks": res.fallbacks,
        "executor": res.executor,
    }
    text = f"wrote {res.output}: {s['total_bytes']} bytes ({codec} codec, {backend} backend)" + _ran_on(res.executor)
    if res.codecs is not None:
        obj["codecs"] = res.codecs
        text += "; " + ", ".join(
            f"{c} MSE {res.codecs[c]['mse']:.4g}" for c in ("sparsebtf", "pca") if "mse" in res.codecs[c]
        )
    if res.report is not None:
        obj["report"] = {k: res.report[k] for k in ("mse", "psnr", "pu2_psnr") if k in res.report}
        text += f"; MSE {res.report['mse']:.4g}, {_pu2(res.report)} (report {a.report})"
    emit(obj, a.json, text)


def cmd_decompress(a: argparse.Namespace) -> None:
    from .archive import CHANNELS
    from .backends import get_backend
    from .color import RGB_TO_YUV
    from .decode import open_decoder, parse_crop
    from .formats import write
    from .formats.images import write_exr, write_gray_png, write_png

    dec = open_decoder(a.archive, get_backend(a.backend), clamp=not a.channel)  # a YUV channel is signed
    crop = parse_crop(a.crop)
    directions.check_interp(a.interp)  # refused even where a sampled image needs no interpolation
    single = a.light is not None or a.theta_l is not None
    if single:
        if a.light is not None:
            if a.view is None:
                raise ParameterError("--light needs --view")
            img = dec.angular_image(a.light, a.view, crop)
        else:
            if None in (a.phi_l, a.theta_v, a.phi_v):
                raise ParameterError("directions need all of --theta-l --phi-l --theta-v --phi-v")
            img = dec.interpolated_image(a.theta_l, a.phi_l, a.theta_v, a.phi_v, a.interp, crop)
        if a.channel:
            img = np.tensordot(img, RGB_TO_YUV[CHANNELS.index(a.channel)], axes=([2], [0]))
        out = Path(a.output)
        if out.suffix.lower() == ".exr":
            write_exr(out, img if img.ndim == 3 else np.repeat(img[..., None], 3, axis=2), half=a.half)
        elif out.suffix.lower() == ".png":
            write_png(out, img) if img.ndim == 3 else write_gray_png(out, img)
        elif out.suffix.lower() == ".npy":
            np.save(out, img)
        else:
            raise ParameterError(f"{out}: a single angular image is written as .exr, .png or .npy")
        emit({"out": str(out), "shape": list(img.shape)}, a.json, f"wrote {out}: {img.shape[1]} x {img.shape[0]}")
        return
    if crop is not None or a.channel:
        raise ParameterError(
            f"{'--crop' if crop is not None else '--channel'} applies to one angular image (--light/--view or directions)"
        )
    bar = Bar("decode", not a.json)
    out = write(dec, a.output, progress=bar)
    bar.close()
    emit({"out": str(out)}, a.json, f"wrote {out}")


def rainer_equal_storage(payload: int, height: int, width: int) -> dict:
    """Rainer et al. (2020) store n latents per texel plus 38,269 network weights, 16 bits each:
    n * H * W * 2 + 76,538 (the seed's 320000 n + 76538 at 400 x 400). Gives the n with this
    archive's payload (0 when the payload does not even hold the network, as a small subset's may),
    and the seed's preset table for 400 x 400.

    >>> rainer_equal_storage(320000 * 9 + 76538, 400, 400)["latents_at_this_payload"]
    9.0
    """
    from .defaults import PRESETS

    return {
        "latents_at_this_payload": max(0.0, (payload - 76538) / (2 * height * width)),
        "presets_400x400": {
            n: {"rainer": 320000 * n + 76538, "sparsebtf_payload": 8000 * sum(t) + 2212896} for n, t in PRESETS.items()
        },
    }


def cmd_info(a: argparse.Namespace) -> None:
    from .decode import FactorDecoder, open_decoder
    from .ensemble import is_ensemble

    if Path(a.archive).is_file() and is_ensemble(a.archive):
        return _info_ensemble(a)
    dec = open_decoder(a.archive)
    if isinstance(dec, FactorDecoder):
        return _info_factors(a, dec)
    arc = dec.archive
    h = arc.header
    m = arc.meta
    s = arc.storage()
    raw = m.n_samples * 2  # half floats, as UBO2014 ships
    counts = {c: {"mean": float(arc.counts[c].mean()), "max": int(arc.counts[c].max())} for c in ("Y", "U", "V")}
    screen = h["params"].get("screen", 0)
    info = {
        "storage": s,
        "shape": {"height": m.height, "width": m.width, "lights": m.n_light, "views": m.n_view, "patch": arc.patch},
        "params": h["params"],
        "coefficients": counts,
        "raw_half_bytes": raw,
        "compression_ratio": raw / s["total_bytes"],
        "bits_per_sample": 8 * s["total_bytes"] / m.n_samples,
        "encode": h.get("encode", {}),
        "subset": h.get("subset"),
        "domain": h.get("domain", {"name": "linear"}),
        "normalised": bool(h.get("normalised")),
        "settings": h.get("settings"),
        "deblock": h.get("deblock"),
        "base": arc.base.summary() if arc.base is not None else None,
        "rainer_equal_storage": rainer_equal_storage(s["payload_bytes"], m.height, m.width),
    }
    text = (
        f"{a.archive}: {m.width} x {m.height} texels, {m.n_light} x {m.n_view} directions, {arc.patch}x{arc.patch} patches\n"
        f"  total {s['total_bytes']} bytes (payload {s['payload_bytes']}: {s['coefficients']} coefficients in "
        f"{s['sections']['coefficients']}, {_bits_each(s)}, dictionaries {s['sections']['dictionaries']}, "
        f"{_base_words(arc.base)}; steps "
        f"{s['scales_bytes']}, normalisation {s['normalisation_bytes']}, header {s['header_and_padding_bytes']}); "
        f"the seed's layout would take {s['paper_bytes']} for the same\n"
        f"  ratio {info['compression_ratio']:.1f}:1 vs half floats, {info['bits_per_sample']:.3f} bits/sample; "
        f"equal storage to Rainer et al. with {info['rainer_equal_storage']['latents_at_this_payload']:.1f} latents\n"
        f"  domain {info['domain']['name']}, {'normalised' if info['normalised'] else 'not normalised'}"
        + (_why(h["settings"]) if h.get("settings") else "")
        + (
            f"; each patch projected on its {screen} best-ranked dictionar{'y' if screen == 1 else 'ies'} (--screen)"
            if screen
            else ""
        )
        + "\n  "
        + _deblock_line(h.get("deblock"))
    )
    emit(info, a.json, text)


def _base_words(base) -> str:
    """'shared base 1 Y + 0 U + 0 V components in 65604': the shared angular base, as ``info`` prints it."""
    if base is None:
        return "no shared base"
    n = base.summary()["components"]
    return f"shared base {' + '.join(f'{k} {c}' for c, k in n.items())} components in {base.nbytes}"


def _bits_each(s: dict) -> str:
    """'13.9 bits each': the coded bytes a coefficient takes, as ``info`` prints it."""
    return f"{8 * s['sections']['coefficients'] / max(s['coefficients'], 1):.1f} bits each"


def _deblock_line(entry: dict | None) -> str:
    """The border filter, as one line of ``info``."""
    if not entry:
        return "no border filter (off, or it did not lower the error of the sampled blocks)"
    w = np.asarray(entry["weights"])
    return (
        f"border filter: depth {entry['depth']}, weights y {np.round(w[0].mean(axis=0), 3).tolist()} "
        f"x {np.round(w[1].mean(axis=0), 3).tolist()} (mean of the 3 coded channels); it left "
        f"{entry['sample_error_left']:.3f} of the squared error of held-out sampled blocks"
    )


def _why(settings: dict) -> str:
    """The trial behind auto settings, as one line of ``info``."""
    key = settings["objective"]
    rows = ", ".join(
        f"{r['domain']}/{r['normalise']}"
        + (f"/base {r['base']}" if r.get("base") else "")
        + " "
        + ("no room" if r[key] is None else f"{r[key]:.4g}")
        for r in settings["trial"]
    )
    n = settings["patches"]
    return f" (auto: best {key} on {n} sampled patch{'es' if n != 1 else ''} at equal storage: {rows})"


def _info_ensemble(a: argparse.Namespace) -> None:
    """``info`` of an ``.sbens``: its dictionaries and the settings they were trained for, which
    a compress with it takes where its own are auto."""
    from .ensemble import ensemble_settings, load_ensembles

    ens, settings = load_ensembles(a.archive), ensemble_settings(a.archive)
    info = {
        "kind": "ensemble",
        "bytes": Path(a.archive).stat().st_size,
        "channels": {c: {"k": e.k, "dims": list(e.dims)} for c, e in ens.items()},
        "settings": settings,
    }
    if settings is None:
        trained = (
            "no recorded settings (an imported or older file): a compress with it puts its auto settings to its trial"
        )
    else:
        trained = (
            f"trained for domain {settings['domain']}, "
            + ("normalised" if settings["normalise"] == "on" else "not normalised")
            + (
                f", on each input less its own {settings['base']}-component base (a compress with it codes "
                "against the material's own)"
                if settings.get("base")
                else ", on whole patches (a compress with it puts bases to its trial)"
            )
        )
    text = (
        f"{a.archive}: ensemble, {info['bytes']} bytes; "
        + ", ".join(f"{c} {e.k} dictionaries of {' x '.join(map(str, e.dims))}" for c, e in ens.items())
        + f"\n  {trained}"
    )
    emit(info, a.json, text)


def _info_factors(a: argparse.Namespace, dec) -> None:
    """``info`` of a DFMF .btf: the PCA codec's output or a UBO2014 file."""
    m, s = dec.meta, dec.storage()
    chans = [{"components": ch.k, "scalar_bytes": ch.dtype.itemsize} for ch in dec.source._channels]
    info = {
        "codec": "pca (DFMF .btf)",
        "storage": s,
        "shape": {"height": m.height, "width": m.width, "lights": m.n_light, "views": m.n_view},
        "channels": dict(zip("RGB", chans)),
        "colour_model": dec.source.color_model,
        "compression_ratio": m.n_samples * 2 / s["total_bytes"],
        "bits_per_sample": 8 * s["total_bytes"] / m.n_samples,
    }
    text = (
        f"{a.archive}: DFMF .btf, {m.width} x {m.height} texels, {m.n_light} x {m.n_view} directions; components "
        + ", ".join(f"{c} {ch['components']} ({8 * ch['scalar_bytes']}-bit)" for c, ch in zip("RGB", chans))
        + f"\n  total {s['total_bytes']} bytes (factors {s['payload_bytes']}, header {s['header_and_padding_bytes']}); "
        f"ratio {info['compression_ratio']:.1f}:1 vs half floats, {info['bits_per_sample']:.3f} bits/sample"
    )
    emit(info, a.json, text)


def _pu2(report: dict) -> str:
    """PU2-PSNR of all angular images pooled, and of the median image, as the seed's Figure 3 gives it
    (the pooled figure is dominated by the worst images, typically grazing ones).

    >>> _pu2({"pu2_psnr": 23.9, "per_image": {"pu2_psnr": {"median": 34.65}}})
    'PU2-PSNR 23.90 dB (median image 34.65 dB)'
    """
    median = report.get("per_image", {}).get("pu2_psnr", {}).get("median")
    return f"PU2-PSNR {report['pu2_psnr']:.2f} dB" + (f" (median image {median:.2f} dB)" if median is not None else "")


def cmd_report(a: argparse.Namespace) -> None:
    from . import defaults
    from .decode import Decoder, open_decoder
    from .metrics import evaluate

    dec = open_decoder(a.archive)
    patch = dec.archive.patch if isinstance(dec, Decoder) else defaults.PATCH
    with opened_store(a.reference, patch, not a.json) as st:
        res = evaluate(dec, st, pca=not a.no_pca)
    res["storage"] = dec.storage()
    text = f"MSE {res['mse']:.4g}  PSNR {res['psnr']:.2f} dB  {_pu2(res)}" + (
        f"  sigma vs PCA {res['sigma_pca']:.3f}" if "sigma_pca" in res else ""
    )
    emit(res, a.json, text)


def cmd_sweep(a: argparse.Namespace) -> None:
    from .sweep import FIELDS, sweep

    res = sweep(
        a.input,
        a.output,
        a.presets,
        a.backends,
        a.eps,
        a.train_iterations,
        a.samples,
        keep_store=a.keep_store,
        scheduler=a.scheduler,
        screens=a.screens,
        progress=None
        if a.json
        else lambda r: print(
            f"  {r['backend']:>6} preset {r['preset']:>3} screen {r['screen']} after {r['train_iterations']} steps: "
            f"encode {r['encode_s']:.2f} s, MSE {r['mse']:.3g}, sigma {r['sigma_pca']:.3f}",
            file=sys.stderr,
        ),
    )
    table = "\n".join(
        " | ".join(f"{r[f]:.4g}" if isinstance(r[f], float) else str(r[f]) for f in FIELDS) for r in res["rows"]
    )
    emit(res, a.json, " | ".join(FIELDS) + "\n" + table + f"\nwrote {a.output}/sweep.json, sweep.csv, sweep.png")


def cmd_subset(a: argparse.Namespace) -> None:
    from .archive import Archive
    from .subset import load_scene, subset

    spec.check_outputs([a.archive, a.scene], [(f"output {a.output}", a.output)])
    out = subset(a.archive, load_scene(a.scene), a.output)
    full, sub = Archive(a.archive).storage()["total_bytes"], Archive(out).storage()["total_bytes"]
    emit(
        {"out": str(out), "full_bytes": full, "subset_bytes": sub},
        a.json,
        f"wrote {out}: {sub} bytes, {sub / full:.1%} of the full archive ({full} bytes)",
    )


def cmd_import_reference(a: argparse.Namespace) -> None:
    from .ensemble import import_reference_bin, import_reference_mat, save_ensembles
    from .reference import import_encoded

    ens = {}
    for c, p in zip("YUV", a.files):
        ens[c] = import_reference_mat(p) if p.endswith(".mat") else import_reference_bin(p)
    errors = {c: e.orthonormality_error() for c, e in ens.items()}
    if not a.coeffs:
        if a.output.endswith(".sbtf"):
            raise ParameterError("an .sbtf output needs --coeffs (the released Coeffs_*_U.bin / _V.bin) and --mean-std")
        save_ensembles(a.output, ens)
        emit(
            {"out": a.output, "orthonormality_error": errors},
            a.json,
            f"wrote {a.output}: K={ens['Y'].k}, dims {ens['Y'].dims}",
        )
        return
    if not a.output.endswith(".sbtf") or not a.mean_std:
        raise ParameterError("with --coeffs, give --mean-std and an -o ending in .sbtf")
    coeffs = {}
    for item in a.coeffs:
        c, sep, path = item.partition("=")
        if not sep:
            path = item
            m = re.search(r"_([YUV])\.bin$", item)
            if not m:
                raise ParameterError(f"{item}: cannot tell the channel; name it C=PATH (C one of Y, U, V)")
            c = m.group(1)
        if c in coeffs:
            raise ParameterError(f"channel {c} given twice ({coeffs[c]} and {path})")
        coeffs[c] = path
    out = import_encoded(coeffs, a.mean_std, ens, a.output)
    absent = [c for c in "YUV" if c not in coeffs]
    emit(
        {"out": str(out), "channels": sorted(coeffs), "absent_channels": absent, "orthonormality_error": errors},
        a.json,
        f"wrote {out}: channels {', '.join(sorted(coeffs))}"
        + (f" ({', '.join(absent)} absent: decode to the per-image mean)" if absent else ""),
    )


# -- parser ---------------------------------------------------------------------------------------
def build_parser() -> argparse.ArgumentParser:
    """The ``sparsebtf`` parser: the library's commands, then those other packages register
    (``sparsebtf.commands`` entry points, e.g. the service's ``serve``).

    >>> build_parser().parse_args(["info", "m.sbtf"]).archive
    'm.sbtf'
    """
    p = argparse.ArgumentParser(
        prog="sparsebtf", description="SparseBTF compression of bidirectional texture functions"
    )
    p.add_argument("--debug", action="store_true", help="show tracebacks")
    sub = p.add_subparsers(dest="command", required=True)

    def add(name: str, fn, help: str) -> argparse.ArgumentParser:
        sp = sub.add_parser(name, help=help, description=help)
        sp.add_argument("--json", action="store_true", help="machine-readable output")
        sp.set_defaults(fn=fn)
        return sp

    s = add("synth", cmd_synth, "write a synthetic material")
    s.add_argument("out")
    s.add_argument("--material", default="leather", help=", ".join(MATERIALS))
    s.add_argument("--size", type=int, default=40)
    s.add_argument("--sampling", default="ubo2014", help="ubo2014, ubo2003, rings:T/T:N/N or a JSON file")
    s.add_argument("--view-sampling", default=None)
    s.add_argument("--seed", type=int, default=0)

    s = add("convert", cmd_convert, "convert between BTF formats (.btf, .npy, directory/.zip/.tar of images)")
    s.add_argument("input")
    s.add_argument("output")

    s = add("train", cmd_train, "learn a dictionary ensemble (Algorithm 1)")
    s.add_argument("inputs", nargs="+")
    s.add_argument("-o", "--output", required=True)
    s.add_argument(
        "--report", default=None, help="also write the training report (JSON: traces per channel; a PNG beside it)"
    )
    s.add_argument(
        "--checkpoint",
        default=None,
        help="a folder that keeps the run's state (working store, training, batches): a killed run "
        "resumes when the same command is run again; removed when it succeeds",
    )
    spec.add_arguments(s, "train")

    s = add(
        "compress",
        cmd_compress,
        "compress a BTF into a .sbtf archive (Algorithm 2); without --ensemble it trains first",
    )
    s.add_argument("input")
    s.add_argument("-o", "--output", required=True)
    s.add_argument("--report", default=None, help="also write the error report (JSON, and a PNG beside it) here")
    s.add_argument("--workdir", default=None, help="where the temporary working store goes")
    s.add_argument(
        "--checkpoint",
        default=None,
        help="a folder that keeps the run's state (working store, training, batches): a killed run "
        "resumes when the same command is run again; removed when it succeeds",
    )
    spec.add_arguments(s, "compress")

    s = add("decompress", cmd_decompress, "decode a whole BTF or one angular image")
    s.add_argument("archive")
    s.add_argument("-o", "--output", required=True)
    s.add_argument("--light", type=int)
    s.add_argument("--view", type=int)
    for n in ("theta-l", "phi-l", "theta-v", "phi-v"):
        s.add_argument(f"--{n}", type=float)
    s.add_argument("--interp", default="gaussian", help=f"interpolation: {', '.join(directions.INTERPOLATIONS)}")
    s.add_argument("--crop", default=None, help="x,y,w,h")
    s.add_argument("--half", action="store_true", help="half-float EXR")
    s.add_argument("--backend", default=None, help="numpy or opencl (default: SPARSEBTF_BACKEND, else best)")
    s.add_argument(
        "--channel",
        choices=("Y", "U", "V"),
        help="one YUV channel of the angular image (e.g. the chroma of an imported reference material)",
    )

    s = add("info", cmd_info, "storage breakdown of an archive, or an ensemble's dictionaries and settings")
    s.add_argument("archive")

    s = add("report", cmd_report, "reconstruction error against a reference BTF")
    s.add_argument("archive")
    s.add_argument("--reference", required=True)
    s.add_argument("--no-pca", action="store_true")

    s = add("sweep", cmd_sweep, "error against run time and storage over presets and backends")
    s.add_argument("input")
    s.add_argument("-o", "--output", required=True)
    s.add_argument("--presets", default="16,32,64,128,256")
    s.add_argument("--backends", default="numpy,opencl")
    s.add_argument("--eps", default=str(defaults.EPS))
    s.add_argument(
        "--train-iterations", default="1,3", help="training lengths (annealing steps) to compare, e.g. 1,2,4"
    )
    s.add_argument("--samples", default="8", help="training patches")
    s.add_argument("--screens", default="0", help="screening levels to compare (--screen of compress), e.g. 0,2,1")
    s.add_argument("--keep-store", action="store_true", help="keep the working store under OUTPUT/store")
    s.add_argument("--scheduler", default=None, help=spec.OPTIONS["scheduler"].help)

    s = add("subset", cmd_subset, "write an archive holding only what a scene needs (texel rectangle, directions)")
    s.add_argument("archive")
    s.add_argument("--scene", required=True, help="scene JSON: rect, interp, lights/light_indices, views/view_indices")
    s.add_argument("-o", "--output", required=True)

    s = add(
        "import-reference",
        cmd_import_reference,
        "import the original SparseBTF dictionaries (Y U V files), and optionally its encoded materials",
    )
    s.add_argument("files", nargs=3, metavar="FILE", help="DictEnsOrth4D{Y,U,V}.mat or .bin")
    s.add_argument(
        "--coeffs", nargs="+", metavar="FILE", help="Coeffs_*_{Y,U,V}.bin (or C=FILE): write a decodable .sbtf"
    )
    s.add_argument("--mean-std", help="the material's *_mean_std.bin (with --coeffs)")
    s.add_argument("-o", "--output", required=True, help="ensemble file, or OUT.sbtf with --coeffs")
    for ep in entry_points(group="sparsebtf.commands"):  # commands of other packages (the service's serve)
        ep.load()(add)
    return p


def main(argv: list[str] | None = None) -> int:
    """Run one command; exit status 0, or 2 for bad input (one line on stderr), 1 for other I/O
    errors, 3 for a bug (``--debug`` shows the traceback), 141 (a shell's SIGPIPE status) when
    the reader of the output has gone.

    >>> main(["info", str(tmp / "missing.sbtf")])
    2
    """
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        args.fn(args)
    except SparseBTFError as err:
        if args.debug:
            raise
        print(f"sparsebtf: error: {err}", file=sys.stderr)
        return 2
    except BrokenPipeError:  # the reader went away (``| head``): stop quietly, as a shell tool would
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())  # the exit's own flush has nowhere to fail
        return 141
    except FileNotFoundError as err:  # a missing input is bad input, as in every command
        if args.debug:
            raise
        print(f"sparsebtf: error: {err.filename}: no such file or directory", file=sys.stderr)
        return 2
    except (OSError, MemoryError) as err:
        if args.debug:
            raise
        print(f"sparsebtf: error: {err}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("sparsebtf: interrupted", file=sys.stderr)
        return 130
    except Exception as err:  # a bug, not bad input: still one line, the traceback behind --debug
        if args.debug:
            raise
        print(
            f"sparsebtf: internal error: {type(err).__name__}: {err} (rerun with --debug for the traceback; please report it)",
            file=sys.stderr,
        )
        return 3
    return 0


if __name__ == "__main__":
    sys.exit(main())
