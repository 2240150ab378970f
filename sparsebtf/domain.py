"""Encoding domains: what the dictionaries see instead of linear YUV.

* ``linear``: YUV as measured (the paper). Errors are absolute, so a shadow 1e-6 below the
  highlights is lost in the highlights' error.
* ``log``: log-luminance with luminance-relative chroma, ``(ln(Y + d), U / (Y + d), V / (Y + d))``,
  the transform of UBO2014's own colour model 11 with an offset ``d`` relative to the material's
  white (99th-percentile luminance): 1e-7 of it, PU2's floor when white is shown at
  100 cd/m^2. An error of e in any channel is then a relative error of about e in the
  radiance, over seven decades below white: HDR fidelity, shadows as highlights.
* ``log-display``: the same transform with ``d`` at 1e-2 of white, a display's black in a lit
  room (1 cd/m^2 under a 100 cd/m^2 white). Errors are relative down to there and absolute
  below, so black shadows and grooves (mortar, a fabric's gaps) are no longer 16-nat steps that
  ring across a patch. At equal storage on brick, fabric and leather it beat ``log`` and the
  offsets 1e-3 and 1e-7 in both MSE and PU2-PSNR, and ``linear`` in PU2-PSNR (BENCHMARKS.md);
  it does not keep a shadow six decades down, which is what ``log`` is for.

Offset and white are stored in the archive. Decoding is exact (``exp`` and a product), so random
access is unchanged; interpolation mixes decoded samples, as the transform is not linear. (A
PU2-curve luminance with the same chroma was measured too and lost to ``log`` on PU2-PSNR on
leather, fabric and metal, so it is not offered: BENCHMARKS.md.)
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .color import RGB_TO_YUV

#: The log domains' offsets, as fractions of the material's white luminance: radiance darker
#: than this is kept to an absolute rather than a relative error.
LOG_OFFSETS = {"log": 1e-7, "log-display": 1e-2}
DOMAINS = ("linear", *LOG_OFFSETS)


@dataclass(frozen=True)
class Domain:
    """A domain with its offset and white; ``forward`` and ``inverse`` map (3, ...) YUV to
    channels and back.

    >>> yuv = np.array([[0.5, 1e-5], [0.1, 0.0], [-0.05, 0.0]])
    >>> d = Domain("log", 1e-7, 1.0)
    >>> bool(np.allclose(d.inverse(d.forward(yuv)), yuv, rtol=1e-12, atol=1e-15))
    True
    """

    name: str = "linear"
    offset: float = 0.0
    white: float = 1.0

    @property
    def linear(self) -> bool:
        return self.name == "linear"

    def forward(self, yuv: np.ndarray) -> np.ndarray:
        if self.linear:
            return yuv
        lum = np.maximum(yuv[0], 0) + np.asarray(self.offset, yuv.dtype)
        return np.stack([np.log(lum), yuv[1] / lum, yuv[2] / lum])

    def inverse(self, ch: np.ndarray) -> np.ndarray:
        if self.linear:
            return ch
        lum = np.exp(ch[0])
        return np.stack([lum - np.asarray(self.offset, ch.dtype), ch[1] * lum, ch[2] * lum])

    def to_json(self) -> dict:
        """What an archive's header keeps.

        >>> Domain.from_json(Domain("log", 2e-5, 0.5).to_json())
        Domain(name='log', offset=2e-05, white=0.5)
        """
        return {"name": self.name, "offset": self.offset, "white": self.white}

    @classmethod
    def from_json(cls, obj: dict | None) -> Domain:
        return cls() if obj is None else cls(str(obj["name"]), float(obj["offset"]), float(obj.get("white", 1.0)))


def white_luminance(store) -> float:
    """99th percentile of a store's luminance over a seeded sample of patches (1 when black).

    >>> with tiny_store() as st:
    ...     white_luminance(st) > 0
    True
    """
    rng = np.random.default_rng(0)
    picks = rng.choice(store.n_patches, size=min(store.n_patches, 32), replace=False)
    lum = [
        np.tensordot(RGB_TO_YUV[0], store.read_patches(int(p), 1)[0], axes=([0], [0])).reshape(-1)[::7] for p in picks
    ]
    w = float(np.percentile(np.concatenate(lum), 99))
    return w if w > 0 else 1.0


def domain_for(name: str, store) -> Domain:
    """The domain ``name`` fitted to a store (its offset from the store's white).

    >>> with tiny_store() as st:
    ...     round(domain_for("log-display", st).offset / domain_for("log", st).offset), domain_for("linear", st)
    (100000, Domain(name='linear', offset=0.0, white=1.0))
    """
    if name == "linear":
        return Domain()
    if name not in LOG_OFFSETS:  # "auto" is resolved by a trial before anything is fitted
        raise ValueError(f"domain {name!r}: fit one of {', '.join(DOMAINS)}")
    white = white_luminance(store)
    return Domain(name, LOG_OFFSETS[name] * white, white)
