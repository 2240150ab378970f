"""The CLI and the HTTP API are two doors to one job specification: the same bad parameter gets
the same verdict (exit 2 / 4xx problem) and the same message through both, from real processes."""

import json
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor

import httpx
import numpy as np
import pytest

from sparsebtf.directions import ring_set
from sparsebtf.formats import write
from sparsebtf.synth import SynthSource

from .service_helpers import Service, register_ensemble, upload, wait_job

# (CLI flags, HTTP body fields, words the message must hold); the data point is 10 x 10 x 6 x 6 = 3600
COMPRESS_CASES = [
    (["--preset", "17"], {"preset": 17}, "preset = 17: must be one of 16, 32, 64, 128, 256"),
    (["--preset", "32", "--tau", "100"], {"preset": 32, "tau": [100]}, "give one of them, not both"),
    (["--tau", "100,10"], {"tau": [100, 10]}, "expected 1 or 3 values"),
    (["--tau", "0,5,5"], {"tau": [0, 5, 5]}, "tau = [0, 5, 5]: must be at least 1"),
    (["--tau", "99999,1,1"], {"tau": [99999, 1, 1]}, "99999 is larger than the data point (3600 coefficients)"),
    (["--eps=-1"], {"eps": -1}, "eps = -1.0: must be at least 0"),
    (["--eps", "abc"], {"eps": "abc"}, "eps = abc: expected a number"),
    (["--eps", "nan"], {"eps": "nan"}, "expected a finite number"),
    (["-K", "0"], {"dictionaries": 0}, "dictionaries = 0: must be at least 1"),
    (["--dictionaries", "300"], {"dictionaries": 300}, "dictionaries = 300: must be at most 256"),
    (["--samples", "0"], {"samples": 0}, "samples = 0: must be at least 1"),
    (["--init", "pca"], {"init": "pca"}, "init = 'pca': must be one of random, hosvd"),
    (["--backend", "cuda"], {"backend": "cuda"}, "backend = 'cuda': must be one of numpy, opencl, auto"),
    (["--max-outer", "1000"], {"max_outer": 1000}, "max_outer = 1000: must be at most 200"),
    (["--max-inner", "x"], {"max_inner": "x"}, "max_inner = x: expected an integer"),
    (["--seed=-1"], {"seed": -1}, "seed = -1: must be at least 0"),
    (["--patch", "0"], {"patch": 0}, "patch = 0: must be at least 1"),
    (["--time-budget", "0"], {"time_budget": 0}, "time_budget = 0.0: must be at least 0.001"),
    (["--train-sparsity", "5000"], {"train_sparsity": [5000]}, "train_sparsity = [5000, 5000, 5000]: 5000 is larger"),
    (["--seed", "1" * 40], {"seed": int("1" * 40)}, "expected an integer"),
    (
        ["--budget-bytes", "5000", "--allocate", "patch"],
        {"budget_bytes": 5000, "allocate": "patch"},
        "needs allocate = global",
    ),
    (
        ["--target-mse", "1e-4", "--bits-per-texel", "2"],
        {"target_mse": 1e-4, "bits_per_texel": 2},
        "at most one budget",
    ),
    (
        ["--normalise", "on", "--budget-bytes", "800"],
        {"normalise": "on", "budget_bytes": 800},
        "the budget (800 bytes) is smaller than the normalisation table (864 bytes)",
    ),
    (
        ["--normalise", "on", "--bits-per-texel", "8"],
        {"normalise": "on", "bits_per_texel": 8},
        "the budget (81 bytes) is smaller than the normalisation table (864 bytes)",
    ),
    (
        ["--budget-bytes", "40"],
        {"budget_bytes": 40},
        "the budget (40 bytes) cannot hold the archive's per-patch tables",
    ),
    (["--allocate", "everywhere"], {"allocate": "everywhere"}, "allocate = 'everywhere': must be one of patch, global"),
    (["--codec", "zip"], {"codec": "zip"}, "codec = 'zip': must be one of sparsebtf, pca, auto"),
    (["--codec", "pca", "--normalise"], {"codec": "pca", "normalise": True}, "normalise = on: applies to codec"),
    (
        ["--base", "2", "--normalise", "on"],
        {"base": 2, "normalise": "on"},
        "base = 2: a shared base is coded with the linear domain without normalisation, not with normalise on",
    ),
    (["--base", "65"], {"base": 65}, "base = 65: must be at most 64"),
    (["--base", "some"], {"base": "some"}, "base = some: expected an integer or auto"),
    (
        ["--codec", "auto", "--target-pu2-psnr", "30"],
        {"codec": "auto", "target_pu2_psnr": 30},
        "target_pu2_psnr = 30.0: not available with codec auto",
    ),
]
TRAIN_CASES = [
    (["--init", "pca"], {"init": "pca"}, "init = 'pca'"),
    (["-K", "0"], {"dictionaries": 0}, "dictionaries = 0"),
    (["--train-sparsity", "5000"], {"train_sparsity": 5000}, "5000 is larger than the data point"),
    (["--samples", "1e9"], {"samples": 1e9}, "samples = 1000000000: must be at most 100000"),
    (
        ["--base", "3", "--domain", "log"],
        {"base": 3, "domain": "log"},
        "base = 3: a shared base is coded with the linear domain without normalisation, not with domain log",
    ),
]


