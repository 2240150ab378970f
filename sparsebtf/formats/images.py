"""Sets of angular images in a directory, ``.zip`` or ``.tar``, named as UBO2003/UTIA do.

Names: ``tl{theta_l}_pl{phi_l}_tv{theta_v}_pv{phi_v}.{exr,png,jpg}`` in degrees (decimals
allowed, ``_`` or space separators). EXR goes through the OpenEXR library (half or float RGB);
8-bit images are read as sRGB and linearised. Archive members are never extracted by name:
absolute paths and ``..`` are rejected, and member count, decompressed bytes and image size are
capped before anything is decoded.
"""

from __future__ import annotations

import io
import lzma
import re
import shutil
import struct
import tarfile
import tempfile
import zipfile
import zlib
from dataclasses import dataclass
from pathlib import Path, PurePosixPath

import numpy as np

from ..btf import BTFMeta, Source, check_samples
from ..directions import DirectionSet, from_file
from ..errors import CorruptFileError, FormatError, InvalidDataError

NAME_RE = re.compile(
    r"tl[ _]?(?P<tl>-?\d+(?:\.\d+)?)[ _]+pl[ _]?(?P<pl>-?\d+(?:\.\d+)?)[ _]+"
    r"tv[ _]?(?P<tv>-?\d+(?:\.\d+)?)[ _]+pv[ _]?(?P<pv>-?\d+(?:\.\d+)?)\.(?P<ext>exr|png|jpe?g)$",
    re.IGNORECASE,
)
EXTENSIONS = (".exr", ".png", ".jpg", ".jpeg")


@dataclass(frozen=True)
class Limits:
    """Caps applied before decoding (the service tightens them for uploads)."""

    max_members: int = 200_000
    max_total_bytes: int = 64 * 2**30
    max_image_pixels: int = 8192 * 8192

    @property
    def max_member_bytes(self) -> int:
        """The largest image file worth reading: four float32 channels of the largest image, plus
        1 MiB of header; a bigger member is refused before a byte of it is inflated."""
        return self.max_image_pixels * 16 + 2**20


#: Zip compression methods Python can inflate: stored, deflate, bzip2, lzma.
ZIP_METHODS = {
    zipfile.ZIP_STORED: "stored",
    zipfile.ZIP_DEFLATED: "deflate",
    zipfile.ZIP_BZIP2: "bzip2",
    zipfile.ZIP_LZMA: "lzma",
}
#: What inflating a damaged member can raise (each becomes a CorruptFileError naming the member).
#: What zipfile, tarfile and the decompressors raise on damaged or unsupported input (zipfile
#: refuses a "version needed" past its own with NotImplementedError; struct errors on short records).
MEMBER_ERRORS = (
    zipfile.BadZipFile,
    zlib.error,
    EOFError,
    OSError,
    tarfile.TarError,
    lzma.LZMAError,
    ValueError,
    NotImplementedError,
    OverflowError,
    struct.error,
)


ZIP_SIGNATURES = (b"PK\x03\x04", b"PK\x05\x06")


def is_archive(head: bytes) -> bool:
    """Zip or (uncompressed, POSIX/GNU) tar by signature: the local-file or end-of-directory
    record of a zip at byte 0, or ``ustar`` at byte 257 of a tar. Never probes decompressors,
    which on a large file of the wrong kind can take minutes.

    >>> is_archive(b"PK\\x03\\x04" + bytes(300)), is_archive(bytes(300))
    (True, False)
    """
    return head[:4] in ZIP_SIGNATURES or head[257:262] == b"ustar"


def _head(path: Path) -> bytes:
    with open(path, "rb") as f:
        return f.read(512)


def srgb_to_linear(v: np.ndarray) -> np.ndarray:
    """The sRGB transfer function undone (8-bit images are sRGB; samples are linear).

    >>> srgb_to_linear(np.array([0.0, 1.0], np.float32))
    array([0., 1.], dtype=float32)
    """
    v = np.asarray(v, dtype=np.float32)
    return np.where(v <= 0.04045, v / 12.92, ((v + 0.055) / 1.055) ** 2.4).astype(np.float32)


def linear_to_srgb(v: np.ndarray) -> np.ndarray:
    """The sRGB transfer function (for previews).

    >>> float(linear_to_srgb(srgb_to_linear(np.array([0.5])))[0]).__round__(6)
    0.5
    """
    v = np.clip(np.asarray(v, dtype=np.float32), 0, 1)
    return np.where(v <= 0.0031308, 12.92 * v, 1.055 * v ** (1 / 2.4) - 0.055).astype(np.float32)


