"""Hostile files: every malformed upload is refused with a SparseBTFError (a 4xx problem in the
service) that names the fault, never a crash; then a property-based fuzz of the validator over
mutated files of every format."""

import io
import struct
import tarfile
import tracemalloc
import zipfile
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from service.config import Settings
from service.validation import validate_btf
from sparsebtf.directions import ring_set
from sparsebtf.errors import FormatError, SparseBTFError
from sparsebtf.formats import open_source, write
from sparsebtf.formats.images import write_exr
from sparsebtf.synth import SynthSource

NAMES = [f"tl{t}_pl0_tv0_pv0.exr" for t in (0, 30)]


@pytest.fixture(scope="module")
def exr(tmp_path_factory):
    p = tmp_path_factory.mktemp("exr") / "a.exr"
    write_exr(p, np.full((4, 4, 3), 0.5, np.float32))
    return p.read_bytes()


def _zip(members: dict[str, bytes]) -> bytearray:
    b = io.BytesIO()
    with zipfile.ZipFile(b, "w", zipfile.ZIP_DEFLATED) as z:
        for n, data in members.items():
            z.writestr(n, data)
    return bytearray(b.getvalue())


def _tar(members: list[tarfile.TarInfo], data: bytes) -> bytes:
    b = io.BytesIO()
    with tarfile.open(fileobj=b, mode="w") as t:
        for ti in members:
            t.addfile(ti, io.BytesIO(data) if ti.isfile() else None)
    return b.getvalue()


def _npy(shape: str) -> bytes:
    hdr = f"{{'descr': '<f4', 'fortran_order': False, 'shape': {shape}, }}".ljust(117).encode() + b"\n"
    return b"\x93NUMPY\x01\x00" + struct.pack("<H", len(hdr)) + hdr


def _cases(exr: bytes) -> dict[str, tuple[bytes, str]]:
    good = _zip(dict.fromkeys(NAMES, exr))
    central_crc = bytearray(good)
    central_crc[good.find(b"PK\x01\x02") + 16] ^= 0xFF
    corrupt = bytearray(good)
    corrupt[60:62] = bytes(b ^ 0xFF for b in corrupt[60:62])
    version = bytearray(good)
    version[good.find(b"PK\x01\x02") + 6] = 106  # "version needed to extract" 10.6
    method = bytearray(good)
    method[good.find(b"PK\x01\x02") + 10] = 99
    method[good.find(b"PK\x03\x04") + 8] = 99
    regular = [tarfile.TarInfo(n) for n in NAMES]
    for ti in regular:
        ti.size = len(exr)
    link = tarfile.TarInfo(NAMES[1])
    link.type, link.linkname = tarfile.SYMTYPE, "/etc/passwd"
    hard = tarfile.TarInfo(NAMES[1])
    hard.type, hard.linkname = tarfile.LNKTYPE, NAMES[0]
    tar = _tar(regular, exr)
    return {
        "npy header that does not parse": (_npy("(3,,") + b" " * 8, "malformed header"),
        "npy negative dimension": (_npy("(-4, 4, 4, 4, 3)"), "negative dimension"),
        "npy shape product past int64": (_npy("(99999999999, 99999999999, 9999999, 151, 3)"), "too large"),
        "zip with a bad CRC": (bytes(central_crc), "Bad CRC-32"),
        "zip with a corrupt deflate stream": (bytes(corrupt), "is damaged"),
        "zip with an unknown method": (bytes(method), "compression method 99"),
        "zip needing version 10.6": (bytes(version), "zip file version 10.6"),
        "zip with a member twice": (bytes(_zip({NAMES[0]: exr, NAMES[1]: exr, "x/" + NAMES[0]: exr})), "duplicated"),
        "truncated tar": (tar[: 512 * 3 + 100], "tar"),
        "tar with a symbolic link": (_tar([regular[0], link], exr), "symbolic link"),
        "tar shadowed by a hard link": (_tar([regular[0], hard], exr), "is a hard link"),
        "image set of unrelated directions": (
            bytes(_zip({f"tl{i}_pl0_tv{i}_pv0.exr": exr for i in range(40)})),
            "missing",
        ),
    }


def test_each_hostile_file_is_refused_by_name(tmp_path, exr):
    cfg = Settings(data_dir=str(tmp_path / "data"))
    for what, (data, words) in _cases(exr).items():
        p = tmp_path / "upload.bin"
        p.write_bytes(data)
        with pytest.raises(SparseBTFError) as info:
            validate_btf(cfg, p)
        assert words in str(info.value), (what, str(info.value))
        assert "/tmp/sbtf-" not in str(info.value)  # no temporary server path


