"""Leave out what a scene does not need: a pruned archive for given directions and a texel rectangle.

A scene file (JSON)::

    {"rect": [x, y, w, h],                       # texels a renderer will use (default: all)
     "interp": "gaussian",                       # interpolation the renderer will ask for
     "lights": [[theta, phi], ...],              # directions in degrees, and/or
     "light_indices": [i, ...],                  # sampled directions by index
     "views": [[theta, phi], ...], "view_indices": [j, ...]}

The subset keeps the patches covering ``rect`` and the U3/U4 rows (and any normalisation) of the
listed directions and of their interpolation neighbours. The coefficients are copied byte for
byte and the kept rows of the dictionary columns are coded again at their steps (the same
values), so decoding the scene's directions from the subset gives bit-identical results to the
full archive. With a border filter
(:mod:`sparsebtf.deblock`) it also keeps the neighbouring patches the filter reads where ``rect``
comes within the filter's depth of its patches' outer edge; they decode as context only (the
subset's area is the scene's patches, ``scene_patch_origin`` and ``scene_patch_grid``).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from .archive import CHANNELS, Archive, column_blobs, header_fields, write_sections
from .coding import Coded, take
from .decode import check_rect
from .directions import INTERPOLATIONS, check_angles
from .errors import ParameterError

SCENE_KEYS = ("rect", "interp", "lights", "light_indices", "views", "view_indices")
MAX_SCENE_DIRECTIONS = 100_000


def check_scene(scene: object) -> dict:
    """A scene's keys, types and angles checked (the CLI's file and the HTTP body alike); the
    rectangle and indices are checked against the archive by :func:`subset`.

    >>> check_scene({"rect": [0, 0, 8, 8], "light_indices": [1], "view_indices": [0]})["interp"]
    'gaussian'
    >>> check_scene({"rect": [0, 0, 8]})
    Traceback (most recent call last):
    ...
    sparsebtf.errors.ParameterError: scene rect = [0, 0, 8]: expected [x, y, w, h] (four integers)
    """
    if not isinstance(scene, dict):
        raise ParameterError(f"a scene is a JSON object, not {type(scene).__name__}")
    unknown = sorted(set(scene) - set(SCENE_KEYS))
    if unknown:
        raise ParameterError(f"scene {unknown[0]}: unknown key (keys: {', '.join(SCENE_KEYS)})")
    out = dict(scene)
    out["interp"] = scene.get("interp", "gaussian")
    if out["interp"] not in INTERPOLATIONS:
        raise ParameterError(f"scene interp = {out['interp']!r}: must be one of {', '.join(INTERPOLATIONS)}")
    if "rect" in scene and not _ints(scene["rect"], 4):
        raise ParameterError(f"scene rect = {scene['rect']!r}: expected [x, y, w, h] (four integers)")
    for key in ("light_indices", "view_indices"):
        if not _ints(scene.get(key, []), None):
            raise ParameterError(f"scene {key} = {scene[key]!r}: expected a list of integers")
    for key in ("lights", "views"):
        pairs = scene.get(key, [])
        ok = (
            isinstance(pairs, list)
            and len(pairs) <= MAX_SCENE_DIRECTIONS
            and all(
                isinstance(p, list)
                and len(p) == 2
                and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in p)
                for p in pairs
            )
        )
        if not ok:
            raise ParameterError(f"scene {key}: expected a list of [theta, phi] pairs in degrees")
        if pairs:
            a = np.asarray(pairs, dtype=np.float64)
            check_angles(a[:, 0], a[:, 1])
    return out


def _ints(v: object, n: int | None) -> bool:
    return (
        isinstance(v, list)
        and (n is None or len(v) == n)
        and len(v) <= MAX_SCENE_DIRECTIONS
        and all(isinstance(i, int) and not isinstance(i, bool) and abs(i) < 2**62 for i in v)
    )


def _rows(ds, pairs, indices, interp: str) -> set[int]:
    rows = {int(i) for i in indices}
    bad = [i for i in sorted(rows) if not 0 <= i < len(ds)]
    if bad:
        raise ParameterError(f"scene direction index {bad[0]}: outside 0..{len(ds) - 1}")
    for theta, phi in pairs:
        idx, _ = ds.weights(float(theta), float(phi), interp)
        rows |= {int(i) for i in idx[0]}
    return rows


def subset(archive: str | Path, scene: dict, out: str | Path) -> Path:
    """Write the part of ``archive`` that ``scene`` needs to ``out`` (see the module docstring).

    >>> from sparsebtf.archive import Archive
    >>> out = subset(tiny_archive(), {"rect": [0, 0, 3, 3], "light_indices": [1], "view_indices": [2]}, tmp / "s.sbtf")
    >>> Archive(out).subset["light_rows"], Archive(out).subset["patch_grid"]
    ([1], [1, 1])
    """
    from .decode import output_suffix

    scene = check_scene(scene)
    if output_suffix(archive) == ".btf":
        raise ParameterError(
            f"{Path(archive).name} is a DFMF .btf (the PCA codec's output); subset prunes .sbtf archives"
        )
    arc = Archive(archive)
    if arc.subset:
        raise ParameterError(f"{Path(archive).name} is already a subset; subset the full archive")
    m, P = arc.meta, arc.patch
    interp = scene["interp"]
    lights = sorted(_rows(m.light, scene.get("lights", []), scene.get("light_indices", []), interp))
    views = sorted(_rows(m.view, scene.get("views", []), scene.get("view_indices", []), interp))
    if not lights or not views:
        raise ParameterError("the scene names no light or no view direction")
    x, y, w, h = scene.get("rect", [0, 0, m.width, m.height])
    check_rect(m, y, y + h, x, x + w)
    py0, px0, py1, px1 = y // P, x // P, -(-(y + h) // P), -(-(x + w) // P)
    scene_grid = {"scene_patch_origin": [py0, px0], "scene_patch_grid": [py1 - py0, px1 - px0]}
    entry = arc.header.get("deblock")
    if entry:  # the border filter reads across the scene's outer borders: keep the patches it reads
        d = int(entry["depth"])
        py0, px0 = py0 - (py0 > 0 and y - py0 * P < d), px0 - (px0 > 0 and x - px0 * P < d)
        py1, px1 = py1 + (py1 < arc.rows and py1 * P - (y + h) < d), px1 + (px1 < arc.cols and px1 * P - (x + w) < d)
    ids = (np.arange(py0, py1)[:, None] * arc.cols + np.arange(px0, px1)[None, :]).reshape(-1)
    if arc.version < 3:
        raise ParameterError(
            f"{Path(archive).name} is a version {arc.version} archive (the seed's layout): compress it again "
            "with this sparsebtf to subset it"
        )
    blobs = []
    for c in CHANNELS:
        masks, cols, steps = arc.columns(c)
        cols[2], cols[3] = cols[2][:, lights], cols[3][:, views]  # rows are directions
        blobs += column_blobs(c, masks, cols, steps)
        part = take(Coded(*(arc.section(f"{c}.{name}") for name in ("order", "length", "prefix", "suffix"))), ids)
        blobs += [(name, arc.raw(name)) for name in (f"{c}.pairs", f"{c}.pair_count") if name in arc.header["sections"]]
        blobs += [
            (f"{c}.dictionary", arc.raw(f"{c}.dictionary")[ids]),
            (f"{c}.count", arc.raw(f"{c}.count")[ids]),
            (f"{c}.step", arc.raw(f"{c}.step")[ids]),
            (f"{c}.order", part.orders),
            (f"{c}.length", part.lengths),
            (f"{c}.prefix", part.prefix),
            (f"{c}.suffix", part.suffix),
        ]
    if arc.normalisation() is not None:  # only the kept (light, view) pairs' mean and std
        blobs.append(("normalisation", np.ascontiguousarray(arc.raw("normalisation")[:, :, lights][:, :, :, views])))
    if arc.base is not None:  # the base's rows of the kept (light, view) pairs, its weights of the kept patches' texels
        L, V = arc.dims[2:]
        ang = arc.raw("base.angular").reshape(L, V, -1)[lights][:, views]
        y1, x1 = min(m.height, py1 * P), min(m.width, px1 * P)
        blobs += [
            ("base.angular", np.ascontiguousarray(ang.reshape(len(lights) * len(views), -1))),
            ("base.spatial", np.ascontiguousarray(arc.raw("base.spatial")[py0 * P : y1, px0 * P : x1])),
        ]
    header = header_fields(arc.header)
    if arc.base is not None:
        header["base"] = dict(header["base"], origin=[py0 * P, px0 * P])
    header["subset"] = {
        "patch_origin": [py0, px0],
        "patch_grid": [py1 - py0, px1 - px0],
        **scene_grid,
        "light_rows": lights,
        "view_rows": views,
        "scene": scene,
    }
    return write_sections(out, header, blobs)


def load_scene(path: str | Path) -> dict:
    """A scene JSON file, checked by :func:`check_scene`.

    >>> _ = (tmp / "scene.json").write_text('{"rect": [0, 0, 3, 3], "lights": [[40, 0]]}')
    >>> load_scene(tmp / "scene.json")["interp"]
    'gaussian'
    """
    try:
        return check_scene(json.loads(Path(path).read_text()))
    except (OSError, ValueError, RecursionError) as err:
        if isinstance(err, ParameterError):
            raise
        raise ParameterError(f"{Path(path).name}: not a readable scene JSON ({err})") from err