def _norm_phi(p: float) -> float:
    """phi in (-180, 180], bit for bit when it already is (the modulo would round it)."""
    if -180.0 < p <= 180.0:
        return p
    p = (p + 180.0) % 360.0 - 180.0
    return 180.0 if p == -180.0 else p


class _Container:
    """Uniform access to the members of a directory, zip or tar."""

    def __init__(self, path: Path, limits: Limits):
        self.path, self.limits = path, limits
        self._zip = self._tar = None
        try:
            self._open_and_check(path, limits)
        except BaseException:
            self.close()
            raise

    def _open_and_check(self, path: Path, limits: Limits) -> None:
        if path.is_dir():
            names = sorted(str(p.relative_to(path)) for p in path.rglob("*") if p.is_file())
            sizes = {n: (path / n).stat().st_size for n in names}
        elif not is_archive(head := _head(path)):
            raise FormatError(f"{path}: neither a directory nor a zip or tar archive of images")
        elif head[:2] == b"PK":
            try:
                self._zip = zipfile.ZipFile(path)
            except MEMBER_ERRORS as err:
                raise CorruptFileError(f"{path}: broken or unsupported zip archive ({err})") from err
            infos = [i for i in self._zip.infolist() if not i.is_dir()]
            for i in infos:
                if i.compress_type not in ZIP_METHODS:
                    raise FormatError(
                        f"{path}: member {i.filename!r} uses compression method {i.compress_type} "
                        f"(readable: {', '.join(ZIP_METHODS.values())})"
                    )
                if i.flag_bits & 0x1:
                    raise FormatError(f"{path}: member {i.filename!r} is encrypted")
            names = [i.filename for i in infos]
            sizes = {i.filename: i.file_size for i in infos}
        else:
            try:
                self._tar = tarfile.open(path, "r:")
                members = [m for m in self._tar.getmembers() if not m.isdir()]
            except MEMBER_ERRORS as err:
                raise CorruptFileError(f"{path}: broken tar archive ({err})") from err
            end = path.stat().st_size
            for m in members:
                if not m.isfile():
                    kind = "a symbolic link" if m.issym() else "a hard link" if m.islnk() else "not a regular file"
                    raise FormatError(f"{path}: member {m.name!r} is {kind}; only regular files are read")
                if m.offset_data + m.size > end:
                    raise CorruptFileError(
                        f"{path}: member {m.name!r} is truncated: its {m.size} bytes from byte offset "
                        f"{m.offset_data} run past the end of the file ({end} bytes)"
                    )
            names = [m.name for m in members]
            sizes = {m.name: m.size for m in members}
        if len(names) > limits.max_members:
            raise FormatError(f"{path}: {len(names)} members exceed the limit of {limits.max_members}")
        if len(set(names)) != len(names):
            dup = next(n for i, n in enumerate(names) if n in names[:i])
            raise FormatError(f"{path}: member {dup!r} appears twice (a later copy would shadow the first)")
        big = [n for n in names if sizes[n] > limits.max_member_bytes]
        if big:
            raise FormatError(
                f"{path}: member {big[0]!r} inflates to {sizes[big[0]]} bytes, over the "
                f"{limits.max_member_bytes} an image of at most {limits.max_image_pixels} pixels needs"
            )
        for n in names:
            pp = PurePosixPath(n.replace("\\", "/"))
            if pp.is_absolute() or ".." in pp.parts:
                raise FormatError(f"{path}: member {n!r} has an absolute or parent-relative path")
        total = sum(sizes.values())
        if total > limits.max_total_bytes:
            raise FormatError(
                f"{path}: members decompress to {total} bytes, over the limit of {limits.max_total_bytes}"
            )
        self.names = names

    def read(self, name: str) -> bytes:
        """A member's bytes (at most :attr:`Limits.max_member_bytes`, checked when opened); a
        damaged member (bad CRC, corrupt deflate stream, truncated) is a CorruptFileError."""
        try:
            if self._zip is not None:
                return self._zip.read(name)
            if self._tar is not None:
                f = self._tar.extractfile(name)
                assert f is not None
                return f.read()
            return (self.path / name).read_bytes()
        except MEMBER_ERRORS as err:
            raise CorruptFileError(f"{self.path}: member {name!r} is damaged ({type(err).__name__}: {err})") from err

    def verify(self) -> None:
        """Read every member through once, in bounded chunks: CRC and stream errors now, not in
        the middle of a job."""
        if self._zip is None and self._tar is None:
            return
        for name in self.names:
            try:
                with self._open(name) as f:
                    while f.read(1 << 20):
                        pass
            except MEMBER_ERRORS as err:
                raise CorruptFileError(
                    f"{self.path}: member {name!r} is damaged ({type(err).__name__}: {err})"
                ) from err

    def local_file(self, name: str) -> tuple[str, tempfile.TemporaryDirectory | None]:
        """A path the OpenEXR library can open (it reads files only): the file, or a temp copy."""
        if self._zip is None and self._tar is None:
            return str(self.path / name), None
        tmp = tempfile.TemporaryDirectory(prefix="sbtf-exr-")
        p = Path(tmp.name) / "member.exr"
        try:  # streamed in chunks: a large member never sits in memory whole
            with self._open(name) as src, open(p, "wb") as dst:
                shutil.copyfileobj(src, dst, 1 << 20)
        except MEMBER_ERRORS as err:
            tmp.cleanup()
            raise CorruptFileError(f"{self.path}: member {name!r} is damaged ({type(err).__name__}: {err})") from err
        return str(p), tmp

    def _open(self, name: str):
        """A binary file object over an archive member."""
        if self._zip is not None:
            return self._zip.open(name)
        f = self._tar.extractfile(name)
        assert f is not None
        return f

    def close(self) -> None:
        if self._zip is not None:
            self._zip.close()
        if self._tar is not None:
            self._tar.close()