@pytest.fixture(scope="module")
def valid_files(tmp_path_factory, exr):
    """One small valid file per format: DFMF .btf, .npy (and its sidecar), zip and tar of EXR."""
    d = tmp_path_factory.mktemp("valid")
    src = SynthSource("leather", 4, ring_set("l", [0, 40], [1, 3]), seed=1)
    regular = [tarfile.TarInfo(n) for n in NAMES]
    for ti in regular:
        ti.size = len(exr)
    (d / "m.zip").write_bytes(bytes(_zip(dict.fromkeys(NAMES, exr))))
    (d / "m.tar").write_bytes(_tar(regular, exr))
    # paths, not bytes: Hypothesis prints its arguments when a case fails, and 70 kB of bytes
    # hid the failure behind a warning about the size of that text
    return {"btf": write(src, d / "m.btf"), "npy": write(src, d / "m.npy"), "zip": d / "m.zip", "tar": d / "m.tar"}


@settings(max_examples=120, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(
    fmt=st.sampled_from(["btf", "npy", "zip", "tar"]),
    edits=st.lists(st.tuples(st.floats(0, 1, exclude_max=True), st.integers(0, 255)), min_size=1, max_size=8),
    cut=st.one_of(st.none(), st.floats(0, 1)),
)
def test_fuzzed_uploads_are_accepted_or_refused_never_crash(tmp_path, valid_files, fmt, edits, cut):
    """Random byte edits and truncations of valid files: validation and a full read either work or
    raise a SparseBTFError (a 4xx), nothing else."""
    data = bytearray(Path(valid_files[fmt]).read_bytes())
    for where, value in edits:
        data[int(where * len(data))] = value
    if cut is not None:
        data = data[: int(cut * len(data))]
    p = tmp_path / f"fuzz.{fmt}"
    p.write_bytes(bytes(data))
    cfg = Settings(data_dir=str(tmp_path / "data"))
    tracemalloc.start()
    try:
        validate_btf(cfg, p)
        src = open_source(p)
        m = src.meta
        src.read_texels(0, m.height, 0, m.width)
        src.close()
    except SparseBTFError:
        pass
    finally:
        peak = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
    assert peak < 16 << 20, f"{peak / 2**20:.1f} MiB to check a {len(data)}-byte file"


def test_a_npy_header_length_is_checked_before_it_is_read(tmp_path, valid_files):
    """Version 2 of .npy declares its header's length in 4 bytes: numpy reads that many bytes
    before it checks anything, so a 3 kB file with its version byte set to 2 (found by the fuzz
    test above) made the check allocate 632 MB. The length is now checked against the file."""
    data = bytearray(Path(valid_files["npy"]).read_bytes())
    data[6] = 2
    p = tmp_path / "v2.npy"
    p.write_bytes(bytes(data))
    tracemalloc.start()
    try:
        with pytest.raises(
            FormatError, match=r"v2.npy: not a readable .npy file \(its header claims \d+ bytes, \d+ follow\)"
        ):
            validate_btf(Settings(data_dir=str(tmp_path / "data")), p)
    finally:
        peak = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
    assert peak < 1 << 20, f"{peak / 2**20:.1f} MiB"


def test_a_large_member_is_checked_in_bounded_memory(tmp_path, exr):
    """A valid image set whose second member carries 256 MiB of zeros after its image (honestly
    declared, under the member cap) is read through in chunks: the check's Python allocations
    peak far below the member's size."""
    p = tmp_path / "big.zip"
    with zipfile.ZipFile(p, "w", zipfile.ZIP_DEFLATED) as z:
        z.writestr(NAMES[0], exr)
        with z.open(NAMES[1], "w", force_zip64=True) as m:
            m.write(exr)
            block = bytes(1 << 24)
            for _ in range(16):
                m.write(block)
    assert p.stat().st_size < 2 << 20
    tracemalloc.start()
    try:
        fmt, meta = validate_btf(Settings(data_dir=str(tmp_path / "data")), p)
    finally:
        peak = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
    assert fmt == "images" and (meta["lights"], meta["views"]) == (2, 1)
    assert peak < 32 << 20, f"{peak / 2**20:.1f} MiB"
