"""One conformance suite over every reader/writer pair, and the bad-input list."""

import json
import struct
import zipfile

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from sparsebtf import store
from sparsebtf.errors import CorruptFileError, FormatError, InvalidDataError
from sparsebtf.formats import open_source, write
from sparsebtf.formats.dfmf import DFMFSource
from sparsebtf.store import ingest


def _array(src):
    m = src.meta
    return src.read_texels(0, m.height, 0, m.width)


@pytest.mark.parametrize("name", ["a.npy", "a.btf", "a.zip", "a.tar", "adir"])
def test_round_trip_every_format(tmp_path, tiny_source, name):
    ref = _array(tiny_source)
    out = write(tiny_source, tmp_path / name)
    back = open_source(out)
    assert back.meta.light == tiny_source.meta.light and back.meta.view == tiny_source.meta.view
    assert (back.meta.height, back.meta.width) == (7, 9)
    np.testing.assert_array_equal(_array(back), ref)
    np.testing.assert_array_equal(back.angular_image(4, 2), ref[:, :, 4, 2])
    # and onwards into a second format, to npy
    again = open_source(write(back, tmp_path / f"again-{name}.npy"))
    np.testing.assert_array_equal(_array(again), ref)


def test_exr_written_opens_in_openexr(tmp_path, tiny_source):
    import OpenEXR

    out = write(tiny_source, tmp_path / "imgs")
    files = sorted(out.glob("*.exr"))
    assert len(files) == 11 * 6
    f = OpenEXR.File(str(files[3]), separate_channels=True)
    assert set(f.channels()) == {"R", "G", "B"}
    assert f.channels()["R"].pixels.shape == (7, 9)


def test_image_names_read_back_as_the_directions_written(tmp_path):
    """Two azimuths 3e-4 degrees apart (a distinct direction, 5e-6 rad) and a polar angle of 1e-5
    degrees: six significant digits would give one name to both, and an exponent the reader
    does not parse."""
    from sparsebtf.directions import DirectionSet
    from sparsebtf.synth import SynthSource

    light = DirectionSet("l", np.array([0.0, 45.0, 45.0]), np.array([0.0, 123.4561, 123.4564]))
    view = DirectionSet("v", np.array([0.00001, 60.0]), np.array([0.0, 51.42857142857143]))
    d = write(SynthSource("leather", 3, light, view, seed=1), tmp_path / "imgs")
    assert len(list(d.glob("*.exr"))) == 6
    meta = open_source(d).meta
    for got, want in ((meta.light, light), (meta.view, view)):
        order = np.lexsort((want.phi_deg, want.theta_deg))  # the reader orders by theta, then phi
        assert np.array_equal(got.theta_deg, want.theta_deg[order]) and np.array_equal(got.phi_deg, want.phi_deg[order])


def test_png_set_is_linearised(tmp_path, small_light, small_view):
    from PIL import Image

    from sparsebtf.btf import BTFMeta
    from sparsebtf.formats.images import image_name

    meta = BTFMeta(2, 3, small_light, small_view)
    d = tmp_path / "png"
    d.mkdir()
    for l in range(len(small_light)):
        for v in range(len(small_view)):
            Image.fromarray(np.full((2, 3, 3), 128, np.uint8)).save(d / image_name(meta, l, v, "png"))
    src = open_source(d)
    assert np.allclose(src.angular_image(0, 0), ((128 / 255 + 0.055) / 1.055) ** 2.4, atol=1e-6)


def test_store_pads_by_edge_replication(tmp_path, tiny_source):
    st_ = ingest(tiny_source, tmp_path / "st", patch=4)
    assert st_.shape[:2] == (2, 3)
    ref = _array(tiny_source)
    np.testing.assert_array_equal(st_.read_texels(0, 7, 0, 9), ref)
    last = st_.read_patches(st_.n_patches - 1, 1)[0]  # covers texels y 4..7, x 8..11
    np.testing.assert_array_equal(last[0, 3, 3], ref[6, 8, :, :, 0])  # padded corner = edge texel
    np.testing.assert_array_equal(st_.angular_image(3, 1), ref[:, :, 3, 1])


