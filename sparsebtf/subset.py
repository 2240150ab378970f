"""Leave out what a scene does not need: a pruned archive for given directions and a texel rectangle.

A scene file (JSON)::

    {"rect": [x, y, w, h],                       # texels a renderer will use (default: all)
     "interp": "gaussian",                       # interpolation the renderer will ask for
     "lights": [[theta, phi], ...],              # directions in degrees, and/or
     "light_indices": [i, ...],                  # sampled directions by index
     "views": [[theta, phi], ...], "view_indices": [j, ...]}

The subset keeps the patches covering ``rect`` and the U3/U4 rows (and any normalisation) of the
listed directions and of their interpolation neighbours; everything is copied byte for byte, so decoding the scene's
directions from the subset gives bit-identical results to the full archive.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from .archive import CHANNELS, Archive, write_sections
from .errors import ParameterError


def _rows(ds, pairs, indices, interp: str) -> set[int]:
    rows = {int(i) for i in indices}
    if rows and (min(rows) < 0 or max(rows) >= len(ds)):
        raise ParameterError(f"scene names direction index {max(rows)} of a set of {len(ds)}")
    for theta, phi in pairs:
        idx, _ = ds.weights(float(theta), float(phi), interp)
        rows |= {int(i) for i in idx[0]}
    return rows


def subset(archive: str | Path, scene: dict, out: str | Path) -> Path:
    arc = Archive(archive)
    if arc.subset:
        raise ParameterError(f"{archive} is already a subset; subset the full archive")
    m, P = arc.meta, arc.patch
    interp = scene.get("interp", "gaussian")
    lights = sorted(_rows(m.light, scene.get("lights", []), scene.get("light_indices", []), interp))
    views = sorted(_rows(m.view, scene.get("views", []), scene.get("view_indices", []), interp))
    if not lights or not views:
        raise ParameterError("the scene names no light or no view direction")
    x, y, w, h = scene.get("rect", [0, 0, m.width, m.height])
    if not (0 <= x and 0 <= y and w > 0 and h > 0 and x + w <= m.width and y + h <= m.height):
        raise ParameterError(f"scene rect {[x, y, w, h]} is outside the {m.width} x {m.height} texture")
    py0, px0, py1, px1 = y // P, x // P, -(-(y + h) // P), -(-(x + w) // P)
    ids = (np.arange(py0, py1)[:, None] * arc.cols + np.arange(px0, px1)[None, :]).reshape(-1)
    lb = int(arc.header["location_bytes"])
    blobs = []
    for c in CHANNELS:
        blobs += [(f"{c}.U1", arc.raw(f"{c}.U1")), (f"{c}.U2", arc.raw(f"{c}.U2")),
                  (f"{c}.U3", arc.raw(f"{c}.U3")[:, lights]), (f"{c}.U4", arc.raw(f"{c}.U4")[:, views])]
        st, cnt = arc.starts[c], arc.counts[c]
        take = np.concatenate([np.arange(st[p], st[p] + cnt[p]) for p in ids]).astype(np.int64)
        blobs += [(f"{c}.dictionary", arc.raw(f"{c}.dictionary")[ids]),
                  (f"{c}.count", arc.raw(f"{c}.count")[ids]),
                  (f"{c}.locations", arc.raw(f"{c}.locations").reshape(-1, lb)[take].reshape(-1)),
                  (f"{c}.values", arc.raw(f"{c}.values")[take]),
                  (f"{c}.scale", arc.raw(f"{c}.scale")[ids])]
    if arc.normalisation() is not None:  # only the kept (light, view) pairs' mean and std
        blobs.append(("normalisation", np.ascontiguousarray(arc.raw("normalisation")[:, :, lights][:, :, :, views])))
    header = {k: v for k, v in arc.header.items() if k not in ("sections", "format", "version", "channels")}
    header["subset"] = {"patch_origin": [py0, px0], "patch_grid": [py1 - py0, px1 - px0],
                        "light_rows": lights, "view_rows": views, "scene": scene}
    return write_sections(out, header, blobs)


def load_scene(path: str | Path) -> dict:
    try:
        return json.loads(Path(path).read_text())
    except (OSError, ValueError) as err:
        raise ParameterError(f"{path}: not a readable scene JSON ({err})") from err
