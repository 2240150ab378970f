"""The command line as a user runs it: real processes, one-line errors, non-zero exits."""

import json
import re
import subprocess
import sys
import zipfile

import numpy as np
import pytest

from sparsebtf.archive import Archive


def run(*args, cwd, ok=True):
    p = subprocess.run(
        [sys.executable, "-m", "sparsebtf.cli", *args], cwd=cwd, capture_output=True, text=True, timeout=300
    )
    if ok:
        assert p.returncode == 0, p.stderr
    return p


TRAIN = ("train", "m.btf", "--patch", "4", "-K", "2", "--samples", "6", "--train-sparsity", "40")  # a tiny training


@pytest.fixture(scope="module")
def workdir(tmp_path_factory):
    d = tmp_path_factory.mktemp("cli")
    run("synth", "m.npy", "--material", "leather", "--size", "9", "--sampling", "rings:0/40:1/5", "--seed", "1", cwd=d)
    run("convert", "m.npy", "m.btf", cwd=d)
    run(*TRAIN, "-o", "e.sbens", "--max-outer", "3", cwd=d)
    run(
        "compress",
        "m.btf",
        "-o",
        "m.sbtf",
        "--tau",
        "120,30,30",
        "--patch",
        "4",
        "--ensemble",
        "e.sbens",
        "--backend",
        "numpy",
        cwd=d,
    )
    return d


def test_info_and_report_json(workdir):
    info = json.loads(run("info", "m.sbtf", "--json", cwd=workdir).stdout)
    assert info["storage"]["total_bytes"] == (workdir / "m.sbtf").stat().st_size
    # the global allocation's payload (coefficients and the columns they use) is what the archive spends
    assert info["storage"]["allocated_bytes"] == info["encode"]["allocation"]["payload_bytes"] > 0
    rainer = info["rainer_equal_storage"]
    assert rainer["presets_400x400"]["32"] == {"rainer": 10316538, "sparsebtf_payload": 10316896}
    # this tiny archive's payload does not even hold Rainer et al.'s network: 0 latents, never a negative count
    assert (
        rainer["latents_at_this_payload"] == max(0.0, (info["storage"]["payload_bytes"] - 76538) / (2 * 9 * 9)) == 0.0
    )
    assert info["compression_ratio"] == pytest.approx(9 * 9 * 6 * 6 * 3 * 2 / info["storage"]["total_bytes"])
    rep = json.loads(run("report", "m.sbtf", "--reference", "m.npy", "--json", cwd=workdir).stdout)
    for key in ("mse", "psnr", "pu2_psnr", "sigma_pca"):
        assert np.isfinite(rep[key])
    assert rep["mse"] > 0 and rep["per_image"]["psnr"]["min"] <= rep["per_image"]["psnr"]["max"]
    # the text line gives the pooled PU2-PSNR and the median image's (the seed's Figure 3 statistic)
    line = run("report", "m.sbtf", "--reference", "m.npy", "--no-pca", cwd=workdir).stdout
    pooled, median = map(float, re.search(r"PU2-PSNR (\S+) dB \(median image (\S+) dB\)", line).groups())
    assert (pooled, median) == (round(rep["pu2_psnr"], 2), round(rep["per_image"]["pu2_psnr"]["median"], 2))


def test_screened_compress_says_so(workdir):
    """``--screen 1`` through the CLI: the archive records it and ``info`` says it; a negative
    value is refused in one line, as every option is."""
    common = ("m.btf", "--tau", "120,30,30", "--patch", "4", "--ensemble", "e.sbens", "--backend", "numpy")
    run("compress", *common, "-o", "s.sbtf", "--screen", "1", cwd=workdir)
    assert Archive(workdir / "s.sbtf").header["params"]["screen"] == 1
    assert "its 1 best-ranked dictionary (--screen)" in run("info", "s.sbtf", cwd=workdir).stdout
    bad = run("compress", *common, "-o", "t.sbtf", "--screen", "-2", cwd=workdir, ok=False)
    assert bad.returncode != 0 and bad.stderr.strip().splitlines() == [
        "sparsebtf: error: screen = -2: must be at least 0"
    ]


def test_info_of_an_ensemble(workdir):
    """``info e.sbens``: its dictionaries and the settings they were trained for, as recorded."""
    from sparsebtf.ensemble import ensemble_settings, load_ensembles

    info = json.loads(run("info", "e.sbens", "--json", cwd=workdir).stdout)
    ens = load_ensembles(workdir / "e.sbens")
    assert info["channels"] == {c: {"k": 2, "dims": list(e.dims)} for c, e in ens.items()}
    assert info["settings"] == ensemble_settings(workdir / "e.sbens") and info["settings"]["domain"]
    assert info["bytes"] == (workdir / "e.sbens").stat().st_size
    text = run("info", "e.sbens", cwd=workdir).stdout
    assert f"Y 2 dictionaries of 4 x 4 x {' x '.join(map(str, ens['Y'].dims[2:]))}" in text
    assert f"trained for domain {info['settings']['domain']}" in text