@pytest.fixture(scope="module")
def doors(tmp_path_factory):
    d = tmp_path_factory.mktemp("doors")
    path = write(SynthSource("leather", 9, ring_set("l", [0, 40], [1, 5]), seed=1), d / "m.btf")
    s = Service(d / "svc").start()
    with httpx.Client(base_url=s.url, timeout=60) as c:
        uid = upload(c, path.read_bytes())["id"]
        register_ensemble(c, "doors", (10, 10, 6, 6), k=2)
        jid = c.post("/v1/jobs", json={"upload_id": uid, "tau": [50, 8, 8], "ensemble": "doors"}).json()["id"]
        assert wait_job(c, jid)["state"] == "succeeded"
        yield {"dir": d, "btf": path, "client": c, "upload": uid, "job": jid}
    s.stop()


def cli(cwd, *args):
    p = subprocess.run(
        [sys.executable, "-m", "sparsebtf.cli", *args], cwd=cwd, capture_output=True, text=True, timeout=120
    )
    lines = [ln for ln in p.stderr.splitlines() if ln.startswith("sparsebtf: error: ")]
    assert "Traceback" not in p.stderr and len(lines) == 1, p.stderr
    return p.returncode, lines[0].removeprefix("sparsebtf: error: ")


def http_problem(r: httpx.Response) -> tuple[int, str]:
    assert r.headers["content-type"] == "application/problem+json", r.text
    body = r.json()
    assert body["title"] == "Invalid parameter" and body["status"] == r.status_code
    return r.status_code, body["detail"]


def test_compress_refused_alike(doors):
    c, d = doors["client"], doors["dir"]
    with ThreadPoolExecutor(4) as pool:
        verdicts = list(pool.map(lambda case: cli(d, "compress", "m.btf", "-o", "x.sbtf", *case[0]), COMPRESS_CASES))
    for (flags, fields, words), (code, message) in zip(COMPRESS_CASES, verdicts):
        status, detail = http_problem(c.post("/v1/jobs", json={"upload_id": doors["upload"], **fields}))
        assert (code, status) == (2, 422), flags
        assert message == detail and words in message, (flags, message, detail)
    assert not (d / "x.sbtf").exists()


def test_train_refused_alike(doors):
    c, d = doors["client"], doors["dir"]
    for flags, fields, words in TRAIN_CASES:
        code, message = cli(d, "train", "m.btf", "-o", "x.sbens", *flags)
        r = c.post("/v1/ensembles", json={"name": "t", "train": {"upload_ids": [doors["upload"]], **fields}})
        status, detail = http_problem(r)
        assert (code, status) == (2, 422) and message == detail and words in message, (flags, message, detail)


