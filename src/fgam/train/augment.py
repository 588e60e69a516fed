"""Random augmentation of a training image with its boxes and points moved consistently.

Geometry: horizontal and vertical flips, then one affine warp (zoom, shear and a small
shift about the image centre). Photometry: a gain, an offset and a gamma on the grey
levels, then, in a share of the images, glare, then Gaussian noise. Borders replicate the
edge pixels, so a warp never mirrors an object into view without its label.

Glare is made as the camera makes it: light from a lamp, the sun or a reflection of the
work light adds to the scene before the sensor, and the sensor clips at its white level.
Each glare is one to three smooth components, a blob (an elliptical Gaussian) or a streak
(a Gaussian ridge along a segment, as a reflected tube or a lens flare draws it), centred
on a labelled point half the time and anywhere otherwise. A component of profile ``G``
(peak 1) turns a grey level ``I`` into ``I (1 + m G) + a G``: shiny metal brightens
most (``m``) and a veil of stray light lifts everything (``a``). The core of each
component goes above 255 and the final clip makes it a white plateau; the noise is added
before that clip, as the sensor's noise comes before its converter, so a clipped pixel
stays at 255. Boxes and points are not changed: a tip under glare is still labelled, and
the detector learns to find it from what remains around it.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import cv2
import numpy as np

__all__ = ["AugmentParams", "add_glare", "augment", "random_crop"]


@dataclass(frozen=True)
class AugmentParams:
    """Ranges of the random transforms (each drawn uniformly).

    Attributes
    ----------
    hflip, vflip : float
        Probabilities of a horizontal and a vertical flip.
    zoom, shear, shift : tuple of float, float, float
        Zoom factor range; shear and shift (a fraction of the side) drawn in ``[-v, v]``.
    gain, offset, gamma : tuple of float, float, tuple of float
        Photometric gain range, offset in grey levels drawn in ``[-v, v]``, gamma range.
    noise : tuple of float
        Range of the standard deviation of the Gaussian noise, in grey levels.
    glare_rate : float
        Share of the images that get glare (0 turns it off and draws nothing from the
        generator, so the output is exactly that of the augmentation without glare).
        The default 0.3 puts glare in about 30 of every 100 training images, many times
        the share of glared scenes in the bundled data (10 of 159), so the detector sees
        clipped tips in every epoch without learning that glare is the normal view.
    glare_size : tuple of float
        Range of a glare component's size as a fraction of the image's shorter side: a
        blob's larger sigma (the smaller is 1/3 to 1 times it); a streak's sigma across
        is a quarter of it and its length 1 to 2.5 times it.
    glare_gain : tuple of float
        Range of ``m``, the multiplicative brightening at the glare's peak.
    glare_veil : tuple of float
        Range of ``a``, the light added at the glare's peak in grey levels. With the
        defaults every component's peak clips where the grey level is 37 or more, as
        ``37 * 1.5 + 200 >= 255``.
    """

    hflip: float = 0.5
    vflip: float = 0.5
    zoom: tuple[float, float] = (0.85, 1.15)
    shear: float = 0.1
    shift: float = 0.08
    gain: tuple[float, float] = (0.7, 1.3)
    offset: float = 25.0
    gamma: tuple[float, float] = (0.8, 1.25)
    noise: tuple[float, float] = (0.0, 6.0)
    glare_rate: float = 0.3
    glare_size: tuple[float, float] = (0.03, 0.25)
    glare_gain: tuple[float, float] = (0.5, 3.0)
    glare_veil: tuple[float, float] = (200.0, 500.0)


def augment(
    image: np.ndarray,
    boxes: np.ndarray,
    points: np.ndarray,
    rng: np.random.Generator,
    params: AugmentParams | None = None,
    crop: tuple[int, int] | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Apply one random augmentation, optionally to a random crop of the image.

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
    crop : tuple of int, optional
        ``(height, width)``: after the geometry, cut a random crop (see
        :func:`random_crop`) and apply the photometry, glare and noise to it alone, at a
        fraction of the cost of the whole image. Glare keeps the whole image's scale.

    Returns
    -------
    image : ndarray, float32 (H, W) or the crop's shape, grey levels clipped to [0, 255]
    boxes : ndarray, float64 (m, 4)
        Boxes whose centre stays inside the image (or crop), clipped to it; a box keeps
        its size times the zoom (the shear is small, so the labelled extent barely
        changes).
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
    kept_points = new_points[inside]
    if crop is not None:
        out, new_boxes, kept_points = random_crop(out, new_boxes, kept_points, crop, rng)

    gain = rng.uniform(*p.gain)
    offset = rng.uniform(-p.offset, p.offset)
    gamma = rng.uniform(*p.gamma)
    out = np.clip(out * gain + offset, 0, 255)
    out = 255.0 * (out / 255.0) ** gamma
    sigma = rng.uniform(*p.noise)
    noise = rng.normal(0.0, sigma, out.shape) if sigma > 0 else None
    if p.glare_rate > 0 and rng.random() < p.glare_rate:
        out = add_glare(out, kept_points, rng, p, scale=min(h, w))
    if noise is not None:
        out = out + noise
    return np.clip(out, 0, 255).astype(np.float32), new_boxes, kept_points


def random_crop(
    image: np.ndarray,
    boxes: np.ndarray,
    points: np.ndarray,
    crop: tuple[int, int],
    rng: np.random.Generator,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A random `crop` ``(height, width)`` of the image, centred near a box 4 times in 5.

    Boxes whose centre leaves the crop are dropped with their points; the others are
    clipped to it (their points are not: a point may lie just outside).
    """
    h, w = image.shape
    ch, cw = crop
    if boxes.shape[0] and rng.random() < 0.8:
        j = int(rng.integers(boxes.shape[0]))
        c = (boxes[j, :2] + boxes[j, 2:]) / 2
        x0 = int(np.clip(rng.integers(int(c[0]) - cw + 1, int(c[0]) + 1), 0, w - cw))
        y0 = int(np.clip(rng.integers(int(c[1]) - ch + 1, int(c[1]) + 1), 0, h - ch))
    else:
        x0, y0 = int(rng.integers(0, w - cw + 1)), int(rng.integers(0, h - ch + 1))
    out = image[y0 : y0 + ch, x0 : x0 + cw]
    b = boxes - np.array([x0, y0, x0, y0], np.float64)
    centre = (b[:, :2] + b[:, 2:]) / 2
    keep = (centre[:, 0] >= 0) & (centre[:, 0] < cw) & (centre[:, 1] >= 0) & (centre[:, 1] < ch)
    b = b[keep]
    b[:, [0, 2]] = np.clip(b[:, [0, 2]], 0, cw)
    b[:, [1, 3]] = np.clip(b[:, [1, 3]], 0, ch)
    return out, b, points[keep] - np.array([x0, y0], np.float64)


