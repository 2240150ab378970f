"""Global rate-distortion allocation, the target-MSE mode and non-negative decoding."""

import json

import numpy as np
import pytest

from sparsebtf import allocation
from sparsebtf.allocation import at_cap, channel_weights
from sparsebtf.archive import PATCH_TABLE_BYTES, Archive, normalisation_bytes
from sparsebtf.backends import NumpyBackend, get_backend
from sparsebtf.compress import Params, compress
from sparsebtf.decode import Decoder
from sparsebtf.directions import ring_set
from sparsebtf.errors import ParameterError
from sparsebtf.metrics import linear_mse
from sparsebtf.pipeline import run
from sparsebtf.spec import Job
from sparsebtf.store import ingest
from sparsebtf.synth import SynthSource
from sparsebtf.train import TrainConfig, sample_points, train


@pytest.fixture(scope="module")
def case(tmp_path_factory):
    """A 12 x 12 leather (patches of 4: 9 patches, 11 x 6 directions) and an ensemble trained on
    another texture of it."""
    d = tmp_path_factory.mktemp("alloc")
    light, view = ring_set("l", [0, 30, 60], [1, 4, 6]), ring_set("v", [0, 45], [1, 5])
    other = ingest(SynthSource("leather", 12, light, view, seed=7), d / "other", 4)
    pts = sample_points([other], 6, 0)
    ens = {c: train(pts[c], TrainConfig(k=3, sparsity=40, max_outer=2, init="hosvd")).ensemble for c in "YUV"}
    st = ingest(SynthSource("leather", 12, light, view, seed=1), d / "st", 4)
    yield d, st, ens
    st.close()
    other.close()


def _job(case, tmp_path, **options) -> Job:
    """A pipeline job over the case's store and ensemble, reporting to tmp_path/r.json."""
    from sparsebtf.ensemble import save_ensembles

    _, st, ens = case
    save_ensembles(tmp_path / "e.sbens", ens)
    paths = {"inputs": [str(st.path)], "output": str(tmp_path / "a.sbtf"), "report": str(tmp_path / "r.json")}
    return Job.from_json({**paths, "tau": [40, 8, 8], "patch": 4, "ensemble": str(tmp_path / "e.sbens"), **options})


def _payload(path) -> int:
    """What a budget holds in an archive: coefficients, shipped dictionary columns, per-patch tables."""
    return Archive(path).storage()["allocated_bytes"]


def test_global_allocation_lowers_error_at_equal_storage(case):
    """Every patch at tau (eps 0) against coefficients shared out over the whole BTF within the
    same payload: a lower linear-RGB error (here by more than 10 %), the same dictionaries."""
    d, st, ens = case
    tau = (40, 8, 8)
    a, ra = compress(st, d / "patch.sbtf", ens, Params.make(tau=tau, eps=0.0, allocate="patch"), NumpyBackend())
    p = Params(tau, (0.0,) * 3, allocate="global", budget_bytes=_payload(a))
    b, rb = compress(st, d / "global.sbtf", ens, p, NumpyBackend())
    assert _payload(b) == rb.allocation.payload_bytes <= _payload(a)
    assert not np.array_equal(Archive(b).counts["Y"], Archive(a).counts["Y"])  # complex patches got more
    e_patch, e_global = linear_mse(Decoder(a), st), linear_mse(Decoder(b), st)
    assert e_global < 0.9 * e_patch, (e_global, e_patch)
    assert rb.allocation.coefficients == sum(int(Archive(b).counts[c].sum()) for c in "YUV")
    # the same dictionaries, and the channel-weighted discarded energy no larger than the per-patch rule's
    assert all(
        np.array_equal(Archive(a).section(f"{c}.dictionary"), Archive(b).section(f"{c}.dictionary")) for c in "YUV"
    )
    w = channel_weights(None)
    patch_energy = sum(w[i] * ra.tails[c].sum() for i, c in enumerate("YUV")) / (st.n_patches * st.patch_values * 3)
    assert rb.allocation.predicted_mse < patch_energy