def read_exr(path: str, where: str, limits: Limits) -> np.ndarray:
    """One EXR image through the OpenEXR library as (H, W, 3) float32 linear RGB, its size checked
    against ``limits``; ``where`` names it in errors.

    >>> write_exr(tmp / "a.exr", np.full((2, 3, 3), 0.5, np.float32))
    >>> read_exr(str(tmp / "a.exr"), "a.exr", Limits()).shape
    (2, 3, 3)
    """
    import OpenEXR

    try:
        head = OpenEXR.File(path, header_only=True).header()
        lo, hi = head["dataWindow"]
        w, h = int(hi[0] - lo[0] + 1), int(hi[1] - lo[1] + 1)
        if w * h > limits.max_image_pixels:
            raise FormatError(f"{where}: EXR image of {w} x {h} pixels exceeds the limit of {limits.max_image_pixels}")
        channels = OpenEXR.File(path, separate_channels=True).channels()
    except FormatError:
        raise
    except Exception as err:  # the binding raises plain RuntimeError/OSError on bad files
        # the binding's message names the file it opened: maybe a temporary copy, never shown
        raise CorruptFileError(f"{where}: unreadable EXR ({str(err).replace(path, 'the image')})") from err
    if not all(c in channels for c in "RGB"):
        if "Y" in channels:
            y = channels["Y"].pixels
            return np.repeat(y[..., None], 3, axis=2).astype(np.float32)
        raise FormatError(f"{where}: EXR has channels {sorted(channels)}, expected R, G, B")
    return np.stack([channels[c].pixels for c in "RGB"], axis=-1).astype(np.float32)


def read_8bit(data: bytes, where: str, limits: Limits) -> np.ndarray:
    """One 8-bit image (PNG, JPEG) from its bytes as (H, W, 3) float32 linear RGB, its size checked
    against ``limits``.

    >>> write_png(tmp / "a.png", np.full((2, 3, 3), 0.5, np.float32), exposure=1.0)
    >>> read_8bit((tmp / "a.png").read_bytes(), "a.png", Limits()).shape
    (2, 3, 3)
    """
    from PIL import Image

    try:
        with Image.open(io.BytesIO(data)) as im:
            if im.width * im.height > limits.max_image_pixels:
                raise FormatError(
                    f"{where}: image of {im.width} x {im.height} exceeds the limit of {limits.max_image_pixels} pixels"
                )
            arr = np.asarray(im.convert("RGB"), dtype=np.float32) / 255.0
    except FormatError:
        raise
    except Exception as err:
        raise CorruptFileError(f"{where}: unreadable image ({err})") from err
    return srgb_to_linear(arr)


