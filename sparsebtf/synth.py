"""Synthetic, physically plausible BTFs, computed on demand for any texel rectangle.

A tileable height field gives normals, self-shadowing (light) and masking (view) by marching the
height field along the direction's azimuth, and parallax (texture lookups shifted by height along
the view direction). Reflectance is Lambert plus a GGX microfacet lobe with Smith masking and
Schlick Fresnel, with spatially varying albedo, roughness and specular colour. Presets stress the
method differently; everything is deterministic per seed and vectorised over lights and texels.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .btf import BTFMeta
from .directions import DirectionSet
from .errors import ParameterError


@dataclass(frozen=True)
class Material:
    name: str
    bump: float  # height amplitude in texels
    feature: float  # noise feature size in texels
    weave: float  # weight of a woven (sinusoidal) pattern in the height
    albedo: tuple[tuple[float, float, float], tuple[float, float, float]]  # two colours mixed by noise
    roughness: tuple[float, float]  # GGX roughness range
    specular: tuple[float, float, float]  # F0
    variation: float  # albedo noise strength
    bricks: float = 0.0  # brick height in texels (a running bond, bricks twice as wide); 0: none


MATERIALS: dict[str, Material] = {
    "fabric": Material(
        "fabric", 1.2, 3.0, 0.8, ((0.55, 0.12, 0.10), (0.80, 0.55, 0.25)), (0.7, 0.9), (0.03, 0.03, 0.03), 0.6
    ),
    "leather": Material(
        "leather", 0.8, 2.5, 0.0, ((0.30, 0.16, 0.08), (0.45, 0.26, 0.14)), (0.25, 0.45), (0.05, 0.05, 0.05), 0.4
    ),
    "metal": Material(
        "metal", 0.5, 5.0, 0.0, ((0.02, 0.02, 0.02), (0.05, 0.04, 0.03)), (0.06, 0.15), (0.95, 0.75, 0.45), 0.3
    ),
    "uniform": Material(
        "uniform", 0.05, 8.0, 0.0, ((0.50, 0.50, 0.48), (0.52, 0.51, 0.49)), (0.5, 0.55), (0.04, 0.04, 0.04), 0.05
    ),
    # albedo: mortar, then brick; bricks 7 texels high, so 10 x 10 patches cut across the joints
    "brick": Material(
        "brick", 1.5, 2.0, 0.0, ((0.52, 0.50, 0.46), (0.50, 0.17, 0.10)), (0.6, 0.9), (0.03, 0.03, 0.03), 0.3, 7.0
    ),
}


def _bricks(yy: np.ndarray, xx: np.ndarray, size: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """A running bond: (inside, tone), inside 1 on a brick's face and 0 in the mortar joints
    (about one texel wide, with a one-texel bevel), tone a seeded shade per brick in [0, 1]."""
    row = np.floor(yy / size)
    xs = xx + (row % 2) * size  # every other course shifted by half a brick (bricks are 2 x size wide)
    col = np.floor(xs / (2 * size))
    fy, fx = yy - row * size, xs - col * 2 * size
    edge = np.minimum(np.minimum(fy, size - fy), np.minimum(fx, 2 * size - fx))  # texels to the nearest joint
    inside = np.clip(edge - 0.5, 0.0, 1.0)
    shades = np.random.default_rng([seed, 7]).random((int(row.max()) + 1, int(col.max()) + 1))
    return inside, shades[row.astype(int), col.astype(int)]


def _noise(rng: np.random.Generator, h: int, w: int, feature: float) -> np.ndarray:
    """Tileable smooth noise in [0, 1]: white noise low-pass filtered in the Fourier domain."""
    white = rng.standard_normal((h, w))
    fy = np.fft.fftfreq(h)[:, None]
    fx = np.fft.fftfreq(w)[None, :]
    filt = np.exp(-((fx**2 + fy**2) * (2 * np.pi * feature) ** 2) / 2)
    n = np.real(np.fft.ifft2(np.fft.fft2(white) * filt))
    lo, hi = n.min(), n.max()
    return (n - lo) / (hi - lo) if hi > lo else np.zeros_like(n)


def _sample(img: np.ndarray, y: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Bilinear lookup with wrap-around (the texture tiles)."""
    h, w = img.shape[:2]
    y0, x0 = np.floor(y).astype(int), np.floor(x).astype(int)
    fy, fx = y - y0, x - x0
    if img.ndim == 3:
        fy, fx = fy[..., None], fx[..., None]
    a = img[y0 % h, x0 % w]
    b = img[y0 % h, (x0 + 1) % w]
    c = img[(y0 + 1) % h, x0 % w]
    d = img[(y0 + 1) % h, (x0 + 1) % w]
    return (a * (1 - fx) + b * fx) * (1 - fy) + (c * (1 - fx) + d * fx) * fy


