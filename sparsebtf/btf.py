"""The BTF data model: texels (height x width) x light directions x view directions x RGB.

Every reader exposes a :class:`Source`: metadata plus lazy access by texel rectangle and by
angular image, so nothing ever needs the whole BTF in memory.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from .directions import DirectionSet
from .errors import InvalidDataError


@dataclass
class BTFMeta:
    """Shape and sampling of a BTF; ``extra`` keeps format-specific metadata (strings, scales)."""

    height: int
    width: int
    light: DirectionSet
    view: DirectionSet
    extra: dict = field(default_factory=dict)

    @property
    def n_light(self) -> int:
        return len(self.light)

    @property
    def n_view(self) -> int:
        return len(self.view)

    @property
    def n_samples(self) -> int:
        """Number of scalar samples (texels x lights x views x 3)."""
        return self.height * self.width * self.n_light * self.n_view * 3

    def to_dict(self) -> dict:
        """The metadata as JSON (what archives and stores keep).

        >>> from sparsebtf.directions import builtin
        >>> BTFMeta.from_dict(BTFMeta(4, 5, builtin("ubo2003"), builtin("ubo2003")).to_dict()).n_samples
        393660
        """
        return {
            "height": self.height,
            "width": self.width,
            "light": self.light.to_dict(),
            "view": self.view.to_dict(),
            "extra": self.extra,
        }

    @classmethod
    def from_dict(cls, d: dict) -> BTFMeta:
        return cls(
            int(d["height"]),
            int(d["width"]),
            DirectionSet.from_dict(d["light"]),
            DirectionSet.from_dict(d["view"]),
            dict(d.get("extra", {})),
        )


class Source(Protocol):
    """What every reader provides. Arrays are float32 linear RGB."""

    meta: BTFMeta
    name: str

    def read_texels(self, y0: int, y1: int, x0: int, x1: int) -> np.ndarray:
        """Samples of the texel rectangle [y0, y1) x [x0, x1): shape (h, w, L, V, 3)."""
        ...

    def angular_image(self, light: int, view: int) -> np.ndarray:
        """One angular image, shape (H, W, 3)."""
        ...

    def close(self) -> None: ...


def check_samples(
    arr: np.ndarray,
    source: str,
    y0: int = 0,
    x0: int = 0,
    *,
    light: int | None = None,
    view: int | None = None,
    allow_negative: bool = False,
) -> None:
    """Raise :class:`InvalidDataError` naming the first NaN, Inf or negative sample.

    ``arr`` is either a texel block (h, w, L, V, 3) at texel offset (y0, x0), or, with ``light``
    and ``view`` given, one angular image (H, W, 3).

    >>> block = np.ones((1, 2, 1, 1, 3), np.float32)
    >>> block[0, 1, 0, 0, 2] = np.nan
    >>> check_samples(block, "m.npy", y0=4, x0=8)
    Traceback (most recent call last):
    ...
    sparsebtf.errors.InvalidDataError: m.npy: non-finite sample nan at angular image (light 0, view 0), texel (y 4, x 9), channel B
    """
    bad = ~np.isfinite(arr)
    what = "non-finite"
    if not bad.any():
        if allow_negative:
            return
        bad = arr < 0
        what = "negative"
        if not bad.any():
            return
    first = np.unravel_index(int(np.flatnonzero(bad.reshape(-1))[0]), arr.shape)
    value = arr[first]
    if light is not None:
        y, x, c = first
        l, v = light, view
    else:
        y, x, l, v, c = first
    raise InvalidDataError(
        f"{source}: {what} sample {float(value)!r} at angular image (light {l}, view {v}), "
        f"texel (y {y0 + y}, x {x0 + x}), channel {'RGB'[c]}"
    )
