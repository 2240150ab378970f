"""The log encoding domain: exact transforms, consistent decoding on both backends, relative
accuracy in shadows far below the highlights, and the options it refuses."""

from dataclasses import replace

import numpy as np
import pytest

from sparsebtf.backends import get_backend
from sparsebtf.compress import channels_of
from sparsebtf.decode import Decoder
from sparsebtf.directions import ring_set
from sparsebtf.domain import DOMAINS, Domain, domain_for
from sparsebtf.errors import ParameterError
from sparsebtf.formats import write
from sparsebtf.pipeline import run
from sparsebtf.spec import Job
from sparsebtf.store import BTFStore
from sparsebtf.synth import SynthSource
from sparsebtf.train import sample_points

LIGHT, VIEW = ring_set("l", [0, 30, 60], [1, 4, 6]), ring_set("v", [0, 45], [1, 5])


class Shadow:
    """A 16 x 16 leather whose left half is 1e-6 as bright: a shadow six decades down."""

    def __init__(self):
        self.src = SynthSource("leather", 16, LIGHT, VIEW, seed=2)
        self.meta, self.name = self.src.meta, "shadow"

    def read_texels(self, y0, y1, x0, x1):
        t = self.src.read_texels(y0, y1, x0, x1).astype(np.float64)
        t[:, np.arange(x0, x1) < 8] *= 1e-6
        return t.astype(np.float32)

    def angular_image(self, light, view):
        return self.read_texels(0, 16, 0, 16)[:, :, light, view]

    def close(self):
        pass


BUDGET = 6000  # payload bytes of either archive: coefficients, the dictionary columns they use, any table


@pytest.fixture(scope="module")
def encoded(tmp_path_factory):
    """The shadowed leather encoded in both domains at the same storage (payload bytes)."""
    d = tmp_path_factory.mktemp("domain")
    path = write(Shadow(), d / "m.npy")
    out = {}
    for dom in ("linear", "log"):
        job = Job.from_json(
            {
                "inputs": [str(path)],
                "output": str(d / f"{dom}.sbtf"),
                "tau": [60, 10, 10],
                "budget_bytes": BUDGET,
                "patch": 4,
                "dictionaries": 4,
                "samples": 8,
                "max_outer": 3,
                "domain": dom,
                "base": 0,  # the domains alone (a shared base would keep the linear shadow in part)
                "backend": "numpy",
            }
        )
        run(job, checkpoint=d / f"ck-{dom}")
        out[dom] = d / f"{dom}.sbtf"
    st = BTFStore(d / "ck-linear" / "store")
    yield out, st
    st.close()


def test_transform_is_exact_over_many_decades():
    rng = np.random.default_rng(0)
    rgb = 10.0 ** rng.uniform(-12, 6, (3, 1000))
    yuv = np.stack([rgb[0] * 0.299 + rgb[1] * 0.587 + rgb[2] * 0.114, rgb[1] - rgb[0], rgb[2] - rgb[1]])
    dom = Domain("log", 1e-13, 1.0)
    back = dom.inverse(dom.forward(yuv))
    np.testing.assert_allclose(back[0], yuv[0], rtol=1e-12)
    np.testing.assert_allclose(back[1:], yuv[1:], rtol=1e-12, atol=1e-25)
    assert Domain().forward(yuv) is yuv and Domain().inverse(yuv) is yuv


def test_log_keeps_shadows_relative_at_equal_storage(encoded):
    out, st = encoded
    ref = st.read_texels(0, 16, 0, 16).astype(np.float64)

    def rel(dom, cols):
        d = Decoder(out[dom]).read_texels(0, 16, 0, 16).astype(np.float64)
        return float(np.sqrt(((d[:, cols] - ref[:, cols]) ** 2).mean() / (ref[:, cols] ** 2).mean()))

    spent = [Decoder(p).archive.storage() for p in out.values()]  # a budget holds a normalisation table too
    assert all(0.99 * BUDGET < s["allocated_bytes"] + s["normalisation_bytes"] <= BUDGET for s in spent), spent
    dark, bright = slice(0, 8), slice(8, 16)
    assert rel("linear", dark) > 0.9  # the shadow is lost under the highlights' error
    assert rel("log", dark) < 0.2
    assert rel("log", bright) < 0.15 and rel("linear", bright) < 0.05  # the price, in the highlights


