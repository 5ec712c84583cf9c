"""Appearance of the synthetic scenes (numpy only): sRGB <-> linear conversions, random colours,
the procedural floor and environment textures and black-body light colours."""

from __future__ import annotations

import math

import cv2
import numpy as np


def _srgb_to_linear(c: np.ndarray) -> np.ndarray:
    c = np.asarray(c, np.float64)
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)


def _linear_to_srgb(c: np.ndarray) -> np.ndarray:
    c = np.clip(np.asarray(c, np.float64), 0.0, 1.0)
    return np.where(c <= 0.0031308, 12.92 * c, 1.055 * np.power(c, 1 / 2.4) - 0.055)


# ----------------------------------------------------------------------------------------------
# procedural textures and lights (numpy)
# ----------------------------------------------------------------------------------------------

def _noise(rng: np.random.Generator, h: int, w: int, cells: float, octaves: int = 4,
           persistence: float = 0.5) -> np.ndarray:
    """Value noise in [0, 1]: bicubic upsampled random grids, octaves summed."""
    out = np.zeros((h, w), np.float32)
    amp, total = 1.0, 0.0
    for o in range(octaves):
        c = max(2, int(round(cells * 2 ** o)))
        g = rng.random((c + 1, c + 1)).astype(np.float32)
        out += amp * cv2.resize(g, (w, h), interpolation=cv2.INTER_CUBIC)
        total += amp
        amp *= persistence
    out /= total
    lo, hi = out.min(), out.max()
    return (out - lo) / max(hi - lo, 1e-6)


def _random_color(rng: np.random.Generator, sat: tuple[float, float] = (0.0, 0.9),
                  val: tuple[float, float] = (0.1, 0.95)) -> np.ndarray:
    """Linear RGB of a random HSV colour."""
    hsv = np.array([[[rng.uniform(0, 180), rng.uniform(*sat) * 255, rng.uniform(*val) * 255]]],
                   np.float32)
    rgb = cv2.cvtColor(hsv.astype(np.uint8), cv2.COLOR_HSV2RGB)[0, 0] / 255.0
    return _srgb_to_linear(rgb)


def floor_texture(rng: np.random.Generator, size: int) -> np.ndarray:
    """Random procedural floor texture (size, size, 3) float32 linear albedo: checker, stripes,
    tiles, noise blends or wood-like rings, with a noise modulation."""
    kind = rng.integers(0, 5)
    c1, c2 = _random_color(rng), _random_color(rng)
    yy, xx = np.mgrid[0:size, 0:size].astype(np.float32) / size
    ang = rng.uniform(0, np.pi)
    u = xx * np.cos(ang) + yy * np.sin(ang)
    v = -xx * np.sin(ang) + yy * np.cos(ang)
    if kind == 0:  # checker
        n = rng.integers(4, 40)
        a = ((np.floor(u * n) + np.floor(v * n)) % 2).astype(np.float32)
    elif kind == 1:  # stripes
        n = rng.integers(4, 60)
        a = (0.5 + 0.5 * np.sin(2 * np.pi * n * u)).astype(np.float32)
        a = (a > rng.uniform(0.2, 0.8)).astype(np.float32) if rng.random() < 0.5 else a
    elif kind == 2:  # tiles with grout
        n = rng.integers(3, 20)
        fu, fv = (u * n) % 1.0, (v * n) % 1.0
        g = rng.uniform(0.02, 0.08)
        a = ((fu < g) | (fv < g)).astype(np.float32)
    elif kind == 3:  # noise blend
        a = _noise(rng, size, size, rng.uniform(2, 12), octaves=5)
    else:  # rings (wood-like)
        cx, cy = rng.uniform(-1, 2, 2)
        r = np.sqrt((xx - cx) ** 2 + (yy - cy) ** 2)
        a = (0.5 + 0.5 * np.sin(2 * np.pi * rng.uniform(10, 60) * r
                                + 6 * _noise(rng, size, size, 4, 3))).astype(np.float32)
    tex = c1[None, None, :] * (1 - a[..., None]) + c2[None, None, :] * a[..., None]
    mod = 1.0 + rng.uniform(0.0, 0.5) * (_noise(rng, size, size, rng.uniform(3, 16), 4) - 0.5)
    return np.clip(tex * mod[..., None], 0.01, 0.9).astype(np.float32)


def env_texture(rng: np.random.Generator, width: int, tint: np.ndarray) -> np.ndarray:
    """Random lat-long environment (width/2, width, 3) float32 linear radiance (mean ~1): a
    sky-to-ground gradient tinted by ``tint`` with noise blotches (the visible background)."""
    h = max(4, width // 2)
    theta = (np.arange(h, dtype=np.float32) + 0.5) / h  # 0 = up (+y of the envmap), 1 = down
    sky = tint * rng.uniform(0.7, 1.3, 3) * _srgb_to_linear(np.full(3, rng.uniform(0.5, 1.0)))
    horizon = _random_color(rng, (0.0, 0.4), (0.5, 1.0))
    ground = _random_color(rng, (0.0, 0.7), (0.1, 0.6))
    t_up = np.clip(theta / 0.5, 0, 1)[:, None]
    t_dn = np.clip((theta - 0.5) / 0.5, 0, 1)[:, None]
    col = np.where((theta < 0.5)[:, None], sky * (1 - t_up) + horizon * t_up,
                   horizon * (1 - t_dn) + ground * t_dn)
    img = np.repeat(col[:, None, :], width, axis=1).astype(np.float32)
    blot = _noise(rng, h, width, rng.uniform(3, 10), 4)
    blot_col = _random_color(rng, (0.2, 1.0), (0.3, 1.0))
    k = rng.uniform(0.0, 0.8)
    img = img * (1 - k * blot[..., None]) + k * blot[..., None] * blot_col
    return (img / max(float(img.mean()), 1e-3)).astype(np.float32)


def blackbody_rgb(kelvin: float) -> np.ndarray:
    """Linear RGB (max component 1) of a black body at ``kelvin`` (Tanner Helland's fit of the
    CIE colour of Planckian light, converted from sRGB)."""
    t = kelvin / 100.0
    if t <= 66:
        r = 255.0
        g = 99.4708025861 * math.log(t) - 161.1195681661
        b = 0.0 if t <= 19 else 138.5177312231 * math.log(t - 10) - 305.0447927307
    else:
        r = 329.698727446 * (t - 60) ** -0.1332047592
        g = 288.1221695283 * (t - 60) ** -0.0755148492
        b = 255.0
    c = _srgb_to_linear(np.clip([r, g, b], 0, 255) / 255.0)
    return (c / c.max()).astype(np.float64)