#: A glare component is computed out to this many sigmas (exp(-0.5 * 3.7**2) < 0.0011).
_REACH = 3.7

_Profile = Callable[[np.ndarray, np.ndarray], np.ndarray]


def _blob(size: float, rng: np.random.Generator) -> tuple[_Profile, float]:
    """An elliptical Gaussian of larger sigma `size`, aspect up to 3, at a random angle.

    Returns the profile, a function of the pixel offsets ``(dx, dy)`` from its centre
    with peak 1, and the distance from the centre beyond which it is negligible.
    """
    sx, sy = size, size * rng.uniform(1 / 3, 1.0)
    a = rng.uniform(0.0, np.pi)
    c, s = np.cos(a), np.sin(a)

    def profile(dx: np.ndarray, dy: np.ndarray) -> np.ndarray:
        u, v = dx * c + dy * s, dy * c - dx * s
        return np.exp(-0.5 * ((u / sx) ** 2 + (v / sy) ** 2))

    return profile, _REACH * sx


def _streak(size: float, rng: np.random.Generator) -> tuple[_Profile, float]:
    """A Gaussian ridge of sigma `size` / 4 across, along a segment 1 to 2.5 `size` long.

    Returns the profile and its reach, as :func:`_blob` does.
    """
    width = size / 4
    half = 0.5 * width * rng.uniform(4.0, 10.0)
    a = rng.uniform(0.0, np.pi)
    c, s = np.cos(a), np.sin(a)

    def profile(dx: np.ndarray, dy: np.ndarray) -> np.ndarray:
        along, across = dx * c + dy * s, dy * c - dx * s
        beyond = np.maximum(np.abs(along) - half, 0.0)
        return np.exp(-0.5 * ((across / width) ** 2 + (beyond / width) ** 2))

    return profile, half + _REACH * width


def add_glare(
    image: np.ndarray,
    points: np.ndarray,
    rng: np.random.Generator,
    params: AugmentParams | None = None,
    scale: float | None = None,
) -> np.ndarray:
    """Add one random glare (1 to 3 blobs or streaks) to a grey image.

    Parameters
    ----------
    image : ndarray, shape (H, W)
        Grey levels (float); not modified.
    points : ndarray, shape (n, 2)
        ``(x, y)`` of the labelled points: each component is centred near one of them
        with probability 1/2 (within about its own width), else anywhere in the image.
    rng : numpy Generator
    params : AugmentParams, optional
        Supplies ``glare_size``, ``glare_gain`` and ``glare_veil``.
    scale : float, optional
        The side that ``glare_size`` is a fraction of; default the image's shorter side
        (pass the whole image's when `image` is a crop of it).

    Returns
    -------
    ndarray, float32 (H, W)
        The image with the glare added, not clipped: the core of the glare lies above
        255, where the caller's clip to the sensor's white level flattens it.
    """
    p = params or AugmentParams()
    h, w = image.shape
    points = np.asarray(points, np.float64).reshape(-1, 2)
    out = np.array(image, np.float32)
    for _ in range(int(rng.integers(1, 4))):
        size = rng.uniform(*p.glare_size) * (min(h, w) if scale is None else scale)
        if len(points) and rng.random() < 0.5:
            centre = points[int(rng.integers(len(points)))] + rng.normal(0.0, 0.5 * size, 2)
        else:
            centre = np.array([rng.uniform(0, w - 1), rng.uniform(0, h - 1)])
        profile, reach = (_blob if rng.random() < 0.6 else _streak)(size, rng)
        gain = rng.uniform(*p.glare_gain)
        veil = rng.uniform(*p.glare_veil)
        x0, x1 = max(int(centre[0] - reach), 0), min(int(centre[0] + reach) + 2, w)
        y0, y1 = max(int(centre[1] - reach), 0), min(int(centre[1] + reach) + 2, h)
        if x0 >= x1 or y0 >= y1:
            continue
        dy, dx = np.ogrid[y0:y1, x0:x1]
        g = profile(dx - centre[0], dy - centre[1]).astype(np.float32)
        patch = out[y0:y1, x0:x1]
        out[y0:y1, x0:x1] = patch * (1.0 + np.float32(gain) * g) + np.float32(veil) * g
    return out