def test_store_angular_images_read_window_by_window(tmp_path, tiny_source, monkeypatch):
    """Windows of one patch (12,672 bytes: every window but the first starts off a page
    boundary) give every angular image exactly; so do windows of two and of all six patches."""
    st_ = ingest(tiny_source, tmp_path / "st", patch=4)
    ref = _array(tiny_source)
    for window in (1, 2 * 12672, 2**30):
        monkeypatch.setattr(store, "CHUNK_BYTES", window)
        for li, vi in ((0, 0), (3, 1), (10, 5)):
            np.testing.assert_array_equal(st_.angular_image(li, vi), ref[:, :, li, vi])
    st_.close()


def _disk_reads() -> int:
    with open("/proc/self/io") as fh:
        return next(int(line.split()[1]) for line in fh if line.startswith("read_bytes"))


def test_an_angular_image_reads_a_page_per_value_from_disk(tmp_path):
    """One angular image of a store whose texels' tables are 40 kB apart (100 x 100 directions)
    reads about one 4 kB page per value from disk, not the whole file: the kernel's read-around
    (128 kB per page fault) made one image of a 400 x 400 store read all 44 GB. The store's pages
    are dropped from the page cache first (fsync and POSIX_FADV_DONTNEED); reading every patch
    back calibrates that this filesystem reads from a disk at all."""
    import os

    from sparsebtf.directions import ring_set
    from sparsebtf.synth import SynthSource

    if not os.path.exists("/proc/self/io") or not hasattr(os, "posix_fadvise"):
        pytest.skip("needs Linux's per-process I/O counters")
    d = ring_set("hundred", [0, 20, 40, 60, 80], [1, 19, 25, 27, 28])
    st_ = ingest(SynthSource("leather", (8, 8), d, d, seed=1), tmp_path / "st", 4)

    def cold() -> None:
        os.fsync(st_._file.fileno())
        os.posix_fadvise(st_._file.fileno(), 0, 0, os.POSIX_FADV_DONTNEED)

    size = os.path.getsize(st_.path / "data.npy")
    cold()
    before = _disk_reads()
    st_.read_patches(0, st_.n_patches)
    if _disk_reads() - before < size // 2:
        pytest.skip("this filesystem does not read the store from a disk (tmpfs?)")
    cold()
    before = _disk_reads()
    st_.angular_image(40, 60)
    got = _disk_reads() - before
    st_.close()
    values = 8 * 8 * 3
    assert got <= 2 * values * 4096 and got < size // 4, (got, size)


# -- bad input ----------------------------------------------------------------------------------
def test_npy_nan_and_negative_are_located(tmp_path, small_light, small_view):
    a = np.ones((3, 4, 11, 6, 3), np.float32)
    a[2, 1, 5, 3, 1] = np.nan
    np.save(tmp_path / "x.npy", a)
    (tmp_path / "x.json").write_text(json.dumps({"light": small_light.to_dict(), "view": small_view.to_dict()}))
    with pytest.raises(InvalidDataError, match=r"non-finite .*light 5, view 3.*y 2, x 1.*channel G"):
        ingest(open_source(tmp_path / "x.npy"), tmp_path / "s1", 4)
    a[2, 1, 5, 3, 1] = -0.5
    np.save(tmp_path / "x.npy", a)
    with pytest.raises(InvalidDataError, match=r"negative .*light 5, view 3.*y 2, x 1"):
        ingest(open_source(tmp_path / "x.npy"), tmp_path / "s2", 4)


