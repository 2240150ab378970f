"""Checking a finished upload: size, checksum, then the format's header (BTF or ensemble)."""

from __future__ import annotations

import hashlib
import json
import logging
from pathlib import Path

from sparsebtf.errors import SparseBTFError

from .config import Settings
from .paths import Layout
from .problems import CHECKSUM_MISMATCH, SIZE_MISMATCH, UNREADABLE_FILE, Problem, library_type
from .schemas import UploadOut, upload_out
from .store import TenantStore

log = logging.getLogger("sparsebtf.service")


def validate_btf(settings: Settings, path: Path) -> tuple[str, dict]:
    """The format name and the metadata a job needs, from the header alone."""
    from sparsebtf.formats import detect, images

    fmt = detect(path)
    if fmt.name == "images":
        src = images.ImageSetSource(
            path, images.Limits(settings.max_members, settings.max_unpacked_bytes, settings.max_image_pixels)
        )
        src.verify()
    else:
        src = fmt.reader(path)
    m = src.meta
    src.close()
    return fmt.name, {
        "height": m.height,
        "width": m.width,
        "lights": m.n_light,
        "views": m.n_view,
        "light_set": m.light.name,
        "view_set": m.view.name,
    }


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def finalize(settings: Settings, layout: Layout, db: TenantStore, u: dict) -> UploadOut:
    """Check size and checksum, detect and validate the format: 'ready', or 'invalid' and a 4xx
    problem whose detail names the upload by its filename, never by a server path."""
    uid = u["id"]
    path = layout.upload_data(uid)
    size = path.stat().st_size
    if u["size"] is not None and size != u["size"]:
        db.update_upload(uid, state="invalid", error=f"received {size} bytes, declared {u['size']}")
        raise Problem(SIZE_MISMATCH, f"received {size} bytes, declared {u['size']}")
    if u["sha256"] and (digest := _sha256(path)) != u["sha256"]:
        db.update_upload(uid, state="invalid", error="SHA-256 mismatch")
        raise Problem(CHECKSUM_MISMATCH, f"SHA-256 of the received bytes is {digest}, declared {u['sha256']}")
    try:
        if layout.upload_kind(uid).read_text() == "ensemble":
            from sparsebtf.ensemble import load_ensembles

            ens = load_ensembles(path)
            fmt, meta = "ensemble", {c: {"k": e.k, "dims": list(e.dims)} for c, e in ens.items()}
        else:
            fmt, meta = validate_btf(settings, path)
    except SparseBTFError as err:
        detail = str(err).replace(str(path), u["filename"] or "upload")
        db.update_upload(uid, state="invalid", error=detail)
        raise Problem(library_type(err), detail) from err
    except Exception as err:  # a parser fault on untrusted bytes: the file is refused, the fault logged
        log.error("upload %s: the format check failed", uid, exc_info=err)
        detail = (
            f"the file could not be read ({type(err).__name__} in its format check; the service log has the details)"
        )
        db.update_upload(uid, state="invalid", error=detail)
        raise Problem(UNREADABLE_FILE, detail) from err
    db.update_upload(uid, state="ready", format=fmt, meta=json.dumps(meta))
    return upload_out(db.upload(uid))
