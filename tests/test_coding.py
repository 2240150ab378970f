"""The coefficient and dictionary-column streams of the archive, checked against float64
quantisation."""

import numpy as np
import pytest

from sparsebtf.archive import ChannelData, shipped_columns, used_columns
from sparsebtf.coding import (
    COLUMN_FRACTION,
    STEP_FRACTION,
    TAIL_FRACTION,
    coded_bytes,
    decode,
    decode_columns,
    encode,
    encode_columns,
    quantisation_steps,
)
from sparsebtf.ensemble import random_orthonormal
from sparsebtf.errors import CorruptFileError

ELEMENTS = 10 * 10 * 151 * 151


def _channel(rng, counts, spread):
    locs = np.concatenate([rng.choice(ELEMENTS, c, replace=False) for c in counts]).astype(np.int64)
    scale = np.repeat(10.0 ** rng.uniform(-spread, spread, counts.size), counts)
    vals = (rng.standard_normal(locs.size) * scale * 10.0 ** rng.uniform(-3, 0, locs.size)).astype(np.float32)
    return locs, vals


@pytest.mark.parametrize("spread", [0, 30])
def test_streams_round_trip_any_patches(spread):
    rng = np.random.default_rng(spread)
    counts = rng.integers(0, 400, 40)
    counts[[3, 17]] = 0
    counts[5] = 1
    locs, vals = _channel(rng, counts, spread)
    steps = quantisation_steps(vals, counts)
    coded = encode(locs, vals, counts, steps)
    assert coded.prefix.size + coded.suffix.size == coded_bytes(locs, vals, counts, steps)
    owner = np.repeat(np.arange(counts.size), counts)
    for sel in (np.arange(counts.size), np.array([39, 5, 3, 0, 5]), np.array([17])):
        loc, val = decode(coded, counts, steps, sel)
        ref_loc, ref_val = [], []
        for p in sel:
            mine = owner == p
            by = np.argsort(locs[mine])
            ref_loc.append(locs[mine][by])
            v = vals[mine][by].astype(np.float64)
            ref_val.append(np.sign(v) * np.rint(np.abs(v) / float(steps[p])) * float(steps[p]))
        np.testing.assert_array_equal(loc, np.concatenate(ref_loc))
        np.testing.assert_allclose(val, np.concatenate(ref_val), rtol=2**-23, atol=0)
        # the rounding error is at most half a step, each patch's step a fraction of its smallest
        # (and the float32 rounding of the result)
        orig = np.concatenate([vals[owner == p][np.argsort(locs[owner == p])] for p in sel]).astype(np.float64)
        err = np.abs(val - orig)
        assert np.all(err <= 0.5 * np.repeat(steps[sel], counts[sel]) + 2**-23 * np.abs(orig))


