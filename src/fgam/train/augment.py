"""Random augmentation of a training image with its boxes and points moved consistently.

Geometry: horizontal and vertical flips, then one affine warp (zoom, shear and a small
shift about the image centre). Photometry: a gain, an offset and a gamma on the grey
levels, then Gaussian noise. Borders replicate the edge pixels, so a warp never mirrors
an object into view without its label.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

__all__ = ["AugmentParams", "augment"]


@dataclass(frozen=True)
class AugmentParams:
    """Ranges of the random transforms (each drawn uniformly)."""

    hflip: float = 0.5
    vflip: float = 0.5
    zoom: tuple[float, float] = (0.85, 1.15)
    shear: float = 0.1
    shift: float = 0.08
    gain: tuple[float, float] = (0.7, 1.3)
    offset: float = 25.0
    gamma: tuple[float, float] = (0.8, 1.25)
    noise: tuple[float, float] = (0.0, 6.0)


def augment(
    image: np.ndarray,
    boxes: np.ndarray,
    points: np.ndarray,
    rng: np.random.Generator,
    params: AugmentParams | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Apply one random augmentation.

    Parameters
    ----------
    image : ndarray, shape (H, W)
        Grey levels 0-255 (uint8 or float).
    boxes : ndarray, shape (n, 4)
        ``(x0, y0, x1, y1)`` in pixels.
    points : ndarray, shape (n, 2)
        ``(x, y)`` of each box's point.
    rng : numpy Generator
    params : AugmentParams, optional

    Returns
    -------
    image : ndarray, float32 (H, W), grey levels clipped to [0, 255]
    boxes : ndarray, float64 (m, 4)
        Boxes whose centre stays inside the image, clipped to it; a box keeps its size
        times the zoom (the shear is small, so the labelled extent barely changes).
    points : ndarray, float64 (m, 2)
        The points of the kept boxes.
    """
    p = params or AugmentParams()
    h, w = image.shape
    boxes = np.asarray(boxes, np.float64).reshape(-1, 4)
    points = np.asarray(points, np.float64).reshape(-1, 2)
    # flips as an affine map on pixel centres: x -> w - 1 - x
    flip = np.eye(3)
    if rng.random() < p.hflip:
        flip = np.array([[-1.0, 0, w - 1], [0, 1, 0], [0, 0, 1]]) @ flip
    if rng.random() < p.vflip:
        flip = np.array([[1.0, 0, 0], [0, -1, h - 1], [0, 0, 1]]) @ flip
    z = rng.uniform(*p.zoom)
    sh = rng.uniform(-p.shear, p.shear)
    cx, cy = (w - 1) / 2, (h - 1) / 2
    tx, ty = rng.uniform(-p.shift, p.shift) * w, rng.uniform(-p.shift, p.shift) * h
    to_origin = np.array([[1.0, 0, -cx], [0, 1, -cy], [0, 0, 1]])
    back = np.array([[1.0, 0, cx + tx], [0, 1, cy + ty], [0, 0, 1]])
    zoom_shear = np.array([[z, z * sh, 0], [0, z, 0], [0, 0, 1]])
    m = back @ zoom_shear @ to_origin @ flip
    out = cv2.warpAffine(
        np.asarray(image, np.float32),
        m[:2],
        (w, h),
        flags=cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_REPLICATE,
    )

    def move(xy: np.ndarray) -> np.ndarray:
        return xy @ m[:2, :2].T + m[:2, 2]

    centres = move((boxes[:, :2] + boxes[:, 2:]) / 2)
    half = (boxes[:, 2:] - boxes[:, :2]) * z / 2
    new_points = move(points)
    inside = (
        (centres[:, 0] >= 0) & (centres[:, 0] <= w - 1) & (centres[:, 1] >= 0)
        & (centres[:, 1] <= h - 1)
    )  # fmt: skip
    new_boxes = np.concatenate([centres - half, centres + half], axis=1)[inside]
    new_boxes[:, [0, 2]] = np.clip(new_boxes[:, [0, 2]], 0, w)
    new_boxes[:, [1, 3]] = np.clip(new_boxes[:, [1, 3]], 0, h)

    gain = rng.uniform(*p.gain)
    offset = rng.uniform(-p.offset, p.offset)
    gamma = rng.uniform(*p.gamma)
    out = np.clip(out * gain + offset, 0, 255)
    out = 255.0 * (out / 255.0) ** gamma
    sigma = rng.uniform(*p.noise)
    if sigma > 0:
        out = out + rng.normal(0.0, sigma, out.shape)
    return np.clip(out, 0, 255).astype(np.float32), new_boxes, new_points[inside]