def test_images_and_scenes_refused_alike(doors):
    c, d, jid = doors["client"], doors["dir"], doors["job"]
    (d / "a.sbtf").write_bytes(c.get(f"/v1/jobs/{jid}/archive").content)
    image_cases = [
        (
            ["--theta-l", "95", "--phi-l", "0", "--theta-v", "0", "--phi-v", "0"],
            {"theta_l": 95, "phi_l": 0, "theta_v": 0, "phi_v": 0},
            "theta = 95: must be between 0 and 90 degrees",
        ),
        (
            ["--theta-l", "10", "--phi-l", "0", "--theta-v", "0", "--phi-v", "0", "--interp", "cubic"],
            {"theta_l": 10, "phi_l": 0, "theta_v": 0, "phi_v": 0, "interp": "cubic"},
            "interp = 'cubic': must be one of",
        ),
        (
            ["--light", "1", "--view", "1", "--interp", "cubic"],
            {"light": 1, "view": 1, "interp": "cubic"},
            "interp = 'cubic': must be one of",
        ),
        (
            ["--light", "1", "--view", "1", "--crop", "1,2,3"],
            {"light": 1, "view": 1, "crop": "1,2,3"},
            "crop = '1,2,3'",
        ),
        (
            ["--light", "1", "--view", "1", "--crop", "1,2,0,3"],
            {"light": 1, "view": 1, "crop": "1,2,0,3"},
            "texel rectangle of 0 x 3 texels (width x height) is empty",
        ),
    ]
    for flags, query, words in image_cases:
        code, message = cli(d, "decompress", "a.sbtf", "-o", "i.png", *flags)
        status, detail = http_problem(c.get(f"/v1/jobs/{jid}/images", params=query))
        assert (code, status) == (2, 422) and message == detail and words in message, (flags, message, detail)
    scene_cases = [
        ({"rect": [0, 0, 5]}, "scene rect = [0, 0, 5]: expected [x, y, w, h]"),
        ({"interp": "cubic", "light_indices": [0], "view_indices": [0]}, "scene interp = 'cubic'"),
        ({"lights": [[95, 0]], "view_indices": [0]}, "theta = 95"),
        ({"light_indices": [99], "view_indices": [0]}, "scene direction index 99: outside 0..5"),
        ({"rect": [0, 0, 50, 50], "light_indices": [0], "view_indices": [0]}, "outside the 9 x 9 texture"),
        ({"rect": [2, 2, 4, 0], "light_indices": [0], "view_indices": [0]}, "rectangle of 4 x 0 texels"),
    ]
    for scene, words in scene_cases:
        (d / "scene.json").write_text(json.dumps(scene))
        code, message = cli(d, "subset", "a.sbtf", "--scene", "scene.json", "-o", "s.sbtf")
        status, detail = http_problem(c.post(f"/v1/jobs/{jid}/subset", json=scene))
        assert (code, status) == (2, 422) and message == detail and words in message, (scene, message, detail)


def test_subset_info_and_missing_files(doors):
    """info of a subset never shows a negative latent count; a missing file exits 2 in every command."""
    d = doors["dir"]
    (d / "a.sbtf").write_bytes(doors["client"].get(f"/v1/jobs/{doors['job']}/archive").content)
    (d / "scene.json").write_text(json.dumps({"rect": [0, 0, 3, 3], "light_indices": [0], "view_indices": [0]}))
    subprocess.run(
        [sys.executable, "-m", "sparsebtf.cli", "subset", "a.sbtf", "--scene", "scene.json", "-o", "s.sbtf"],
        cwd=d,
        check=True,
        capture_output=True,
    )
    out = subprocess.run(
        [sys.executable, "-m", "sparsebtf.cli", "info", "s.sbtf", "--json"],
        cwd=d,
        check=True,
        capture_output=True,
        text=True,
    ).stdout
    assert json.loads(out)["rainer_equal_storage"]["latents_at_this_payload"] == 0.0
    for args in (
        ("info", "gone.sbtf"),
        ("compress", "gone.btf", "-o", "x.sbtf"),
        ("report", "gone.sbtf", "--reference", "m.btf"),
        ("decompress", "gone.sbtf", "-o", "x.png", "--light", "0", "--view", "0"),
    ):
        code, message = cli(d, *args)
        assert code == 2 and "gone." in message and "no such file" in message, (args, message)