def test_fewer_bits_than_the_seed_layout_on_clustered_coefficients():
    """Locations near the start of the dictionary (where HOSVD-ordered energy sits) and
    power-law magnitudes: well under the seed's 40 bits a coefficient."""
    rng = np.random.default_rng(3)
    counts = np.full(50, 800)
    locs = np.concatenate([np.sort(rng.choice(ELEMENTS // 20, 800, replace=False)) for _ in counts])
    vals = (rng.pareto(1.5, locs.size) + 1) * rng.choice([-1, 1], locs.size)
    steps = quantisation_steps(vals.astype(np.float32), counts)
    assert 8 * coded_bytes(locs, vals, counts, steps) / locs.size < 20


def test_tail_bounds_the_quantisation_error():
    """The step keeps the rounding's error (step^2 / 12 a value) within TAIL_FRACTION of what the
    patch discards, is at most its smallest kept magnitude, and every value comes back within half
    a step."""
    vals, counts = np.array([8.0, 4.0, 2.0, 1.0], np.float32), np.array([4])
    for tail in (1e-6, 1.0, 1e6):
        steps = quantisation_steps(vals, counts, np.array([tail]))
        step = float(steps[0])
        assert 4 * step**2 / 12 <= TAIL_FRACTION * tail * (1 + 1e-6) and step <= STEP_FRACTION * 1.0
        _, back = decode(encode(np.arange(4), vals, counts, steps), counts, steps, np.array([0]))
        assert np.all(np.abs(back - vals) <= step / 2)


def test_a_corrupt_stream_is_refused():
    counts = np.array([3, 2])
    locs, vals = np.array([5, 9, 2, 7, 1]), np.array([1.0, 2.0, 3.0, -1.0, 5.0], np.float32)
    steps = quantisation_steps(vals, counts)
    coded = encode(locs, vals, counts, steps)
    for order in (9, 40):  # orders whose fields run past the patch's suffix segment
        wrong = encode(locs, vals, counts, steps)
        wrong.orders[1] = order
        with pytest.raises(CorruptFileError, match="x.sbtf channel Y: a (patch's codes run past|code of)"):
            decode(wrong, counts, steps, np.arange(2), where="x.sbtf channel Y")
    coded.prefix[:] = 0
    with pytest.raises(CorruptFileError, match="prefix stream holds 0 codes"):
        decode(coded, counts, steps, np.arange(2), where="x.sbtf channel Y")


def test_columns_cost_their_error_share_and_come_back_within_half_a_step():
    """The dictionary columns' rounding adds sum |e_col|^2 x (energy of the coefficients on that
    column) to the decoded error (float64, exactly, column by column): the steps hold it to
    COLUMN_FRACTION of the discarded energy and near it (coarser would waste it, finer would
    waste bytes), columns weakly used get coarser steps, and the columns take well under
    float16's bytes."""
    rng = np.random.default_rng(5)
    dims = (10, 10, 151, 151)
    ens = random_orthonormal(rng, 4, dims)
    counts = rng.integers(50, 400, 30)
    locs, vals = _channel(rng, counts, 1)
    ch = ChannelData(rng.integers(0, 4, counts.size), counts, locs, vals)
    tails = rng.uniform(0.1, 1.0, counts.size) * float((vals.astype(np.float64) ** 2).sum()) * 1e-3
    masks, cols, steps, nbytes = shipped_columns(ens, ch, tails)
    assert steps is not None and nbytes < 0.6 * 2 * sum(c.size for c in cols)
    coded, nonzero = encode_columns(cols, steps)
    shapes = [c.shape for c in cols]
    back = decode_columns(coded, nonzero, np.concatenate(steps), shapes)
    energy = [e[m] for e, m in zip(used_columns(ch, dims, 4)[1], masks)]
    added = 0.0
    for c, b, s, e in zip(cols, back, steps, energy):
        assert np.all(np.abs(b.astype(np.float64) - c) <= s[:, None] / 2 * (1 + 1e-6))
        added += float((((b.astype(np.float64) - c) ** 2).sum(axis=1) * e).sum())
        assert s[np.argmax(e)] <= s[np.argmin(e)]
    assert 0.5 * COLUMN_FRACTION * tails.sum() < added < 1.2 * COLUMN_FRACTION * tails.sum()


def test_corrupt_column_tables_are_refused():
    cols = [np.array([[0.6, 0.8, 0.0], [0.0, -1.0, 0.0]], np.float32)]
    steps = [np.array([0.01, 0.01], np.float32)]
    coded, counts = encode_columns(cols, steps)
    with pytest.raises(CorruptFileError, match="x.sbtf U: column 0 claims 4 rows of 3"):
        decode_columns(coded, np.array([4, 1]), np.concatenate(steps), [(2, 3)], "x.sbtf U")
    with pytest.raises(CorruptFileError, match="x.sbtf U: column 1 has quantisation step nan"):
        decode_columns(coded, counts, np.array([0.01, np.nan], np.float32), [(2, 3)], "x.sbtf U")
    with pytest.raises(CorruptFileError, match="one entry for each of the 3 columns"):
        decode_columns(coded, counts, np.concatenate(steps), [(3, 3)], "x.sbtf U")
    coded.prefix[:] = 0
    with pytest.raises(CorruptFileError, match="x.sbtf U: the prefix stream"):
        decode_columns(coded, counts, np.concatenate(steps), [(2, 3)], "x.sbtf U")


def test_a_version_2_archive_still_decodes(tmp_path, tiny_source):
    """The seed's layout (3-byte locations, float16 values scaled by a power of two per patch), as
    sparsebtf wrote it before layout 3, decodes to the same images as the coded archive holding
    the same values."""
    import json
    import struct

    from sparsebtf.archive import CHANNELS, Archive, header_fields, write_sections
    from sparsebtf.compress import Params, compress
    from sparsebtf.decode import Decoder
    from sparsebtf.ensemble import random_orthonormal
    from sparsebtf.store import ingest

    ens = {c: random_orthonormal(np.random.default_rng(0), 2, (4, 4, 11, 6)) for c in "YUV"}
    st = ingest(tiny_source, tmp_path / "st", 4)
    new = compress(st, tmp_path / "new.sbtf", ens, Params.make(tau=(40, 8, 8)), None)[0]
    arc = Archive(new)
    header = header_fields(arc.header)
    header["location_bytes"] = 3
    blobs, expect = [], {}
    for c in CHANNELS:
        blobs += [(name, arc.raw(name)) for name in arc.header["sections"] if name.startswith(f"{c}.U")]
        d, cnt, loc, val = arc.coefficients(c, np.arange(arc.n_patches))
        owner = np.repeat(np.arange(cnt.size), cnt)
        peak = np.zeros(cnt.size)
        np.maximum.at(peak, owner, np.abs(val.astype(np.float64)))
        exp = np.where(peak > 0, np.floor(np.log2(np.where(peak > 0, peak, 1))) - 14, 0).astype(np.int8)
        stored = np.ldexp(val.astype(np.float64), -exp[owner].astype(np.int64)).astype("<f2")
        expect[c] = (loc, np.ldexp(stored.astype(np.float64), exp[owner].astype(np.int64)))
        blobs += [
            (f"{c}.dictionary", arc.raw(f"{c}.dictionary")),
            (f"{c}.count", arc.raw(f"{c}.count")),
            (f"{c}.locations", loc.astype("<u4").view(np.uint8).reshape(-1, 4)[:, :3].reshape(-1).copy()),
            (f"{c}.values", stored),
            (f"{c}.scale", exp),
        ]
    old = write_sections(tmp_path / "old.sbtf", header, blobs)
    raw = bytearray(old.read_bytes())
    raw[4:6] = struct.pack("<H", 2)
    old.write_bytes(bytes(raw))
    back = Archive(old)
    assert back.version == 2 and json.loads(raw[16 : 16 + struct.unpack("<Q", raw[8:16])[0]])["location_bytes"] == 3
    for c in CHANNELS:
        _, _, loc, val = back.coefficients(c, np.arange(back.n_patches))
        np.testing.assert_array_equal(loc, expect[c][0])
        np.testing.assert_array_equal(val, expect[c][1].astype(np.float32))
    a, b = Decoder(old).angular_image(3, 2), Decoder(new).angular_image(3, 2)
    np.testing.assert_allclose(a, b, rtol=0, atol=2**-10 * np.abs(b).max())


def test_pair_tables_round_trip_and_are_counted(tmp_path):
    """Where the patches of a dictionary put their coefficients on the same angular pairs, the
    archive codes locations as ranks in per-dictionary pair tables: every patch decodes to the
    coefficients the encoder kept (locations exactly, values within half a step), the budget's
    payload is what the archive spends (tables included), and a corrupt table is refused."""
    from sparsebtf.archive import Archive
    from sparsebtf.backends import NumpyBackend
    from sparsebtf.compress import Params, compress
    from sparsebtf.directions import ring_set
    from sparsebtf.store import ingest
    from sparsebtf.synth import SynthSource

    light, view = ring_set("l", [0, 30, 60], [1, 12, 18]), ring_set("v", [0, 45], [1, 16])
    st = ingest(SynthSource("fabric", 12, light, view, seed=4), tmp_path / "st", 4)
    ens = {c: random_orthonormal(np.random.default_rng(3), 2, (4, 4, 31, 17)) for c in "YUV"}
    out, res = compress(st, tmp_path / "a.sbtf", ens, Params.make(tau=(300, 30, 30), eps=0.0), NumpyBackend())
    arc = Archive(out)
    assert "Y.pairs" in arc.header["sections"]
    assert arc.storage()["allocated_bytes"] == res.allocation.payload_bytes
    for c in "YUV":
        kept, steps = res.channels[c], arc.section(f"{c}.step")
        d, cnt, loc, val = arc.coefficients(c, np.arange(arc.n_patches))
        assert np.array_equal(cnt, kept.counts) and np.array_equal(d, kept.dictionary)
        owner = np.repeat(np.arange(cnt.size), cnt)
        mine, theirs = np.lexsort((loc, owner)), np.lexsort((kept.locations, owner))
        assert np.array_equal(loc[mine], kept.locations[theirs])
        err = np.abs(val[mine].astype(np.float64) - kept.values[theirs])
        assert np.all(err <= steps[owner].astype(np.float64) / 2 * (1 + 1e-6) + 1e-30)
    arc.close()
    st.close()
    raw = bytearray(out.read_bytes())
    off = Archive(out).header["sections"]["Y.pair_count"][0]
    raw[off : off + 4] = (10**6).to_bytes(4, "little")
    (tmp_path / "b.sbtf").write_bytes(bytes(raw))
    with pytest.raises(CorruptFileError, match="b.sbtf: channel Y pair tables do not hold 2 lists"):
        Archive(tmp_path / "b.sbtf")


def test_orders_are_the_cheapest_codes():
    """The order chosen per patch gives the fewest bits of every order tried one by one on the
    values themselves (code_bits), the smallest order among ties."""
    from sparsebtf.coding import MAX_ORDER, _orders, code_bits

    rng = np.random.default_rng(8)
    for _ in range(50):
        n = int(rng.integers(1, 12))
        owner = np.repeat(np.arange(n), rng.integers(0, 40, n))
        x = np.minimum((rng.pareto(rng.uniform(0.3, 3), owner.size) * 10 ** rng.uniform(0, 12)).astype(np.int64), 2**55)
        costs = np.stack([np.bincount(owner, weights=code_bits(x, k), minlength=n) for k in range(MAX_ORDER)])
        assert np.array_equal(_orders(x, owner, n), np.argmin(costs, axis=0))