def test_npy_truncated_and_wrong_shape(tmp_path):
    np.save(tmp_path / "x.npy", np.ones((2, 2, 81, 81, 3), np.float32))
    data = (tmp_path / "x.npy").read_bytes()
    (tmp_path / "t.npy").write_bytes(data[:-100])
    with pytest.raises(CorruptFileError, match="truncated"):
        open_source(tmp_path / "t.npy")
    np.save(tmp_path / "w.npy", np.ones((2, 2, 3), np.float32))
    with pytest.raises(FormatError, match=r"expected a C-order array \(H, W, L, V, 3\)"):
        open_source(tmp_path / "w.npy")
    np.save(tmp_path / "n.npy", np.ones((2, 2, 5, 5, 3), np.float32))
    with pytest.raises(FormatError, match="no sidecar"):
        open_source(tmp_path / "n.npy")
    (tmp_path / "n.json").write_text("")  # e.g. truncated by a shell redirect
    with pytest.raises(CorruptFileError, match=r"n\.json: the sidecar of n\.npy is not valid JSON"):
        open_source(tmp_path / "n.npy")
    (tmp_path / "n.json").write_text("[1, 2]")
    with pytest.raises(CorruptFileError, match="must be a JSON object"):
        open_source(tmp_path / "n.npy")
    (tmp_path / "n.json").write_text(
        json.dumps({"light": {"theta_deg": ["x"] * 5, "phi_deg": [0] * 5}, "view": "ubo2003"})
    )
    with pytest.raises(
        FormatError, match=r"n\.json: direction set 'light': theta_deg and phi_deg must be lists of numbers"
    ):
        open_source(tmp_path / "n.npy")
    pole = {"theta_deg": [0, 0, 40, 40, 40], "phi_deg": [0, 45, 0, 120, 240]}  # the pole twice
    (tmp_path / "n.json").write_text(json.dumps({"light": pole, "view": pole}))
    with pytest.raises(FormatError, match=r"n\.json: direction set 'light': directions 0 .* and 1 .* are the same"):
        open_source(tmp_path / "n.npy")


def test_unknown_signature(tmp_path):
    (tmp_path / "x.btf").write_bytes(b"hello world, not a btf")
    with pytest.raises(FormatError, match="unrecognised BTF file"):
        open_source(tmp_path / "x.btf")


def test_images_missing_duplicated_and_mismatched(tmp_path, tiny_source):
    d = write(tiny_source, tmp_path / "imgs")
    files = sorted(d.glob("*.exr"))
    files[0].rename(tmp_path / "away.exr")
    with pytest.raises(FormatError, match="1 angular images missing"):
        open_source(d)
    (tmp_path / "away.exr").rename(files[0])
    sub = d / "sub"
    sub.mkdir()
    (sub / files[1].name).write_bytes(files[1].read_bytes())
    with pytest.raises(FormatError, match="duplicated angular image"):
        open_source(d)
    (sub / files[1].name).unlink()
    pole = d / "tl0_pl90_tv0_pv0.exr"  # the pole again, named by another azimuth
    pole.write_bytes((d / "tl0_pl0_tv0_pv0.exr").read_bytes())
    with pytest.raises(
        FormatError, match=rf"^{d}: direction set 'images-light': directions 0 .* and 1 .* are the same"
    ):
        open_source(d)
    pole.unlink()
    from sparsebtf.formats.images import write_exr

    write_exr(files[2], np.ones((5, 5, 3), np.float32))
    src = open_source(d)
    with pytest.raises(InvalidDataError, match=r"5 x 5 but the first image is 9 x 7"):
        ingest(src, tmp_path / "st", 4)


def test_zip_rejects_parent_paths(tmp_path):
    with zipfile.ZipFile(tmp_path / "evil.zip", "w") as z:
        z.writestr("../tl0_pl0_tv0_pv0.exr", b"x")
    with pytest.raises(FormatError, match="absolute or parent-relative"):
        open_source(tmp_path / "evil.zip")


def _btf_bytes(tmp_path, tiny_source) -> bytes:
    return write(tiny_source, tmp_path / "ok.btf").read_bytes()