def test_log_archive_decodes_alike_everywhere(encoded):
    out, _ = encoded
    dec, ocl = Decoder(out["log"]), Decoder(out["log"], get_backend("opencl"))
    assert dec.archive.header["domain"]["name"] == "log" and dec.archive.header["domain"]["offset"] > 0
    full = dec.read_texels(0, 16, 0, 16)
    np.testing.assert_allclose(dec.angular_image(4, 3), full[:, :, 4, 3], rtol=1e-5, atol=1e-12)
    np.testing.assert_allclose(dec.texel(5, 9), full[5, 9], rtol=1e-5, atol=1e-12)
    th, ph = LIGHT.theta_deg[4], LIGHT.phi_deg[4]
    tv, pv = VIEW.theta_deg[3], VIEW.phi_deg[3]
    for interp in ("nearest", "bilinear"):
        np.testing.assert_allclose(
            dec.interpolated_image(th, ph, tv, pv, interp), dec.angular_image(4, 3), rtol=1e-5, atol=1e-12
        )
    np.testing.assert_allclose(ocl.angular_image(4, 3), dec.angular_image(4, 3), rtol=1e-4, atol=1e-10)
    mid = dec.interpolated_image(45, 10, 20, 30, "bilinear")
    assert np.all(np.isfinite(mid)) and np.all(mid >= 0)


def test_training_sees_the_domain(encoded):
    _, st = encoded
    dom = domain_for("log", st)
    pts = sample_points([st], 3, seed=0, domains=[dom])
    raw = sample_points([st], 3, seed=0)
    first = int(np.random.default_rng(0).choice(st.n_patches, size=3, replace=False).min())
    np.testing.assert_allclose(pts["Y"][0], channels_of(st.read_patches(first, 1), None, dom)[0, 0], rtol=1e-6)
    assert not np.allclose(pts["Y"], raw["Y"])


@pytest.mark.parametrize(
    "options, words",
    [
        ({"domain": "log", "target_mse": 1e-4}, "target_mse = 0.0001: with domain log"),
        ({"domain": "log", "target_psnr": 40}, "target_psnr = 40.0: with domain log"),
        ({"domain": "log", "codec": "pca"}, "domain = log: applies to codec sparsebtf or auto"),
        ({"domain": "pu21"}, "domain = 'pu21': must be one of linear, log"),
    ],
)
def test_domain_options_refused(options, words):
    with pytest.raises(ParameterError, match=words):
        Job.from_json({"inputs": ["m.btf"], "output": "m.sbtf", **options})


def test_auto_settings_are_chosen_by_a_measured_trial(encoded, tmp_path):
    """Default normalise and domain are auto: six candidates are measured on sampled patches at
    equal storage (a normalised one's share of the normalisation table included), the best by the job's objective is kept, recorded in the archive and the report,
    and a resumed run reads the choice back instead of measuring again."""
    from sparsebtf.backends import get_backend
    from sparsebtf.pipeline import choose_settings

    _, st = encoded
    base = {"inputs": [str(st.path)], "tau": [40, 8, 8], "patch": 4, "dictionaries": 2, "backend": "numpy"}
    job = Job.from_json({**base, "output": str(tmp_path / "a.sbtf"), "report": str(tmp_path / "r.json")})
    assert (job.normalise, job.domain) == ("auto", "auto")
    res = run(job, checkpoint=tmp_path / "ck")
    rows = res.settings["trial"]
    assert [(r["normalise"], r["domain"], r["base"]) for r in rows] == [
        (n, d, b) for n in ("off", "on") for d in DOMAINS for b in ((0, 1, 3) if (n, d) == ("off", "linear") else (0,))
    ]
    assert all(0 < r["bytes"] <= rows[0]["bytes"] for r in rows)  # equal storage, a table's or a base's share paid
    best = min(rows, key=lambda r: r["mse"])
    assert res.settings["objective"] == "mse" and res.settings["chosen"] == {
        k: best[k] for k in ("normalise", "domain", "base")
    }
    header = Decoder(res.output).archive.header
    assert header["settings"] == res.settings and header["domain"]["name"] == best["domain"]
    assert header["normalised"] == (best["normalise"] == "on")
    again, info = choose_settings(job, [st], get_backend("numpy"), tmp_path / "ck")
    assert info == res.settings and not (tmp_path / "ck" / "trial").exists()
    pu2 = Job.from_json({**base, "output": "-", "target_pu2_psnr": 30})
    _, info = choose_settings(pu2, [st], get_backend("numpy"), tmp_path / "ck2")
    best = max(info["trial"], key=lambda r: r["pu2_psnr"])
    assert info["objective"] == "pu2_psnr" and info["chosen"] == {k: best[k] for k in ("normalise", "domain", "base")}
    _, info = choose_settings(
        Job.from_json({**base, "output": "-", "target_mse": 1e-3}), [st], get_backend("numpy"), tmp_path / "ck3"
    )
    assert {r["domain"] for r in info["trial"]} == {"linear"}  # an absolute target keeps the linear domain
    fixed = Job.from_json({**base, "output": "-", "normalise": "on", "domain": "log"})
    # no trial; a base = auto resolved to none (there is none in the log domain)
    assert choose_settings(fixed, [st], get_backend("numpy"), tmp_path / "ck4") == (replace(fixed, base=0), None)