def _occlusion(height: np.ndarray, ds: DirectionSet, steps: int = 10) -> np.ndarray:
    """Soft visibility (n, H, W) of each direction from each texel by marching the height field."""
    H, W = height.shape
    yy, xx = np.mgrid[0:H, 0:W].astype(np.float64)
    vis = np.ones((len(ds), H, W))
    for i, (t, p) in enumerate(zip(np.radians(ds.theta_deg), np.radians(ds.phi_deg))):
        if t < 1e-6:
            continue
        slope = 1.0 / np.tan(t)  # ray rise per texel travelled
        dy, dx = np.sin(p), np.cos(p)
        excess = np.zeros((H, W))
        for s in range(1, steps + 1):
            hs = _sample(height, yy + s * dy, xx + s * dx)
            excess = np.maximum(excess, hs - (height + s * slope))
        vis[i] = np.exp(-4.0 * excess)
    return vis


class SynthSource:
    """A :class:`~sparsebtf.btf.Source` computing a synthetic material on demand.

    >>> from sparsebtf.directions import ring_set
    >>> src = SynthSource("leather", (5, 7), ring_set("l", [0, 40], [1, 3]), seed=2)
    >>> src.read_texels(0, 2, 0, 3).shape, bool((src.angular_image(0, 0) >= 0).all())
    ((2, 3, 4, 4, 3), True)
    """

    def __init__(
        self,
        material: str,
        size: int | tuple[int, int],
        light: DirectionSet,
        view: DirectionSet | None = None,
        seed: int = 0,
    ):
        if material not in MATERIALS:
            raise ParameterError(f"unknown material {material!r}; choose one of {', '.join(MATERIALS)}")
        m = MATERIALS[material]
        h, w = (size, size) if isinstance(size, int) else size
        if h < 1 or w < 1:
            raise ParameterError(f"synthetic size must be positive, got {h} x {w}")
        view = view or light
        self.name = f"synth:{material}:{h}x{w}:seed{seed}"
        self.meta = BTFMeta(h, w, light, view, {"format": "synth", "material": material, "seed": seed})
        rng = np.random.default_rng(seed)
        yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
        height = _noise(rng, h, w, m.feature)
        if m.weave:
            period = max(4.0, m.feature * 2)
            weave = 0.5 + 0.25 * (np.sin(2 * np.pi * xx / period) + np.sin(2 * np.pi * yy / period))
            height = (1 - m.weave) * height + m.weave * weave
        if m.bricks:
            inside, tone = _bricks(yy, xx, m.bricks, seed)
            height = 0.25 * height + 0.75 * inside  # joints are grooves
        self.height = height * m.bump
        # np.gradient needs two samples per axis: a one-texel side is flat along it
        gy = np.gradient(self.height, axis=0) if h > 1 else np.zeros_like(self.height)
        gx = np.gradient(self.height, axis=1) if w > 1 else np.zeros_like(self.height)
        n = np.stack([-gx, -gy, np.ones_like(gx)], axis=-1)
        self.normal = n / np.linalg.norm(n, axis=-1, keepdims=True)
        mix = _noise(rng, h, w, m.feature * 0.7) * m.variation + (1 - m.variation) * 0.5
        if m.bricks:  # mortar colour in the joints, a brick's own shade on its face, grain from the noise
            mix = inside * (0.55 + 0.45 * tone) * (1 - m.variation + mix * m.variation)
        a0, a1 = np.array(m.albedo[0]), np.array(m.albedo[1])
        self.albedo = a0 * (1 - mix[..., None]) + a1 * mix[..., None]
        r = _noise(rng, h, w, m.feature * 1.3)
        self.alpha = (m.roughness[0] + (m.roughness[1] - m.roughness[0]) * r) ** 2
        self.f0 = np.array(m.specular)
        self.shadow = _occlusion(self.height, light)
        self.mask = _occlusion(self.height, view)
        self._yy, self._xx = yy, xx

    def _radiance(self, ys: slice, xs: slice, view: int, lights: slice = slice(None)) -> np.ndarray:
        """(h, w, L', 3) radiance under lights ``lights`` seen from ``view``."""
        vdir = self.meta.view.vectors[view]
        ldir = self.meta.light.vectors[lights]  # (L', 3)
        tv, pv = np.radians(self.meta.view.theta_deg[view]), np.radians(self.meta.view.phi_deg[view])
        # Parallax: what is seen at this texel sits at a shifted position on the height field.
        shift = self.height[ys, xs] * np.tan(min(tv, np.radians(80)))
        sy = self._yy[ys, xs] - shift * np.sin(pv)
        sx = self._xx[ys, xs] - shift * np.cos(pv)
        n = _sample(self.normal, sy, sx)
        n /= np.linalg.norm(n, axis=-1, keepdims=True)
        albedo = _sample(self.albedo, sy, sx)
        alpha = _sample(self.alpha, sy, sx)[..., None]
        nl = np.einsum("hwc,lc->hwl", n, ldir)
        nv = np.maximum(n @ vdir, 1e-4)[..., None]
        half = ldir + vdir
        half /= np.maximum(np.linalg.norm(half, axis=-1, keepdims=True), 1e-12)
        nh = np.clip(np.einsum("hwc,lc->hwl", n, half), 0, 1)
        vh = np.clip(half @ vdir, 0, 1)
        a2 = alpha**2
        D = a2 / (np.pi * (nh**2 * (a2 - 1) + 1) ** 2)
        nlp = np.maximum(nl, 1e-4)
        G = (2 * nlp / (nlp + np.sqrt(a2 + (1 - a2) * nlp**2))) * (2 * nv / (nv + np.sqrt(a2 + (1 - a2) * nv**2)))
        F = self.f0 + (1 - self.f0) * ((1 - vh) ** 5)[:, None]  # (L', 3)
        spec = (D * G / (4 * nlp * nv))[..., None] * F
        brdf = albedo[:, :, None, :] / np.pi + spec
        vis = _sample(np.moveaxis(self.shadow[lights], 0, -1), sy, sx) * _sample(self.mask[view], sy, sx)[..., None]
        cos = np.clip(nl, 0, None) * vis
        return (brdf * cos[..., None]).astype(np.float32)

    def read_texels(self, y0: int, y1: int, x0: int, x1: int) -> np.ndarray:
        m = self.meta
        out = np.empty((y1 - y0, x1 - x0, m.n_light, m.n_view, 3), np.float32)
        for v in range(m.n_view):
            out[:, :, :, v] = self._radiance(slice(y0, y1), slice(x0, x1), v)
        return out

    def angular_image(self, light: int, view: int) -> np.ndarray:
        m = self.meta
        return self._radiance(slice(0, m.height), slice(0, m.width), view, slice(light, light + 1))[:, :, 0]

    def close(self) -> None:
        pass