class ImageSetSource:
    """Reader over an image set; ``read_texels`` uses an angular-major scratch copy built once.

    >>> src = ImageSetSource(write_image_set(tiny, tmp / "imgs"))
    >>> src.meta.n_light, src.angular_image(3, 0).shape
    (4, (6, 6, 3))
    """

    def __init__(self, path: str | Path, limits: Limits = Limits()):
        self.path = Path(path)
        self.name = str(self.path)
        self.limits = limits
        self._c = _Container(self.path, limits)
        try:
            self._index()
        except BaseException:
            self._c.close()
            raise

    def _index(self) -> None:
        """Directions from the member names, the (light, view) grid of files, the first image."""
        entries: dict[tuple, str] = {}
        for n in self._c.names:
            m = NAME_RE.search(PurePosixPath(n).name)
            if not m:
                continue
            key = (float(m["tl"]), _norm_phi(float(m["pl"])), float(m["tv"]), _norm_phi(float(m["pv"])))
            if key in entries:
                raise FormatError(f"{self.path}: duplicated angular image {key} ({entries[key]!r} and {n!r})")
            entries[key] = n
        if not entries:
            raise FormatError(
                f"{self.path}: no member is named like tl{{theta}}_pl{{phi}}_tv{{theta}}_pv{{phi}}.exr|png|jpg"
            )
        light = self._directions({(k[0], k[1]) for k in entries}, "light", str(self.path))
        view = self._directions({(k[2], k[3]) for k in entries}, "view", str(self.path))
        cells = {(light.index_of(tl, pl), view.index_of(tv, pv)): n for (tl, pl, tv, pv), n in entries.items()}
        L, V = len(light), len(view)
        if L * V != len(cells):  # checked before any L x V structure exists: names cannot size one
            # the first hole, in at most len(cells) + 1 probes (each probe before it hits a cell)
            l, v = next((l, v) for l in range(L) for v in range(V) if (l, v) not in cells)
            raise FormatError(
                f"{self.path}: {L * V - len(cells)} angular images missing, first: light {l} "
                f"(theta {light.theta_deg[l]}, phi {light.phi_deg[l]}), view {v} "
                f"(theta {view.theta_deg[v]}, phi {view.phi_deg[v]})"
            )
        self._files = np.empty((L, V), dtype=object)
        for (li, vi), n in cells.items():
            self._files[li, vi] = n
        first = self._load(0, 0)
        self.meta = BTFMeta(first.shape[0], first.shape[1], light, view, {"format": "images"})
        self._scratch: tempfile.TemporaryDirectory | None = None

    @staticmethod
    def _directions(pairs: set, what: str, where: str) -> DirectionSet:
        ordered = sorted(pairs, key=lambda tp: (tp[0], tp[1] % 360.0))
        return from_file(f"images-{what}", np.array([p[0] for p in ordered]), np.array([p[1] for p in ordered]), where)

    def verify(self) -> None:
        """Read every member once (CRC, stream and truncation errors now, not during a job)."""
        self._c.verify()

    def _load(self, light: int, view: int) -> np.ndarray:
        name = self._files[light, view]
        where = f"{self.path}:{name}"
        if name.lower().endswith(".exr"):
            local, tmp = self._c.local_file(name)
            try:
                img = read_exr(local, where, self.limits)
            finally:
                if tmp is not None:
                    tmp.cleanup()
        else:
            img = read_8bit(self._c.read(name), where, self.limits)
        if hasattr(self, "meta") and img.shape[:2] != (self.meta.height, self.meta.width):
            raise InvalidDataError(
                f"{where}: image is {img.shape[1]} x {img.shape[0]} but the first image is "
                f"{self.meta.width} x {self.meta.height}"
            )
        check_samples(img, where, light=light, view=view)
        return img

    def angular_image(self, light: int, view: int) -> np.ndarray:
        return self._load(light, view)

    def _scratch_path(self) -> Path:
        if self._scratch is None:
            self._scratch = tempfile.TemporaryDirectory(prefix="sbtf-images-")
            m = self.meta
            p = Path(self._scratch.name) / "angular.npy"
            mm = np.lib.format.open_memmap(p, "w+", np.float32, (m.n_light, m.n_view, m.height, m.width, 3))
            for l in range(m.n_light):
                for v in range(m.n_view):
                    mm[l, v] = self._load(l, v)
                mm.flush()
            del mm
        return Path(self._scratch.name) / "angular.npy"

    def read_texels(self, y0: int, y1: int, x0: int, x1: int) -> np.ndarray:
        mm = np.load(self._scratch_path(), mmap_mode="r")
        try:
            block = np.array(mm[:, :, y0:y1, x0:x1, :])
        finally:
            del mm
        return block.transpose(2, 3, 0, 1, 4)

    def close(self) -> None:
        self._c.close()
        if self._scratch is not None:
            self._scratch.cleanup()