def test_train_start_options(workdir):
    """--init hosvd starts from the data's principal axes: after the same 2 annealing steps its
    representation error is below the seed's random start's."""
    args = (*TRAIN, "--max-outer", "2", "--json")
    obj = {
        init: json.loads(run(*args, "-o", f"{init}.sbens", "--init", init, cwd=workdir).stdout)["channels"]
        for init in ("random", "hosvd")
    }
    for c in "YUV":
        assert 0 <= obj["hosvd"][c]["objective"] < obj["random"][c]["objective"]
    bad = run("train", "m.btf", "-o", "x.sbens", "--init", "pca", cwd=workdir, ok=False)
    assert bad.returncode == 2 and "init = 'pca': must be one of random, hosvd" in bad.stderr


def test_compress_trains_on_normalised_patches(workdir):
    """compress --normalise without --ensemble trains on the patches as they are encoded: its
    archive holds the ensemble trained on normalised patches, not the one trained on raw ones."""
    from sparsebtf.compress import normalisation_stats
    from sparsebtf.formats import open_source
    from sparsebtf.store import ingest
    from sparsebtf.train import TrainConfig, sample_points, train

    run(
        "compress",
        "m.btf",
        "-o",
        "norm.sbtf",
        "--normalise",
        "--domain",
        "linear",  # what this test compares with (a trial may prefer another domain)
        "--tau",
        "120,30,30",
        "--patch",
        "4",
        "-K",
        "2",
        "--samples",
        "6",
        "--train-sparsity",
        "40",
        "--max-outer",
        "1",
        "--init",
        "hosvd",
        "--backend",
        "numpy",
        cwd=workdir,
    )
    st = ingest(open_source(workdir / "m.btf"), workdir / "norm-store", 4)
    cfg = TrainConfig(k=2, sparsity=40, max_outer=1, init="hosvd", time_budget=120.0)
    trained = {
        name: train(sample_points([st], 6, 0, norm)["Y"], cfg).ensemble.rounded_float16()
        for name, norm in (("normalised", [normalisation_stats(st)]), ("raw", None))
    }
    st.close()
    arc = Archive(workdir / "norm.sbtf")
    assert arc.normalisation() is not None
    stored = arc._ensemble("Y").factors
    for f, g in zip(stored, trained["normalised"].factors):
        np.testing.assert_allclose(f, g, atol=1e-3)
    assert max(np.abs(f - g).max() for f, g in zip(stored, trained["raw"].factors)) > 0.05


def test_decompress_outputs(workdir):
    import OpenEXR

    run("decompress", "m.sbtf", "-o", "one.exr", "--light", "2", "--view", "3", cwd=workdir)
    f = OpenEXR.File(str(workdir / "one.exr"), separate_channels=True)
    img = np.stack([f.channels()[c].pixels for c in "RGB"], -1)
    run("decompress", "m.sbtf", "-o", "all.npy", cwd=workdir)
    full = np.load(workdir / "all.npy")
    np.testing.assert_allclose(img, full[:, :, 2, 3], atol=1e-6)
    run(
        "decompress",
        "m.sbtf",
        "-o",
        "crop.npy",
        "--theta-l",
        "40",
        "--phi-l",
        "72",
        "--theta-v",
        "0",
        "--phi-v",
        "0",
        "--crop",
        "1,2,4,3",
        cwd=workdir,
    )
    assert np.load(workdir / "crop.npy").shape == (3, 4, 3)
    assert Archive(workdir / "m.sbtf").meta.n_light == 6


def test_errors_are_one_line(workdir):
    (workdir / "words.json").write_text('{"theta_deg": ["a", 3], "phi_deg": [0, 0]}')
    (workdir / "list.json").write_text("[1, 2]")
    with zipfile.ZipFile(workdir / "images.zip", "w") as z:
        z.writestr("l000_v000.exr", b"not an image")
    for args, pattern in [
        (("compress", "missing.btf", "-o", "x.sbtf"), "no such file"),
        (
            ("compress", "m.btf", "-o", "x.sbtf", "--tau", "99999,1,1", "--patch", "4", "--ensemble", "e.sbens"),
            "larger than the data point",
        ),
        (("compress", "m.btf", "-o", "x.sbtf", "--preset", "17", "--patch", "4"), "preset = 17: must be one of"),
        (("decompress", "m.sbtf", "-o", "x.exr", "--light", "99", "--view", "0"), "outside"),
        (("info", "m.npy"), "not a .sbtf archive"),
        (("info", "images.zip"), "images.zip: not a .sbtf archive"),  # a zip, not an ensemble
        (("info", "."), ".: a folder, not a .sbtf archive or a .btf"),
        (("compress", "m.btf", "-o", "no/such/m.sbtf"), "output no/such/m.sbtf: the folder"),
        (("synth", "d.npy", "--sampling", "rings:0/40:3/5"), "directions 0 (theta 0, phi 0) and 1 (theta 0, phi 120)"),
        (
            ("synth", "d.npy", "--sampling", "words.json"),
            "words.json: direction set 'custom': theta_deg and phi_deg must",
        ),
        (("synth", "d.npy", "--sampling", "list.json"), "list.json: a direction set is a JSON object with theta_deg"),
    ]:
        p = run(*args, cwd=workdir, ok=False)
        assert p.returncode == 2
        lines = [ln for ln in p.stderr.splitlines() if ln.startswith("sparsebtf: error:")]
        assert len(lines) == 1 and pattern in lines[0] and "Traceback" not in p.stderr