def _by_magnitude(res, dims: tuple[int, ...], budget: int, per: float) -> float:
    """The discarded weighted energy when candidates are taken by weighted square alone, each
    paying ``per`` bytes and for the columns it is the first to need, until ``budget`` bytes: a
    reference written apart from the allocation."""
    full, rests = res.candidates
    w = channel_weights(None)
    gain, needs = [], []
    for i, c in enumerate("YUV"):
        owner = np.repeat(full[c].dictionary, full[c].counts)
        idx = np.unravel_index(full[c].locations, dims)
        gain.append(w[i] * full[c].values.astype(np.float64) ** 2)
        needs += [[(i, int(k), j, int(idx[j][t])) for j in range(4)] for t, k in enumerate(owner)]
    g = np.concatenate(gain)
    shipped, spent, kept = set(), 0, np.zeros(g.size, bool)
    for t in np.argsort(-g, kind="stable"):
        new = {col for col in needs[t] if col not in shipped}
        cost = per + sum(2 * dims[col[2]] for col in new)
        if spent + cost > budget:
            break
        spent, kept[t] = spent + cost, True
        shipped |= new
    return float(sum(w[i] * rests[c].sum() for i, c in enumerate("YUV")) + g[~kept].sum())


def test_columns_are_charged(case):
    """A column costs 2 bytes per row, a light or view column as much as many coefficients: the
    allocation weighs it, so at the same payload it discards less than a choice by magnitude
    alone, and the payload it reports is what the archive spends."""
    d, st, ens = case
    dims = (4, 4, st.meta.n_light, st.meta.n_view)
    p = Params((40, 8, 8), (0.0,) * 3, allocate="global", budget_bytes=3000)
    out, res = compress(st, d / "cols.sbtf", ens, p, NumpyBackend())
    assert _payload(out) == res.allocation.payload_bytes <= 3000
    assert res.allocation.payload_bytes > 0.99 * 3000  # the room left is filled
    # the reference at the same price a coefficient (the archive's mean coded bytes), within
    # what the budget leaves once the per-patch tables are paid
    tables = PATCH_TABLE_BYTES * 3 * st.n_patches
    a = res.allocation
    per = (a.payload_bytes - a.column_bytes - tables) / a.coefficients
    reference = _by_magnitude(res, dims, 3000 - tables, per) / (st.n_patches * st.patch_values * 3)
    assert res.allocation.predicted_mse < 0.97 * reference, (res.allocation.predicted_mse, reference)


def test_candidates_worked_out_in_chunks_alike(case, monkeypatch):
    """The candidates' column ids are worked out a chunk at a time (to bound memory): chunks of 7
    (straddling channels and patches) choose exactly what one chunk does."""
    d, st, ens = case
    _, res = compress(st, d / "ch.sbtf", ens, Params((40, 8, 8), (0.0,) * 3, allocate="global"), NumpyBackend())
    full, rests = res.candidates
    dims, w = (4, 4, st.meta.n_light, st.meta.n_view), channel_weights(None)
    one = allocation.allocate(full, rests, w, 1, dims, ens["Y"].k, budget=3000)
    monkeypatch.setattr(allocation, "CHUNK", 7)
    chunked = allocation.allocate(full, rests, w, 1, dims, ens["Y"].k, budget=3000)
    assert one.coefficients > 0 and one.payload_bytes == chunked.payload_bytes
    for c in "YUV":
        assert np.array_equal(one.keep[c], chunked.keep[c]) and np.array_equal(one.counts[c], chunked.counts[c])


def test_normalisation_table_is_charged(case):
    """A normalised archive's table (mean and std per angular image) is storage: a budget holds
    it and the coefficients get the rest (so does the preset's storage when a trial chose to
    normalise at equal storage); a budget smaller than the table is refused before the encoding
    starts."""
    from dataclasses import replace

    d, st, ens = case
    table = normalisation_bytes(st.meta.n_light, st.meta.n_view)
    p = Params((40, 8, 8), (0.0,) * 3, normalise=True, allocate="global", budget_bytes=3000 + table)
    out, res = compress(st, d / "norm.sbtf", ens, p, NumpyBackend())
    storage = Archive(out).storage()
    assert storage["normalisation_bytes"] == table
    assert 0.99 * 3000 < storage["allocated_bytes"] == res.allocation.payload_bytes <= 3000
    preset = Params((40, 8, 8), (0.0,) * 3, normalise=True, allocate="global")  # the table on top of the preset
    _, on_top = compress(st, d / "norm3.sbtf", ens, preset, NumpyBackend())
    _, held = compress(st, d / "norm4.sbtf", ens, replace(preset, table_in_preset=True), NumpyBackend())
    assert table - 10 <= on_top.allocation.payload_bytes - held.allocation.payload_bytes <= table + 10
    with pytest.raises(ParameterError, match=f"smaller than the normalisation table \\({table:,} bytes\\)"):
        compress(st, d / "norm2.sbtf", ens, replace(p, budget_bytes=table - 1), NumpyBackend(), progress=_never)


def _never(done: int, total: int) -> None:
    raise AssertionError("the refusal comes before the encoding")