def test_no_trial_where_the_table_leaves_no_room(encoded, tmp_path):
    """At a tau so small that the sampled patches' share of the normalisation table is more than
    their coefficients take, normalised candidates are not run and the choice is unnormalised;
    with normalise on and a budget smaller than the table, the job is refused before any trial."""
    from sparsebtf.backends import get_backend
    from sparsebtf.pipeline import choose_settings

    _, st = encoded
    base = {"inputs": [str(st.path)], "output": "-", "tau": [1, 1, 1], "patch": 4, "dictionaries": 2}
    _, info = choose_settings(Job.from_json(base), [st], get_backend("numpy"), tmp_path / "ck")
    # a base's share leaves these patches no room either
    assert [r["mse"] is None for r in info["trial"]] == [
        n == "on" or r["base"] > 0
        for n, r in zip(
            [n for n in ("off", "on") for d in DOMAINS for _ in ((0, 1, 3) if (n, d) == ("off", "linear") else (0,))],
            info["trial"],
        )
    ]
    assert info["chosen"]["normalise"] == "off"
    on = Job.from_json({**base, "normalise": "on", "budget_bytes": 1583})  # the table: 24 x 11 x 6 bytes
    with pytest.raises(ParameterError, match=r"budget \(1,583 bytes\) is smaller than the normalisation table"):
        choose_settings(on, [st], get_backend("numpy"), tmp_path / "ck2")
    assert not (tmp_path / "ck2").exists()


def test_trained_ensembles_carry_their_settings(encoded, tmp_path):
    """A train job records the settings it chose in the .sbens (a base only where it trained less
    one); a compress job with that ensemble and auto settings encodes as the dictionaries were
    trained, with no trial of those settings (only of a shared base, where they allow one and the
    ensemble was trained on whole patches)."""
    from sparsebtf.ensemble import ensemble_settings

    _, st = encoded
    common = {"inputs": [str(st.path)], "patch": 4, "dictionaries": 2, "backend": "numpy"}
    train = run(Job.from_json({**common, "kind": "train", "output": str(tmp_path / "e.sbens"), "samples": 4}))
    chosen = ensemble_settings(tmp_path / "e.sbens")
    assert chosen == {k: v for k, v in train.settings["chosen"].items() if k != "base" or v}
    res = run(
        Job.from_json(
            {**common, "output": str(tmp_path / "a.sbtf"), "tau": [40, 8, 8], "ensemble": str(tmp_path / "e.sbens")}
        )
    )
    header = Decoder(res.output).archive.header
    if chosen.get("base"):  # residual dictionaries: the material's own base of as many components
        assert res.settings is None and Decoder(res.output).archive.base.n == chosen["base"]
    elif (chosen["normalise"], chosen["domain"]) == ("off", "linear"):  # whole-patch dictionaries: bases tried
        rows = res.settings["trial"]
        assert [(r["normalise"], r["domain"], r["base"]) for r in rows] == [("off", "linear", b) for b in (0, 1, 3)]
    else:
        assert res.settings is None and "settings" not in header
    assert header["domain"]["name"] == chosen["domain"] and header["normalised"] == (chosen["normalise"] == "on")