def test_btf_bad_headers(tmp_path, tiny_source):
    data = bytearray(_btf_bytes(tmp_path, tiny_source))
    (tmp_path / "trunc.btf").write_bytes(bytes(data[:-17]))
    with pytest.raises(CorruptFileError, match=r"truncated .*byte offset"):
        DFMFSource(tmp_path / "trunc.btf")
    (tmp_path / "long.btf").write_bytes(bytes(data) + b"\0\0")
    with pytest.raises(CorruptFileError, match="2 unexpected trailing bytes"):
        DFMFSource(tmp_path / "long.btf")
    bad = bytearray(data)
    bad[10:14] = struct.pack("<I", 999)  # meta block size
    (tmp_path / "meta.btf").write_bytes(bytes(bad))
    with pytest.raises(CorruptFileError, match="meta block"):
        DFMFSource(tmp_path / "meta.btf")


def test_btf_unequal_light_lists_and_colour_model(tmp_path, tiny_source):
    data = bytearray(_btf_bytes(tmp_path, tiny_source))
    meta_end = 10 + struct.unpack("<I", data[10:14])[0]
    # view 1's first light direction, after view 0's record (8 + 4 + 11 * 8 bytes)
    first_light_v1 = meta_end + 4 + (8 + 4 + 88) + 8 + 4
    bad = bytearray(data)
    bad[first_light_v1 : first_light_v1 + 4] = struct.pack("<f", 0.3)
    (tmp_path / "lights.btf").write_bytes(bytes(bad))
    with pytest.raises(FormatError, match="view 1 .* light list different"):
        DFMFSource(tmp_path / "lights.btf")
    model_at = meta_end + 4 + 6 * (8 + 4 + 88) + 8 + 4 + 4
    bad = bytearray(data)
    bad[model_at : model_at + 4] = struct.pack("<i", 7)
    (tmp_path / "model.btf").write_bytes(bytes(bad))
    with pytest.raises(FormatError, match="colour model 7 .* not supported"):
        DFMFSource(tmp_path / "model.btf")


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(cut=st.integers(0, 10_000), flips=st.lists(st.tuples(st.integers(0, 10_000), st.integers(1, 255)), max_size=4))
def test_btf_fuzz_never_crashes(tmp_path_factory, tiny_source, cut, flips):
    """Random truncations and byte flips give a FormatError or a valid, finite source - never anything else."""
    d = tmp_path_factory.mktemp("fuzz")
    data = bytearray(_btf_bytes(d, tiny_source))
    for pos, x in flips:
        data[pos % len(data)] ^= x
    data = data[: len(data) - cut % len(data)]
    (d / "f.btf").write_bytes(bytes(data))
    try:
        src = DFMFSource(d / "f.btf")
    except FormatError:
        return
    try:
        blk = src.read_texels(0, src.meta.height, 0, src.meta.width)
    except (FormatError, ValueError):
        return
    assert np.isfinite(blk).all() and (blk >= 0).all()


def test_detection_by_signature_never_probes_decompressors(tmp_path):
    """A large file of zeros is not mistaken for a tar (tarfile's probing would scan it all)."""
    p = tmp_path / "zeros.bin"
    with open(p, "wb") as f:
        f.truncate(64 * 2**20)
    with pytest.raises(FormatError, match="unrecognised BTF file"):
        open_source(p)
    import tarfile

    with tarfile.open(tmp_path / "t.tar", "w") as t:
        t.add(p, "zeros.bin")
    with pytest.raises(FormatError, match="no member is named like"):
        open_source(tmp_path / "t.tar")


def test_archive_caps_apply_before_decoding(tmp_path, tiny_source):
    from sparsebtf.formats.images import ImageSetSource, Limits

    z = write(tiny_source, tmp_path / "a.zip")
    with pytest.raises(FormatError, match="members exceed the limit of 10"):
        ImageSetSource(z, Limits(max_members=10))
    with pytest.raises(FormatError, match="decompress to .* over the limit of 1000"):
        ImageSetSource(z, Limits(max_total_bytes=1000))
    with pytest.raises(FormatError, match="EXR image of 9 x 7 pixels exceeds the limit of 50"):
        ImageSetSource(z, Limits(max_image_pixels=50))
