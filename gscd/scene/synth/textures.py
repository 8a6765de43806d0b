"""Seeded procedural textures with enough multi-scale structure for SIFT and 3DGS fitting.

Plain colours give feature matchers nothing; these textures mix band-limited value noise at
several octaves with random blobs, rectangles and strokes so that every patch is distinctive.
All functions return (H, W, 3) uint8 RGB and depend only on their arguments.
"""

from __future__ import annotations

import cv2
import numpy as np


def value_noise(rng: np.random.Generator, h: int, w: int, octaves: int = 5, base: int = 4) -> np.ndarray:
    """(h, w) float32 fractal noise in [0, 1]: sum of bicubically upsampled random grids."""
    out = np.zeros((h, w), np.float32)
    amp, total = 1.0, 0.0
    for o in range(octaves):
        gh, gw = base * 2**o * h // max(h, w) + 2, base * 2**o * w // max(h, w) + 2
        grid = rng.random((gh, gw), dtype=np.float32)
        out += amp * cv2.resize(grid, (w, h), interpolation=cv2.INTER_CUBIC)
        total += amp
        amp *= 0.6
    out /= total
    return (out - out.min()) / max(float(out.max() - out.min()), 1e-6)


def _palette(rng: np.random.Generator, n: int) -> np.ndarray:
    """(n, 3) float32 colours spread in hue with random saturation/value (HSV -> RGB)."""
    hsv = np.zeros((1, n, 3), np.float32)
    hsv[0, :, 0] = (rng.uniform(0, 360) + np.arange(n) * 360 / n + rng.uniform(-20, 20, n)) % 360
    hsv[0, :, 1] = rng.uniform(0.35, 0.95, n)
    hsv[0, :, 2] = rng.uniform(0.35, 1.0, n)
    return cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)[0]


def _decorate(img: np.ndarray, rng: np.random.Generator, n_shapes: int, scale: float) -> None:
    """Draw random filled ellipses, rectangles and lines in place (anti-aliased, high contrast)."""
    h, w = img.shape[:2]
    cols = _palette(rng, 8) * 255
    for _ in range(n_shapes):
        c = tuple(float(x) for x in cols[rng.integers(0, len(cols))])
        x, y = int(rng.integers(0, w)), int(rng.integers(0, h))
        s = max(2, int(rng.uniform(0.01, 0.06) * scale * max(h, w)))
        kind = rng.integers(0, 3)
        if kind == 0:
            axes = (s, max(1, int(s * rng.uniform(0.3, 1.0))))
            cv2.ellipse(img, (x, y), axes, float(rng.uniform(0, 180)), 0, 360, c, -1, cv2.LINE_AA)
        elif kind == 1:
            x2, y2 = x + int(s * rng.uniform(0.5, 2)), y + int(s * rng.uniform(0.5, 2))
            cv2.rectangle(img, (x, y), (x2, y2), c, -1, cv2.LINE_AA)
        else:
            x2, y2 = x + int(rng.uniform(-3, 3) * s), y + int(rng.uniform(-3, 3) * s)
            cv2.line(img, (x, y), (x2, y2), c, max(1, s // 4), cv2.LINE_AA)


def pattern_texture(rng: np.random.Generator, h: int, w: int, n_shapes: int = 120, scale: float = 1.0) -> np.ndarray:
    """Colourful noise + shapes (objects, wallpaper). (h, w, 3) uint8."""
    cols = _palette(rng, 3)
    n1, n2 = value_noise(rng, h, w), value_noise(rng, h, w, base=8)
    img = cols[0] * n1[..., None] + cols[1] * (1 - n1[..., None])
    img = img * (0.6 + 0.4 * n2[..., None]) + cols[2] * 0.2 * (1 - n2[..., None])
    img = np.clip(img * 255, 0, 255).astype(np.float32)
    _decorate(img, rng, n_shapes, scale)
    return np.clip(img, 0, 255).astype(np.uint8)


def wood_texture(rng: np.random.Generator, h: int, w: int) -> np.ndarray:
    """Wood-like grain (table): warped rings with knots and dark speckles. (h, w, 3) uint8."""
    y, x = np.mgrid[0:h, 0:w].astype(np.float32)
    warp = value_noise(rng, h, w, octaves=4, base=3) * 40 + value_noise(rng, h, w, octaves=3, base=12) * 6
    rings = 0.5 + 0.5 * np.sin((y / h * 60 + warp) * 1.3)
    fine = value_noise(rng, h, w, octaves=6, base=16)
    base = np.array([0.55, 0.36, 0.2], np.float32) * rng.uniform(0.8, 1.15)
    dark = np.array([0.3, 0.18, 0.08], np.float32)
    t = (0.7 * rings + 0.3 * fine)[..., None]
    img = (base * t + dark * (1 - t)) * 255
    _decorate(img, rng, 25, 0.6)
    return np.clip(img, 0, 255).astype(np.uint8)


def tile_texture(rng: np.random.Generator, h: int, w: int, tiles: int = 8) -> np.ndarray:
    """Floor: irregularly coloured tiles with grout and per-tile noise. (h, w, 3) uint8."""
    cols = _palette(rng, 6)
    y, x = np.mgrid[0:h, 0:w]
    ti, tj = y * tiles // h, x * tiles // w
    pick = rng.integers(0, len(cols), size=(tiles, tiles))
    img = cols[pick[ti, tj]] * (0.55 + 0.45 * value_noise(rng, h, w, base=16))[..., None]
    grout = ((y * tiles) % h < h // (tiles * 12) + 1) | ((x * tiles) % w < w // (tiles * 12) + 1)
    img[grout] = 0.15
    img = img * 255
    _decorate(img, rng, 200, 0.5)
    return np.clip(img, 0, 255).astype(np.uint8)