def image_name(meta: BTFMeta, light: int, view: int, ext: str) -> str:
    """The member name of one angular image in an image set: its directions in degrees, as many
    digits as read back exactly (so 123.4561 and 123.4564 are two names, and 1e-05 is 0.00001).

    >>> image_name(tiny.meta, 1, 0, "exr")
    'tl40_pl0_tv0_pv0.exr'
    """

    def f(x: float) -> str:  # the shortest digits that read back as x: names never collide, no exponent
        return np.format_float_positional(x, trim="-")

    return (
        f"tl{f(meta.light.theta_deg[light])}_pl{f(meta.light.phi_deg[light])}_"
        f"tv{f(meta.view.theta_deg[view])}_pv{f(meta.view.phi_deg[view])}.{ext}"
    )


def write_exr(path: str | Path, rgb: np.ndarray, half: bool = False) -> None:
    """An RGB EXR (ZIP-compressed scanlines) through the OpenEXR library.

    >>> write_exr(tmp / "img.exr", np.zeros((4, 5, 3), np.float32), half=True)
    >>> (tmp / "img.exr").read_bytes()[:4]
    b'v/1\\x01'
    """
    import OpenEXR

    dt = np.float16 if half else np.float32
    rgb = np.asarray(rgb)
    chans = {c: np.ascontiguousarray(rgb[..., i], dtype=dt) for i, c in enumerate("RGB")}
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    OpenEXR.File(header, chans).write(str(path))


def tonemap_png(rgb: np.ndarray, exposure: float | None = None) -> np.ndarray:
    """8-bit sRGB preview: exposure puts the 99th percentile at 1 unless given.

    >>> tonemap_png(np.full((1, 2, 3), 0.5, np.float32), exposure=1.0)[0, 0].tolist()
    [188, 188, 188]
    """
    rgb = np.asarray(rgb, dtype=np.float32)
    if exposure is None:
        p = float(np.percentile(rgb, 99)) if rgb.size else 1.0
        exposure = 1.0 / p if p > 0 else 1.0
    return (linear_to_srgb(rgb * exposure) * 255 + 0.5).astype(np.uint8)


def write_png(path: str | Path, rgb: np.ndarray, exposure: float | None = None) -> None:
    """An 8-bit sRGB preview PNG of linear RGB (:func:`tonemap_png`).

    >>> write_png(tmp / "p.png", np.ones((2, 2, 3), np.float32))
    >>> (tmp / "p.png").read_bytes()[:4]
    b'\\x89PNG'
    """
    from PIL import Image

    Image.fromarray(tonemap_png(rgb, exposure)).save(str(path))


def write_gray_png(path: str | Path, img: np.ndarray) -> None:
    """8-bit preview of one signed channel: the 1st..99th percentiles stretched to 0..255.

    >>> write_gray_png(tmp / "g.png", np.array([[-1.0, 1.0]]))
    >>> (tmp / "g.png").read_bytes()[:4]
    b'\\x89PNG'
    """
    from PIL import Image

    lo, hi = np.percentile(img, [1, 99]) if img.size else (0.0, 1.0)
    scaled = np.clip((np.asarray(img, np.float64) - lo) / (hi - lo if hi > lo else 1.0), 0, 1)
    Image.fromarray((scaled * 255 + 0.5).astype(np.uint8)).save(str(path))


def write_image_set(source: Source, out: str | Path, ext: str = "exr", half: bool = False, progress=None) -> Path:
    """Write every angular image of ``source`` into a directory, ``.zip`` or ``.tar``.

    >>> out = write_image_set(tiny, tmp / "set.zip")
    >>> ImageSetSource(out).meta.n_light
    4
    """
    out = Path(out)
    m = source.meta
    total = m.n_light * m.n_view
    with tempfile.TemporaryDirectory(prefix="sbtf-write-") as tmp:
        target = out if out.suffix.lower() not in (".zip", ".tar") else Path(tmp)
        target.mkdir(parents=True, exist_ok=True)
        names = []
        for l in range(m.n_light):
            for v in range(m.n_view):
                name = image_name(m, l, v, ext)
                img = source.angular_image(l, v)
                if ext == "exr":
                    write_exr(target / name, img, half)
                else:
                    write_png(target / name, img, exposure=1.0)
                names.append(name)
                if progress:
                    progress(len(names), total)
        if out.suffix.lower() == ".zip":
            with zipfile.ZipFile(out, "w", zipfile.ZIP_STORED) as z:
                for n in names:
                    z.write(target / n, n)
        elif out.suffix.lower() == ".tar":
            with tarfile.open(out, "w") as t:
                for n in names:
                    t.add(target / n, n)
    return out