def test_pca_codec_alike(doors):
    """The same PCA job through both doors writes the same DFMF bytes; the service names the
    download .btf and decodes its images as the CLI does."""
    from sparsebtf.decode import FactorDecoder
    from sparsebtf.formats.images import Limits, read_exr

    c, d = doors["client"], doors["dir"]
    flags = ["--codec", "pca", "--bits-per-texel", "100"]
    p = subprocess.run([sys.executable, "-m", "sparsebtf.cli", "compress", "m.btf", "-o", "p.btf", *flags],
                       cwd=d, capture_output=True, text=True, timeout=120)  # fmt: skip
    assert p.returncode == 0, p.stderr
    body = {"upload_id": doors["upload"], "codec": "pca", "bits_per_texel": 100}
    jid = c.post("/v1/jobs", json=body).json()["id"]
    assert wait_job(c, jid)["state"] == "succeeded"
    r = c.get(f"/v1/jobs/{jid}/archive")
    assert r.content == (d / "p.btf").read_bytes() and f'filename="{jid}.btf"' in r.headers["content-disposition"]
    (d / "img.exr").write_bytes(c.get(f"/v1/jobs/{jid}/images", params={"light": 3, "view": 1}).content)
    img = read_exr(str(d / "img.exr"), "img.exr", Limits())
    np.testing.assert_allclose(img, FactorDecoder(d / "p.btf").angular_image(3, 1), rtol=1e-6)
    assert c.get(f"/v1/jobs/{jid}/report").json()["codec"]["codec"] == "pca"
    status, detail = http_problem(c.post(f"/v1/jobs/{jid}/subset", json={"light_indices": [0], "view_indices": [0]}))
    assert status == 422 and "subset prunes .sbtf archives" in detail


def test_archive_range_errors_are_problems(doors):
    """Bad Range headers on the archive get RFC 9457 problems (Starlette's own answer is plain text)."""
    c, jid = doors["client"], doors["job"]
    size = len(c.get(f"/v1/jobs/{jid}/archive").content)
    assert c.get(f"/v1/jobs/{jid}/archive", headers={"Range": "bytes=0-3"}).status_code == 206
    for rng, status in (
        (f"bytes={size + 10}-", 416),
        ("bytes=abc", 400),
        ("bytes=5-2", 400),
        ("bytes=" + "9" * 5000 + "-", 400),
    ):
        r = c.get(f"/v1/jobs/{jid}/archive", headers={"Range": rng})
        assert r.status_code == status and r.headers["content-type"] == "application/problem+json", (rng, r.text)
        assert r.json()["status"] == status and "Range" in r.json()["detail"]


def test_mismatched_ensemble_refused_alike(doors):
    """An ensemble of another data point is refused at submission (422), as the CLI refuses it."""
    from sparsebtf.ensemble import random_orthonormal, save_ensembles

    c, d = doors["client"], doors["dir"]
    register_ensemble(c, "wrong", (10, 10, 5, 5), k=2)
    rng = np.random.default_rng(7)
    save_ensembles(d / "wrong.sbens", {ch: random_orthonormal(rng, 2, (10, 10, 5, 5)) for ch in "YUV"})
    code, message = cli(d, "compress", "m.btf", "-o", "x.sbtf", "--ensemble", "wrong.sbens")
    status, detail = http_problem(c.post("/v1/jobs", json={"upload_id": doors["upload"], "ensemble": "wrong"}))
    assert (code, status) == (2, 422) and message == detail
    assert detail == "ensemble: channel Y dictionaries are (10, 10, 5, 5) but the data points are (10, 10, 6, 6)"