@pytest.mark.parametrize("target", [3e-4, 1e-4])
def test_target_mse_is_met(case, target):
    """The error-bounded mode: the smallest allocation whose measured MSE is within 2 % of the
    target (calibrated by measuring the archive), and the report says both."""
    d, st, ens = case
    out, res = compress(
        st, d / "t.sbtf", ens, Params((40, 8, 8), (0.0,) * 3, allocate="global", target_mse=target), NumpyBackend()
    )
    got = linear_mse(Decoder(out), st)
    assert res.allocation.target_met and abs(got / target - 1) <= 0.02, (got, target)
    assert res.allocation.measured_mse == pytest.approx(got, rel=1e-9)


def test_target_psnr_is_met(case, tmp_path):
    """--target-psnr D: the report's PSNR (peak: the input's largest sample) within 0.1 dB of D."""
    rep = run(_job(case, tmp_path, target_psnr=30)).report
    assert abs(rep["psnr"] - 30) <= 0.1 and rep["allocation"]["target_psnr"] == 30.0, rep["psnr"]


def test_target_pu2_psnr_is_met(case, tmp_path):
    """--target-pu2-psnr D: a measured bisection; the archive meets D and one step less would not
    (within the bisection's resolution: 1 dB here)."""
    rep = run(_job(case, tmp_path, target_pu2_psnr=24)).report
    assert 24 <= rep["pu2_psnr"] <= 25 and rep["allocation"]["target_met"], rep["pu2_psnr"]
    assert rep["allocation"]["coefficients"] < 9 * (40 + 8 + 8) * 4  # fewer than every candidate


def test_target_beyond_the_candidates_is_reported(case):
    d, st, ens = case
    _, res = compress(
        st, d / "t0.sbtf", ens, Params((4, 2, 2), (0.0,) * 3, allocate="global", target_mse=1e-12), NumpyBackend()
    )
    assert res.allocation.target_met is False and res.allocation.predicted_mse > 1e-12
    # every candidate kept: the report's count of patches at the cap says so, for every channel
    assert at_cap(res.allocation, res.candidates[0]) == dict.fromkeys("YUV", st.n_patches)


def test_global_allocation_alike_on_opencl(case):
    d, st, ens = case
    p = Params((40, 8, 8), (1e-5,) * 3, allocate="global")
    a, ra = compress(st, d / "n.sbtf", ens, p, NumpyBackend())
    b, rb = compress(st, d / "o.sbtf", ens, p, get_backend("opencl"))
    assert rb.fallbacks == 0
    for c in "YUV":
        assert np.array_equal(Archive(a).counts[c], Archive(b).counts[c])
        every = np.arange(Archive(a).n_patches)
        assert np.array_equal(Archive(a).coefficients(c, every)[2], Archive(b).coefficients(c, every)[2])


def test_decoding_is_clamped_at_zero(case):
    """Radiance is non-negative: a truncated sum rings below zero, the decoder clamps it, and the
    error of the clamped output (what the report measures) is never larger."""
    d, st, ens = case
    out, _ = compress(st, d / "c.sbtf", ens, Params.make(tau=(6, 2, 2), eps=0.0), NumpyBackend())
    raw, clamped = Decoder(out, clamp=False), Decoder(out)
    ids = np.arange(st.n_patches)
    assert (raw.patches(ids) < 0).any() and (clamped.patches(ids) >= 0).all()
    assert (clamped.angular_image(3, 2) >= 0).all() and (clamped.texel(5, 5) >= 0).all()
    assert linear_mse(clamped, st) <= linear_mse(raw, st)


def test_job_options_and_report(case, tmp_path):
    job = _job(case, tmp_path, target_mse=2e-4)
    assert job.params().allocate == "global"
    rep = run(job).report
    assert rep["allocation"]["patches_at_cap"] == dict.fromkeys("YUV", 0)  # the target needs fewer than all
    assert rep["allocation"]["target_mse"] == 2e-4 and abs(rep["allocation"]["achieved_mse"] / 2e-4 - 1) <= 0.02
    assert json.loads((tmp_path / "r.json").read_text())["allocation"]["mode"] == "global"
    for body, words in [
        ({"budget_bytes": 10, "allocate": "patch"}, "budget_bytes = 10: needs allocate = global"),
        ({"budget_bytes": 10, "target_mse": 1e-3}, "give at most one budget or target"),
        ({"bits_per_texel": 0}, "bits_per_texel = 0.0: must be at least 1e-06"),
    ]:
        with pytest.raises(ParameterError, match=words):
            Job.from_json({"inputs": ["m.btf"], **body})
