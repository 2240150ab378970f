"""The table of BTF formats: detection by signature, then by name; one reader and writer each."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from ..btf import Source
from ..errors import FormatError
from . import dfmf, images, npyfmt


@dataclass(frozen=True)
class Format:
    name: str
    extensions: tuple[str, ...]
    signature: bytes | None
    reader: Callable[..., Source]
    writer: Callable[..., Path]


FORMATS: tuple[Format, ...] = (
    Format("btf", (".btf",), b"!DFMF08FC", dfmf.DFMFSource, dfmf.write_dfmf),
    Format("npy", (".npy",), npyfmt.SIGNATURE, npyfmt.NpySource, npyfmt.write_npy),
    Format("images", (".zip", ".tar", ""), None, images.ImageSetSource, images.write_image_set),
)


def files_of(path: str | Path) -> list[Path]:
    """The files that reading or writing ``path`` touches: itself and, for a .npy, its sidecar.

    >>> [p.name for p in files_of("m.npy")], [p.name for p in files_of("m.btf")]
    (['m.npy', 'm.json'], ['m.btf'])
    """
    path = Path(path)
    return [path, npyfmt.sidecar_path(path)] if path.suffix.lower() == ".npy" else [path]


def detect(path: str | Path) -> Format:
    """The format of an existing file or directory: by signature bytes, else by name.

    >>> detect(write(tiny, tmp / "m.btf")).name, detect(write(tiny, tmp / "m.npy")).name
    ('btf', 'npy')
    """
    path = Path(path)
    if not path.exists():
        raise FormatError(f"{path}: no such file or directory")
    if path.is_dir():
        if (path / "meta.json").exists() and (path / "data.npy").exists():
            return Format("store", (), None, _open_store, _no_writer)
        return FORMATS[2]
    with open(path, "rb") as f:
        head = f.read(512)
    for fmt in FORMATS:
        if fmt.signature and head.startswith(fmt.signature):
            return fmt
    if images.is_archive(head):
        return FORMATS[2]
    raise FormatError(
        f"{path}: unrecognised BTF file (first bytes {head[:10]!r}); readable formats: "
        "UBO2014 .btf (DFMF), .npy (H x W x L x V x 3), directory/.zip/.tar of angular images"
    )


def _open_store(path: str | Path) -> Source:
    from ..store import BTFStore

    return BTFStore(path)


def _no_writer(*_: object, **__: object) -> Path:
    raise FormatError("a working store is written by ingest, not by convert")


def open_source(path: str | Path, **kwargs: object) -> Source:
    """Open any readable BTF lazily; ``kwargs`` go to the format's reader.

    >>> src = open_source(write(tiny, tmp / "m.npy"))
    >>> src.meta.height, src.meta.n_light, src.angular_image(0, 0).shape
    (6, 4, (6, 6, 3))
    """
    return detect(path).reader(path, **kwargs)


def format_for_output(path: str | Path) -> Format:
    """The format an output path names by its extension (no extension: a directory of images).

    >>> format_for_output("out.btf").name, format_for_output("images.zip").name
    ('btf', 'images')
    """
    p = Path(path)
    suffix = p.suffix.lower()
    for fmt in FORMATS:
        if suffix and suffix in fmt.extensions:
            return fmt
    if suffix == "":
        return FORMATS[2]
    raise FormatError(f"{p}: cannot tell the output format from the name; use .btf, .npy, .zip, .tar or a directory")


def write(source: Source, out: str | Path, **kwargs: object) -> Path:
    """Write ``source`` in the format named by ``out``'s extension (a directory = image set).

    >>> write(tiny, tmp / "m.btf").name
    'm.btf'
    """
    return format_for_output(out).writer(source, out, **kwargs)
