"""Drawing primitives shared by the scene families.

Every shape is drawn from its signed distance ``d`` (negative inside) with a one-pixel box
filter: a pixel's coverage is ``clip(0.5 - d, 0, 1)``, pixel centres at integers. Where ``d``
is the exact distance to a straight edge, the coverage is the exact area of the pixel on the
shape's side of it, so the edge sits where the geometry puts it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

__all__ = [
    "Layer",
    "crop_grid",
    "coverage",
    "upsampled_noise",
    "draw_specks",
    "segment_distance",
    "segments_distance",
    "unit",
    "box_around",
    "cast_shadows",
    "composite",
    "sensor",
]


@dataclass
class Layer:
    """A drawn object: coverage and grey value on the crop ``[y0:y1, x0:x1]``."""

    y0: int
    y1: int
    x0: int
    x1: int
    coverage: np.ndarray
    value: np.ndarray
    casts_shadow: bool = True
    height: float = 1.0
    """How far above the ground it stands, as a multiple of the scene's shadow offset."""


def crop_grid(
    bounds: tuple[float, float, float, float], shape: tuple[int, int]
) -> tuple[int, int, int, int, np.ndarray, np.ndarray] | None:
    """Integer crop covering ``(xmin, ymin, xmax, ymax)`` inside the image, with its x, y grids."""
    xmin, ymin, xmax, ymax = bounds
    x0, y0 = max(0, math.floor(xmin)), max(0, math.floor(ymin))
    x1, y1 = min(shape[1], math.ceil(xmax) + 1), min(shape[0], math.ceil(ymax) + 1)
    if x0 >= x1 or y0 >= y1:
        return None
    xs = np.arange(x0, x1, dtype=np.float32)[None, :]
    ys = np.arange(y0, y1, dtype=np.float32)[:, None]
    return y0, y1, x0, x1, xs, ys


def coverage(sd: np.ndarray) -> np.ndarray:
    """Box-filtered coverage of a pixel by the shape whose signed distance is `sd` (< 0 inside)."""
    return np.clip(0.5 - sd, 0.0, 1.0)


def upsampled_noise(rng: np.random.Generator, low: tuple[int, int], shape) -> np.ndarray:
    """Smooth random field: white noise on a `low` grid, cubic-resized to `shape`."""
    small = rng.standard_normal(low, dtype=np.float32)
    return cv2.resize(small, (shape[1], shape[0]), interpolation=cv2.INTER_CUBIC)


def draw_specks(
    canvas: np.ndarray,
    centres: np.ndarray,
    radii: np.ndarray,
    values: np.ndarray,
) -> None:
    """Composite small anti-aliased discs (spatter, dust) onto `canvas` in place."""
    for (cx, cy), rad, val in zip(centres, radii, values, strict=True):
        grid = crop_grid((cx - rad - 1, cy - rad - 1, cx + rad + 1, cy + rad + 1), canvas.shape)
        if grid is None:
            continue
        y0, y1, x0, x1, xs, ys = grid
        r = np.sqrt((xs - np.float32(cx)) ** 2 + (ys - np.float32(cy)) ** 2)
        cov = coverage(r - np.float32(rad))
        sub = canvas[y0:y1, x0:x1]
        canvas[y0:y1, x0:x1] = sub * (1 - cov) + np.float32(val) * cov


def segment_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> float:
    """Distance from point `p` to the segment ``a-b``."""
    ab = b - a
    t = float(np.clip(np.dot(p - a, ab) / max(float(np.dot(ab, ab)), 1e-9), 0.0, 1.0))
    return float(np.linalg.norm(p - (a + t * ab)))


def segments_distance(a: np.ndarray, b: np.ndarray, c: np.ndarray, e: np.ndarray) -> float:
    """Distance between the segments ``a-b`` and ``c-e`` (they do not cross) or 0 (they do)."""

    def orient(p, q, r):
        return float(np.sign((q[0] - p[0]) * (r[1] - p[1]) - (q[1] - p[1]) * (r[0] - p[0])))

    if orient(a, b, c) * orient(a, b, e) < 0 and orient(c, e, a) * orient(c, e, b) < 0:
        return 0.0
    return min(
        segment_distance(a, c, e),
        segment_distance(b, c, e),
        segment_distance(c, a, b),
        segment_distance(e, a, b),
    )


def unit(angle: float) -> tuple[float, float]:
    """``(cos angle, sin angle)``."""
    return math.cos(angle), math.sin(angle)


def box_around(
    rng: np.random.Generator,
    point: tuple[float, float],
    shape: tuple[int, int],
    side: tuple[float, float] = (84.0, 124.0),
    max_offset: float = 18.0,
) -> tuple[float, float, float, float]:
    """A loose box as a person draws it: sides drawn from `side`, centre up to `max_offset` off.

    The box is shifted, not shrunk, to stay inside the image, so it may hold the point off
    its centre by more near a border.
    """
    bw, bh = rng.uniform(side[0], side[1], 2)
    off_r = max_offset * math.sqrt(rng.random())
    off_a = rng.uniform(0, 2 * np.pi)
    cx, cy = point[0] + off_r * math.cos(off_a), point[1] + off_r * math.sin(off_a)
    x0 = min(max(cx - bw / 2, 0.0), shape[1] - bw)
    y0 = min(max(cy - bh / 2, 0.0), shape[0] - bh)
    return round(x0, 2), round(y0, 2), round(bw, 2), round(bh, 2)


def cast_shadows(
    layers: list[Layer], shape: tuple[int, int], offset: tuple[float, float]
) -> np.ndarray:
    """Hard shadow mask of the `layers` that cast one, each shifted by ``height * offset``."""
    h, w = shape
    shadow = np.zeros(shape, np.float32)
    for layer in layers:
        if not layer.casts_shadow:
            continue
        sdx, sdy = (int(round(v * layer.height)) for v in offset)
        ya, yb = max(0, layer.y0 + sdy), min(h, layer.y1 + sdy)
        xa, xb = max(0, layer.x0 + sdx), min(w, layer.x1 + sdx)
        if ya >= yb or xa >= xb:
            continue
        src = layer.coverage[
            ya - layer.y0 - sdy : yb - layer.y0 - sdy, xa - layer.x0 - sdx : xb - layer.x0 - sdx
        ]
        np.maximum(shadow[ya:yb, xa:xb], src, out=shadow[ya:yb, xa:xb])
    return shadow


def composite(canvas: np.ndarray, layers: list[Layer]) -> None:
    """Paint `layers` over `canvas` in order, each blended by its coverage (in place)."""
    for layer in layers:
        sub = canvas[layer.y0 : layer.y1, layer.x0 : layer.x1]
        sub *= 1.0 - layer.coverage
        sub += layer.coverage * layer.value


def sensor(rng: np.random.Generator, canvas: np.ndarray, gain: float, read: float) -> np.ndarray:
    """Shot and read noise on a float image, then 8-bit quantisation."""
    sigma = np.sqrt(read * read + gain * np.maximum(canvas, 0.0))
    canvas = canvas + sigma * rng.standard_normal(canvas.shape, dtype=np.float32)
    return np.clip(np.rint(canvas), 0, 255).astype(np.uint8)