def test_a_tampered_archive_header_is_refused_by_name(workdir, tmp_path):
    """A corrupt archive for the library and one line naming the file for the CLI, never an
    internal error."""
    import copy
    import shutil

    from sparsebtf.archive import rewrite_header
    from sparsebtf.errors import CorruptFileError

    meta = Archive(workdir / "m.sbtf").header["meta"]
    same, steep, viewless = (copy.deepcopy(meta) for _ in range(3))
    same["light"]["phi_deg"][2] = same["light"]["phi_deg"][1]
    steep["light"]["theta_deg"][2] = 120.0
    del viewless["view"]
    for name, m, pattern in [
        ("same", same, "malformed header: direction set .* directions 1 .* and 2 .* are the same direction"),
        ("steep", steep, "malformed header: direction set .* direction 2 has theta 120.0 degrees"),
        ("viewless", viewless, "header lacks the entry 'view'"),
    ]:
        bad = tmp_path / f"{name}.sbtf"
        shutil.copy(workdir / "m.sbtf", bad)
        rewrite_header(bad, meta=m)
        with pytest.raises(CorruptFileError, match=f"^{bad}: {pattern}"):
            Archive(bad)
        p = run("info", str(bad), cwd=workdir, ok=False)
        assert p.returncode == 2 and p.stderr.count("\n") == 1 and "internal error" not in p.stderr, p.stderr
        assert p.stderr.startswith(f"sparsebtf: error: {bad}: ")


def test_a_closed_pipe_ends_quietly(workdir):
    """``sparsebtf info m.sbtf | head -1``: the reader is gone before the output is written."""
    p = subprocess.Popen(
        [sys.executable, "-m", "sparsebtf.cli", "info", "m.sbtf"],
        cwd=workdir,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
    )
    p.stdout.close()
    with p.stderr:
        err = p.stderr.read().decode()
    assert p.wait(timeout=120) == 141 and err == ""


def test_no_command_writes_over_a_file_it_reads(workdir):
    """Refused before any work, with the input named, and every input left as it was: the
    archive over its BTF, a report over the .npy's sidecar, the PCA archive of ``--codec auto``
    renamed over the input, a report named like its own picture."""
    inputs = ["m.npy", "m.json", "m.btf", "m.sbtf", "e.sbens"]
    before = {n: (workdir / n).read_bytes() for n in inputs}
    for args, pattern in [
        (("compress", "m.btf", "-o", "m.btf"), "output m.btf would overwrite m.btf, which the input m.btf"),
        (
            ("compress", "m.btf", "-o", "m.sbtf", "--codec", "auto"),
            r"output m.sbtf \(as m.btf if the PCA archive is kept\) would overwrite m.btf",
        ),
        (
            ("compress", "m.npy", "-o", "x.sbtf", "--report", "m.json"),
            "report m.json would overwrite m.json, which the input m.npy",
        ),
        (("compress", "m.btf", "-o", "x.sbtf", "--report", "r.png"), "report r.png: the report is JSON"),
        (("compress", "m.btf", "-o", "e.sbens", "--ensemble", "e.sbens"), "which the input e.sbens is read from"),
        (("convert", "m.npy", "m.npy"), "output m.npy would overwrite m.npy"),
        (("subset", "m.sbtf", "--scene", "none.json", "-o", "m.sbtf"), "output m.sbtf would overwrite m.sbtf"),
        (("train", "m.btf", "-o", "m.btf"), "output m.btf would overwrite m.btf"),
        (("train", "m.btf", "-o", "x.sbens", "--report", "m.btf"), "report m.btf would overwrite m.btf"),
    ]:
        p = run(*args, cwd=workdir, ok=False)
        lines = p.stderr.splitlines()
        assert p.returncode == 2 and len(lines) == 1 and re.search(pattern, lines[0]), (args, p.stderr)
        assert lines[0].endswith("choose another name") or "name it .json" in lines[0]
    assert {n: (workdir / n).read_bytes() for n in inputs} == before
    assert not any((workdir / n).exists() for n in ("x.sbtf", "x.sbens", "r.json", "r.png"))
