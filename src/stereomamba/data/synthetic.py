"""Procedural stereo pairs with exact dense disparity and occlusion.

A scene is a stack of layers described in the rectified *left* image's pixel coordinates: each
layer has a disparity surface ``d(x, y)`` (a slanted plane plus an optional paraboloid bump, so
planes, slanted and curved patches), a shape (blob, rotated rectangle, thin or wide band, or
everything for the background) and a texture painted on the surface. The left view shows at
``(x, y)`` the covering layer of largest disparity (nearest). The right view is rendered from the
*same geometry*, not by warping: right pixel ``(xr, y)`` sees, on each layer, the surface point
``x`` solving ``x - d(x, y) = xr`` (Newton's method; ``|dd/dx| <= 0.5`` keeps it unique), and the
nearest covering layer wins again. A left pixel is occluded when its right-view point is covered
by a nearer layer or falls outside the right image.

Surface textures are band-limited (so bilinear sampling is accurate), multi-scale (1/f noise,
stripes, cells, vessel-like ridges, checkers), and some layers are nearly textureless. The
photometric stage adds the trouble of surgical video: specular highlights that move differently
from the surface between views, vignetting, left/right gain/bias/gamma and tint differences,
noise and blur. Disable it (``photometric=False``) to get views that agree exactly.

Everything is a function of ``(seed, index)``: the same index gives the same pair in any order.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np
import torch
from torch.utils.data import Dataset

TEXTURE_SIZE = 256
TEXTURE_COUNT = 48
MAX_SLOPE_X = 0.5  # keeps x - d(x, y) strictly increasing, so each right pixel has one surface point
DISTRIBUTIONS = ("mixed", "uniform", "inverse-depth", "near")


# ---------------------------------------------------------------------------------------------
# textures: a bank of periodic, band-limited two-channel patterns built once per seed


def _spectral_grid(size: int) -> np.ndarray:
    f = np.fft.fftfreq(size)
    return np.sqrt(f[:, None] ** 2 + f[None, :] ** 2)


def _lowpass(img: np.ndarray, sigma_px: float) -> np.ndarray:
    """Periodic Gaussian blur through the FFT (keeps textures tileable)."""
    radius = _spectral_grid(img.shape[0])
    gain = np.exp(-2 * (np.pi * sigma_px * radius) ** 2)
    return np.real(np.fft.ifft2(np.fft.fft2(img) * gain))


def _pink_noise(rng: np.random.Generator, size: int, beta: float) -> np.ndarray:
    radius = _spectral_grid(size)
    radius[0, 0] = 1.0
    # power ~ 1/f^beta (natural images: beta ~ 2), without the DC term
    amplitude = radius ** (-beta / 2) * (radius > 1.0 / size)
    noise = np.real(np.fft.ifft2(amplitude * np.exp(2j * np.pi * rng.random((size, size)))))
    return noise / max(noise.std(), 1e-12)


def _stripes(rng: np.random.Generator, size: int) -> np.ndarray:
    yy, xx = np.mgrid[0:size, 0:size] / size
    kx, ky = rng.integers(-24, 25, size=2)
    if kx == 0 and ky == 0:
        kx = 8
    wave = np.sin(2 * np.pi * (kx * xx + ky * yy) + rng.random() * 6.28)
    return np.tanh(wave * rng.uniform(0.5, 4.0))  # from sine to square-ish stripes


def _pattern(rng: np.random.Generator, size: int) -> np.ndarray:
    kind = rng.choice(["pink", "pink", "stripes", "cells", "ridges", "checker"])
    if kind == "pink":
        pat = _pink_noise(rng, size, rng.uniform(0.8, 2.2))
    elif kind == "stripes":
        pat = _stripes(rng, size) + 0.3 * _pink_noise(rng, size, 1.5)
    elif kind == "cells":
        pat = (_lowpass(rng.standard_normal((size, size)), rng.uniform(2, 8)) > 0).astype(float)
    elif kind == "ridges":  # thin vessel-like networks: zero crossings of band-passed noise
        band = _lowpass(rng.standard_normal((size, size)), rng.uniform(3, 10))
        pat = np.exp(-(band / (band.std() * 0.15)) ** 2)
    else:
        yy, xx = np.mgrid[0:size, 0:size]
        period = int(rng.choice([8, 16, 32, 64]))
        pat = ((xx // period + yy // period) % 2).astype(float)
    pat = _lowpass(pat, 0.55)  # band-limit so that bilinear sampling stays accurate
    lo, hi = np.percentile(pat, [1, 99])
    return np.clip((pat - lo) / max(hi - lo, 1e-6), 0, 1)


@functools.lru_cache(maxsize=4)
def texture_bank(seed: int, count: int = TEXTURE_COUNT, size: int = TEXTURE_SIZE) -> np.ndarray:
    """``count`` periodic textures, float32 count×(size+1)×(size+1)×3 in [0, 1]: pattern t, shading s and
    their product t·s (stored so that a layer's colour is one affine map of the sampled texels)."""
    rng = np.random.default_rng([seed, 7919])
    bank = np.empty((count, size, size, 3), dtype=np.float32)
    for i in range(count):
        bank[i, ..., 0] = _pattern(rng, size)
        shade = _lowpass(rng.standard_normal((size, size)), rng.uniform(6, 30))
        bank[i, ..., 1] = (shade - shade.min()) / max(np.ptp(shade), 1e-6)
        bank[i, ..., 2] = bank[i, ..., 0] * bank[i, ..., 1]
    # one wrapped row and column more, so that bilinear sampling of coordinates already wrapped
    # into [0, size) never needs OpenCV's (slow) border handling
    padded = np.concatenate([bank, bank[:, :1]], axis=1)
    padded = np.concatenate([padded, padded[:, :, :1]], axis=2)
    padded.setflags(write=False)
    return padded


# ---------------------------------------------------------------------------------------------
# disparity distribution


@functools.lru_cache(maxsize=16)
def _cdf_table(distribution: str, min_disp: float, max_disp: float) -> tuple[np.ndarray, np.ndarray]:
    grid = np.linspace(min_disp, max_disp, 2049)
    inverse = 1.0 / np.maximum(grid, 0.5) ** 2  # uniform in depth
    uniform = np.ones_like(grid)
    if distribution == "uniform":
        pdf = uniform
    elif distribution == "inverse-depth":
        pdf = inverse
    elif distribution == "near":
        pdf = grid - min_disp + 1.0
    elif distribution == "mixed":
        # mostly uniform, with a far-heavy quarter (uniform in depth) so small disparities stay common
        pdf = 0.75 * uniform / uniform.sum() + 0.25 * inverse / inverse.sum()
    else:
        raise ValueError(f"unknown disparity distribution {distribution!r}; expected one of {DISTRIBUTIONS}")
    cdf = np.concatenate([[0.0], np.cumsum((pdf[1:] + pdf[:-1]) / 2)])
    return grid, cdf / cdf[-1]


def sample_disparity(rng: np.random.Generator, distribution: str, min_disp: float, max_disp: float,
                     low: float | None = None, high: float | None = None) -> float:
    """One disparity from ``distribution`` on [min_disp, max_disp], restricted to [low, high]."""
    grid, cdf = _cdf_table(distribution, float(min_disp), float(max_disp))
    lo_u = np.interp(min_disp if low is None else low, grid, cdf)
    hi_u = np.interp(max_disp if high is None else high, grid, cdf)
    return float(np.interp(rng.uniform(lo_u, max(hi_u, lo_u)), cdf, grid))


# ---------------------------------------------------------------------------------------------
# layers


@dataclass
class Layer:
    """A surface in left-image coordinates: disparity, shape and texture mapping."""

    # disparity d = c + a (x - x0) + b (y - y0) + q ((x - x0)^2 + (y - y0)^2) / r^2
    c: float
    a: float
    b: float
    q: float
    x0: float
    y0: float
    r: float
    shape: str  # "all", "blob", "rect", "band"
    shape_params: dict[str, Any] = field(default_factory=dict)
    bbox: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)  # x_min, x_max, y_min, y_max
    texture: int = 0
    tex_affine: np.ndarray = field(default_factory=lambda: np.eye(2, 3))
    colors: np.ndarray = field(default_factory=lambda: np.zeros((3, 3)))
    contrast: float = 1.0
    shade: float = 0.3
    d_range: tuple[float, float] = (0.0, 0.0)

    def __setattr__(self, name: str, value: Any) -> None:
        # numpy scalars would promote float32 pixel arrays to float64: keep plain floats
        if isinstance(value, np.floating):
            value = float(value)
        super().__setattr__(name, value)

    def disparity(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        dx, dy = x - self.x0, y - self.y0
        d = self.c + self.a * dx + self.b * dy
        if self.q:
            d = d + self.q * (dx * dx + dy * dy) / (self.r * self.r)
        return d

    def surface_x(self, xr: np.ndarray, y: np.ndarray) -> np.ndarray:
        """The left x of the surface point seen at right pixel ``xr`` (solves x - d(x, y) = xr)."""
        dy = y - self.y0
        # exact for the plane; Newton refines the paraboloid. Over the layer's extent g' >= 1 - MAX_SLOPE_X;
        # far outside it g' can reach 0, so the derivative is floored there: an iterate never diverges
        # (to inf/NaN), and points whose solution lies outside the layer stay outside it
        x = (xr + self.c - self.a * self.x0 + self.b * dy) / (1.0 - self.a)
        if self.q:
            k = self.q / (self.r * self.r)
            for _ in range(4):
                g = x - self.disparity(x, y) - xr
                x = x - g / np.maximum(1.0 - self.a - 2.0 * k * (x - self.x0), 1.0 - MAX_SLOPE_X)
        return x

    def covers(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        p = self.shape_params
        if self.shape == "all":
            return np.ones(np.broadcast_shapes(np.shape(x), np.shape(y)), dtype=bool)
        dx, dy = x - self.x0, y - self.y0
        u = p["cos"] * dx + p["sin"] * dy
        v = -p["sin"] * dx + p["cos"] * dy
        if self.shape == "rect":
            return (np.abs(u) < p["half_w"]) & (np.abs(v) < p["half_h"])
        if self.shape == "band":
            t = np.clip(u, -p["half_len"], p["half_len"])
            return (u - t) ** 2 + v * v < p["half_width"] ** 2
        # blob: an ellipse whose radius wobbles with angle; the angle is needed only near the edge
        un, vn = u / p["rx"], v / p["ry"]
        rho2 = un * un + vn * vn
        reach = 1.0 + sum(abs(amp) for _, amp, _ in p["wobble"])
        inside = rho2 < (2.0 - reach) ** 2
        edge_zone = (rho2 < reach * reach) & ~inside
        if edge_zone.any():
            theta = np.arctan2(vn[edge_zone], un[edge_zone])
            edge = 1.0 + sum(amp * np.cos(k * theta + ph) for k, amp, ph in p["wobble"])
            inside[edge_zone] = rho2[edge_zone] < edge * edge
        return inside

    def colour(self, x: np.ndarray, y: np.ndarray, bank: np.ndarray) -> np.ndarray:
        """RGB (h×w×3) of the surface at left coordinates (x, y): float32 arrays broadcasting to
        h×w (a 1×w row or an h×1 column is cheapest: its products are taken before broadcasting)."""
        m = self.tex_affine.astype(np.float32)
        size = np.float32(bank.shape[1] - 1)
        # the textures are periodic: wrap the coordinates into [0, size) (the bank's extra row and
        # column hold the wrapped neighbours)
        u = _wrap(m[0, 0] * x + m[0, 1] * y + m[0, 2], size)
        v = _wrap(m[1, 0] * x + m[1, 1] * y + m[1, 2], size)
        tex = cv2.remap(bank[self.texture], u, v, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        return cv2.transform(tex, self.colour_matrix())

    def colour_matrix(self) -> np.ndarray:
        """3×4 affine map from texels (t, s, t·s) to RGB.

        colour = (c0 + (c1 - c0) (alpha + k t)) (beta + h s), with alpha = (1 - k) / 2 and
        beta = 1 - h, expanded into terms in t, s, t·s and a constant.
        """
        c0, c1, _ = self.colors.astype(np.float64)
        k, h = self.contrast, self.shade
        alpha, beta = 0.5 - 0.5 * k, 1.0 - h
        base = c0 + (c1 - c0) * alpha
        m = np.stack([(c1 - c0) * k * beta, base * h, (c1 - c0) * k * h, base * beta], axis=1)
        return m.astype(np.float32)


def _wrap(coord: np.ndarray, size: np.float32) -> np.ndarray:
    """``coord mod size`` by floor (20x faster than np.mod on float arrays)."""
    turns = np.floor(coord * (np.float32(1) / size))
    turns *= size
    return coord - turns


def _bbox_of(shape: str, p: dict[str, Any], x0: float, y0: float) -> float:
    """Half-extent of the shape around its centre (a safe bound)."""
    if shape == "rect":
        return float(np.hypot(p["half_w"], p["half_h"]))
    if shape == "band":
        return float(p["half_len"] + p["half_width"])
    return float(max(p["rx"], p["ry"]) * (1.0 + sum(abs(a) for _, a, _ in p["wobble"])))


def _random_shape(rng: np.random.Generator, height: int, width: int) -> tuple[str, dict[str, Any]]:
    angle = rng.uniform(0, np.pi)
    p: dict[str, Any] = {"cos": float(np.cos(angle)), "sin": float(np.sin(angle))}
    scale = min(height, width)
    kind = rng.choice(["blob", "blob", "blob", "rect", "band", "band"])
    if kind == "rect":
        p["half_w"], p["half_h"] = (float(v) for v in rng.uniform(0.05, 0.4, size=2) * scale)
    elif kind == "band":
        thin = rng.random() < 0.5
        p["half_width"] = rng.uniform(0.6, 3.0) if thin else rng.uniform(4.0, max(4.0, 0.12 * scale))
        p["half_len"] = rng.uniform(0.2, 1.0) * max(height, width)
    else:
        p["rx"], p["ry"] = (float(v) for v in rng.uniform(0.05, 0.35, size=2) * scale)
        p["wobble"] = [(k, rng.uniform(0, 0.25 / k), rng.uniform(0, 6.28)) for k in range(2, 6)]
    return str(kind), p


def _fit_range(layer: Layer, xs: np.ndarray, ys: np.ndarray, lo: float, hi: float) -> None:
    """Shrink the layer's slopes/curvature so d stays within [lo, hi] on the sampled region."""
    def extremes() -> tuple[float, float]:
        d = layer.disparity(xs[None, :], ys[:, None])
        return float(d.min()), float(d.max())

    dmin, dmax = extremes()
    if dmin < lo or dmax > hi:
        below = (layer.c - lo) / max(layer.c - dmin, 1e-6) if dmin < lo else 1.0
        above = (hi - layer.c) / max(dmax - layer.c, 1e-6) if dmax > hi else 1.0
        shrink = max(min(below, above, 1.0), 0.0)
        layer.a *= shrink
        layer.b *= shrink
        layer.q *= shrink
        dmin, dmax = extremes()
    layer.d_range = (float(dmin), float(dmax))


def _random_colours(rng: np.random.Generator) -> np.ndarray:
    if rng.random() < 0.4:  # tissue-like reds and pinks, common in surgery
        base = np.array([rng.uniform(0.5, 0.95), rng.uniform(0.1, 0.45), rng.uniform(0.1, 0.45)])
        other = np.clip(base * rng.uniform(0.3, 1.3, size=3), 0, 1)
    else:
        base, other = rng.random(3), rng.random(3)
    return np.stack([base, other, np.zeros(3)]).astype(np.float32)


def _texture_mapping(rng: np.random.Generator, size: int) -> np.ndarray:
    # magnification only (<= 1 texel per pixel) so the rendered views stay band-limited
    s = rng.uniform(0.15, 1.0)
    angle = rng.uniform(0, 2 * np.pi)
    c, si = np.cos(angle) * s, np.sin(angle) * s
    return np.array([[c, -si, rng.uniform(0, size)], [si, c, rng.uniform(0, size)]])


def _dress(layer: Layer, rng: np.random.Generator, textureless: float) -> Layer:
    layer.texture = int(rng.integers(TEXTURE_COUNT))
    layer.tex_affine = _texture_mapping(rng, TEXTURE_SIZE)
    layer.colors = _random_colours(rng)
    layer.contrast = rng.uniform(0.02, 0.08) if rng.random() < textureless else rng.uniform(0.5, 1.0)
    layer.shade = rng.uniform(0.0, 0.5)
    return layer


def random_scene(rng: np.random.Generator, height: int, width: int, min_disp: float, max_disp: float,
                 distribution: str, layers: tuple[int, int] = (3, 9), curved: float = 0.4,
                 textureless: float = 0.15) -> list[Layer]:
    """A background plane plus a random number of foreground patches, back to front."""
    # the background must cover every right pixel: those see left x up to width - 1 + max_disp
    xs_bg = np.linspace(0, width - 1 + max_disp, 17)
    ys_bg = np.linspace(0, height - 1, 9)
    span = max_disp - min_disp
    # usually a far background; sometimes a close-up whose background is itself near (surgery)
    reach = 1.0 if rng.random() < 0.15 else 0.6
    bg = Layer(c=sample_disparity(rng, distribution, min_disp, max_disp, high=min_disp + reach * span),
               a=rng.uniform(-0.2, 0.2), b=rng.uniform(-0.3, 0.3), q=0.0,
               x0=width / 2, y0=height / 2, r=float(max(height, width)), shape="all")
    if rng.random() < curved:
        bg.q = rng.uniform(-0.15, 0.15) * span
    _limit_slope(bg, xs_bg)
    _fit_range(bg, xs_bg, ys_bg, min_disp, max_disp)
    bg.bbox = (0.0, width - 1 + max_disp, 0.0, height - 1.0)
    scene = [_dress(bg, rng, textureless * 0.5)]
    for _ in range(int(rng.integers(layers[0], layers[1] + 1))):
        scene.append(_dress(_random_patch(rng, height, width, min_disp, max_disp, distribution, bg, curved),
                            rng, textureless))
    return scene


def _limit_slope(layer: Layer, xs: np.ndarray) -> None:
    """Scale a, q so |dd/dx| <= MAX_SLOPE_X over the x samples."""
    slope = np.abs(layer.a + 2 * layer.q * (xs - layer.x0) / layer.r ** 2).max()
    if slope > MAX_SLOPE_X:
        layer.a *= MAX_SLOPE_X / slope
        layer.q *= MAX_SLOPE_X / slope


def _random_patch(rng: np.random.Generator, height: int, width: int, min_disp: float, max_disp: float,
                  distribution: str, bg: Layer, curved: float) -> Layer:
    shape, params = _random_shape(rng, height, width)
    x0 = rng.uniform(-0.1, 1.1) * width + rng.uniform(0, 0.5) * max_disp
    y0 = rng.uniform(-0.1, 1.1) * height
    extent = _bbox_of(shape, params, x0, y0)
    floor = float(min(bg.disparity(np.array(x0), np.array(y0)) + 1.0, max_disp))
    layer = Layer(c=sample_disparity(rng, distribution, min_disp, max_disp, low=floor), a=rng.uniform(-0.3, 0.3),
                  b=rng.uniform(-0.3, 0.3), q=0.0, x0=x0, y0=y0, r=max(extent, 4.0), shape=shape,
                  shape_params=params)
    if rng.random() < curved and shape != "band":
        layer.q = rng.uniform(-0.3, 0.3) * (max_disp - min_disp)
    xs = np.linspace(x0 - extent, x0 + extent, 9)
    ys = np.linspace(y0 - extent, y0 + extent, 9)
    # slopes scaled to the patch size so a patch's disparity changes by a sensible amount
    layer.b = float(np.clip(layer.b, -0.5, 0.5))
    _limit_slope(layer, xs)
    _fit_range(layer, xs, ys, min_disp, max_disp)
    layer.bbox = (x0 - extent, x0 + extent, y0 - extent, y0 + extent)
    return layer


# ---------------------------------------------------------------------------------------------
# rendering


@dataclass
class SyntheticPair:
    """One procedural pair (numpy, H×W×3 images in [0, 1])."""

    left: np.ndarray
    right: np.ndarray
    disparity: np.ndarray  # left view, dense, > 0
    disparity_right: np.ndarray  # right view, dense, > 0
    occluded: np.ndarray  # left pixels not visible in the right image (or falling outside it)
    layer_left: np.ndarray  # index of the visible layer per left pixel
    layer_right: np.ndarray


def _window(lo: float, hi: float, size: int) -> tuple[int, int]:
    return max(int(np.floor(lo)), 0), min(int(np.ceil(hi)) + 1, size)


def _render_view(scene: list[Layer], bank: np.ndarray, height: int, width: int, right: bool
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    # float32 is ample (disparities < 2^10 keep 1e-4 px) and twice as fast as float64
    zbuf = np.full((height, width), -np.inf, dtype=np.float32)
    ids = np.full((height, width), -1, dtype=np.int16)
    surface: list[tuple[int, int, int, int, np.ndarray, np.ndarray] | None] = []
    # pass 1: depth test only (cheap), remembering where on each surface every pixel lands
    for index, layer in enumerate(scene):
        x_lo, x_hi, y_lo, y_hi = layer.bbox
        if right:  # right pixels showing this layer: xr = x - d(x)
            x_lo, x_hi = x_lo - layer.d_range[1] - 2, x_hi - layer.d_range[0] + 2
        c0, c1 = _window(x_lo, x_hi, width)
        r0, r1 = _window(y_lo, y_hi, height)
        if c0 >= c1 or r0 >= r1:
            surface.append(None)
            continue
        # 1-D row/column vectors: the separable parts of d(x, y) cost nothing at full size
        xs = np.arange(c0, c1, dtype=np.float32)[None, :]
        ys = np.arange(r0, r1, dtype=np.float32)[:, None]
        sx = layer.surface_x(xs, ys) if right else xs
        disp = layer.disparity(sx, ys)
        mask = disp > zbuf[r0:r1, c0:c1]
        if layer.shape != "all":
            mask &= layer.covers(sx, ys)
        np.copyto(zbuf[r0:r1, c0:c1], disp, where=mask)
        np.copyto(ids[r0:r1, c0:c1], np.int16(index), where=mask)
        surface.append((r0, r1, c0, c1, sx, ys))
    # pass 2: texture only the pixels each layer finally shows
    image = np.zeros((height, width, 3), dtype=np.float32)
    for index, (layer, where) in enumerate(zip(scene, surface)):
        if where is None:
            continue
        r0, r1, c0, c1, sx, ys = where
        shown = ids[r0:r1, c0:c1] == index
        rows, cols = np.flatnonzero(shown.any(axis=1)), np.flatnonzero(shown.any(axis=0))
        if rows.size == 0:
            continue
        # texture the tight box around the visible pixels densely (vector ops beat gathering)
        a, b, c, d = rows[0], rows[-1] + 1, cols[0], cols[-1] + 1
        box_x = sx[a:b, c:d] if sx.shape[0] > 1 else sx[:, c:d]  # a 1×w row for the left view
        rgb = layer.colour(box_x, ys[a:b], bank)
        np.copyto(image[r0 + a:r0 + b, c0 + c:c0 + d], rgb, where=shown[a:b, c:d, None])
    return image, zbuf, ids


def _occlusion(scene: list[Layer], disp: np.ndarray, ids: np.ndarray) -> np.ndarray:
    """Left pixels whose right-view point is hidden by a nearer layer or outside the image."""
    height, width = disp.shape
    xs = np.arange(width, dtype=np.float32)[None, :]
    xr_all = xs - disp
    occluded = xr_all < 0  # d > 0 keeps xr < width
    d_min, d_max = float(disp.min()), float(disp.max())
    for index, layer in enumerate(scene):
        if index == 0:
            continue  # the background is the farthest surface everywhere it matters
        r0, r1 = _window(layer.bbox[2], layer.bbox[3], height)
        x_lo, x_hi = layer.bbox[0] - layer.d_range[1] - 2, layer.bbox[1] - layer.d_range[0] + 2
        # left pixels whose right-view point xr = x - d can fall on this layer's right-view extent
        c0, c1 = _window(x_lo + d_min, x_hi + d_max, width)
        if r0 >= r1 or c0 >= c1:
            continue
        xr = xr_all[r0:r1, c0:c1]
        ys = np.broadcast_to(np.arange(r0, r1, dtype=np.float32)[:, None], xr.shape)
        near = (xr > x_lo) & (xr < x_hi) & (ids[r0:r1, c0:c1] != index)
        if not near.any():
            continue
        sx = layer.surface_x(xr[near], ys[near])
        hidden = layer.covers(sx, ys[near]) & (layer.disparity(sx, ys[near]) > disp[r0:r1, c0:c1][near] + 1e-4)
        block = occluded[r0:r1, c0:c1]
        block[near] |= hidden
    return occluded


def _add_blob(img: np.ndarray, cx: float, cy: float, sigma: float, amp: float) -> None:
    """Add a Gaussian highlight in place, computed only within 3 sigma of its centre."""
    height, width = img.shape[:2]
    c0, c1 = _window(cx - 3 * sigma, cx + 3 * sigma, width)
    r0, r1 = _window(cy - 3 * sigma, cy + 3 * sigma, height)
    if c0 >= c1 or r0 >= r1:
        return
    gx = np.exp(-((np.arange(c0, c1, dtype=np.float32) - cx) ** 2) / (2 * sigma * sigma))
    gy = np.exp(-((np.arange(r0, r1, dtype=np.float32) - cy) ** 2) / (2 * sigma * sigma))
    img[r0:r1, c0:c1] += (amp * gy[:, None] * gx[None, :])[..., None]


def _photometric(left: np.ndarray, right: np.ndarray, disp: np.ndarray, rng: np.random.Generator
                 ) -> tuple[np.ndarray, np.ndarray]:
    height, width = disp.shape  # left and right are changed in place (make_pair's fresh renders)
    # specular highlights: view dependent, so they move differently from the surface between views
    for _ in range(int(rng.integers(0, 6))):
        px, py = rng.uniform(0, width), rng.uniform(0, height)
        d = float(disp[int(np.clip(py, 0, height - 1)), int(np.clip(px, 0, width - 1))])
        sigma, amp = rng.uniform(1.5, 12.0), rng.uniform(0.4, 1.5)
        shift = d + rng.normal(0, max(2.0, 0.1 * d))
        _add_blob(left, px, py, sigma, amp)
        _add_blob(right, px - shift, py + rng.normal(0, 1.0), sigma * rng.uniform(0.8, 1.25), amp)
    xs = np.arange(width, dtype=np.float32)
    ys = np.arange(height, dtype=np.float32)
    norm = np.float32(4.0 / (width * width + height * height))
    views = []
    for img in (left, right):
        # vignetting, slightly off-centre and different per view
        cx, cy = width * rng.uniform(0.4, 0.6), height * rng.uniform(0.4, 0.6)
        r2 = ((xs[None, :] - cx) ** 2 + (ys[:, None] - cy) ** 2) * norm
        img *= (1.0 - np.float32(rng.uniform(0.0, 0.5)) * r2)[..., None]
        # the sensor: per-view tint, gain, bias and gamma, read out at 8 bits (one table lookup)
        tint = np.exp(rng.normal(0, 0.04, size=3)) * rng.uniform(0.8, 1.2)
        bias, gamma = rng.normal(0, 0.03), float(np.exp(rng.normal(0, 0.1)))
        levels = np.arange(256, dtype=np.float64)[:, None] / 255.0
        table = (np.clip(levels * tint[None, :] + bias, 0, 1) ** gamma).astype(np.float32).reshape(1, 256, 3)
        img = cv2.LUT(cv2.convertScaleAbs(img, alpha=255.0), table)
        if rng.random() < 0.3:
            img = cv2.GaussianBlur(img, (0, 0), rng.uniform(0.3, 1.0))
        # sensor noise: uniform (4x cheaper to draw than Gaussian), std up to 0.02
        noise = rng.random(img.shape, dtype=np.float32)
        noise -= np.float32(0.5)
        noise *= np.float32(rng.uniform(0, 0.07))
        img += noise
        views.append(np.clip(img, 0, 1))
    return views[0], views[1]


MAX_SEED = 2**32  # numpy splits larger seeds into 32-bit words: (2**32, i) would repeat (0, 1, i)


def _is_integer(value: Any) -> bool:
    return isinstance(value, (int, np.integer)) and not isinstance(value, bool)


def check_parameters(who: str, height: int, width: int, min_disp: float, max_disp: float,
                     distribution: str = "mixed", layers: tuple[int, int] = (3, 9), seed: Any = None) -> None:
    """Refuse parameters the generator cannot honour, before any pair is drawn (a DataLoader
    would otherwise fail at its first batch). ``seed=None`` skips the seed check."""
    for key, value in (("height", height), ("width", width)):
        if not _is_integer(value) or value < 8:
            raise ValueError(f"{who}: {key} must be an integer >= 8, got {value!r}")
    for key, value in (("min_disp", min_disp), ("max_disp", max_disp)):
        if not isinstance(value, (int, float, np.number)) or isinstance(value, bool) or not np.isfinite(value):
            raise ValueError(f"{who}: {key} must be a finite number, got {value!r}")
    if not 0 < min_disp < max_disp:
        raise ValueError(f"{who}: need 0 < min_disp < max_disp, got {min_disp}, {max_disp}")
    if max_disp >= width:
        # every right pixel would see past the left image's edge: nothing but occlusion
        raise ValueError(f"{who}: max_disp {max_disp:g} must be below the image width {width}")
    if distribution not in DISTRIBUTIONS:
        raise ValueError(f"{who}: unknown distribution {distribution!r}; expected one of {', '.join(DISTRIBUTIONS)}")
    if (not isinstance(layers, (tuple, list)) or len(layers) != 2 or not all(map(_is_integer, layers))
            or not 0 <= layers[0] <= layers[1]):
        raise ValueError(f"{who}: layers must be two integers 0 <= low <= high (the range of foreground "
                         f"patches per scene), got {layers!r}")
    if seed is not None and (not _is_integer(seed) or not 0 <= seed < MAX_SEED):
        raise ValueError(f"{who}: seed must be an integer in 0..{MAX_SEED - 1}, got {seed!r}")


def make_pair(height: int, width: int, seed: int | np.random.Generator = 0, max_disp: float = 96.0,
              min_disp: float = 1.0, distribution: str = "mixed", photometric: bool = True,
              layers: tuple[int, int] = (3, 9), texture_seed: int = 0) -> SyntheticPair:
    """Render one procedural pair (see the module docstring).

    Disparities lie in ``[min_disp, max_disp]`` up to a few hundredths of a pixel (the range is
    fitted on a grid of points, and a curved patch may bulge slightly beyond it in between).
    """
    check_parameters("make_pair", height, width, min_disp, max_disp, distribution, layers,
                     seed=None if isinstance(seed, np.random.Generator) else seed)
    rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
    bank = texture_bank(texture_seed)
    scene = random_scene(rng, height, width, min_disp, max_disp, distribution, layers)
    left, disp, ids_l = _render_view(scene, bank, height, width, right=False)
    right, disp_r, ids_r = _render_view(scene, bank, height, width, right=True)
    occluded = _occlusion(scene, disp, ids_l)
    if photometric:
        left, right = _photometric(left, right, disp, rng)
    else:
        left, right = np.clip(left, 0, 1), np.clip(right, 0, 1)
    return SyntheticPair(left, right, disp, disp_r, occluded, ids_l, ids_r)


class SyntheticStereo(Dataset):
    """A deterministic dataset of procedural pairs in the common sample-dict format.

    Sample ``i`` depends only on ``(seed, i)``. ``valid`` is everywhere True (the disparity is
    dense, occluded pixels included); ``occluded`` marks left pixels not seen by the right view.
    """

    def __init__(self, height: int = 256, width: int = 512, length: int = 1000, seed: int = 0,
                 max_disp: float = 96.0, min_disp: float = 1.0, distribution: str = "mixed",
                 photometric: bool = True, layers: tuple[int, int] = (3, 9), transform: Any = None) -> None:
        if not _is_integer(length) or length < 1:
            raise ValueError(f"SyntheticStereo: length must be an integer >= 1, got {length!r}")
        check_parameters("SyntheticStereo", height, width, min_disp, max_disp, distribution, layers, seed=seed)
        self.height, self.width, self.length, self.seed = height, width, length, seed
        self.max_disp, self.min_disp, self.distribution = max_disp, min_disp, distribution
        self.photometric, self.layers, self.transform = photometric, layers, transform
        # build the texture bank now: DataLoader workers forked later inherit it instead of
        # each spending a second or two on it
        texture_bank(0)

    def __len__(self) -> int:
        return self.length

    def __getitem__(self, index: int) -> dict[str, Any]:
        if not 0 <= index < self.length:
            raise IndexError(f"SyntheticStereo index {index} out of range 0..{self.length - 1}")
        pair = make_pair(self.height, self.width, np.random.default_rng([self.seed, index]), self.max_disp,
                         self.min_disp, self.distribution, self.photometric, self.layers)
        sample = {
            "left": torch.from_numpy(pair.left).permute(2, 0, 1).contiguous(),
            "right": torch.from_numpy(pair.right).permute(2, 0, 1).contiguous(),
            "disparity": torch.from_numpy(pair.disparity),
            "valid": torch.ones(self.height, self.width, dtype=torch.bool),
            "occluded": torch.from_numpy(pair.occluded),
            "name": f"synthetic_s{self.seed}_{index:06d}",
        }
        return self.transform(sample) if self.transform is not None else sample
