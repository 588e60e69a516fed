"""Synthetic shelf-corner scenes: a camera looking down on a sleeve and the rods welded to it.

The factory images of the paper are confidential, so fgam renders its own: 8-bit grayscale
``1024 x 1280`` images of a hollow cylindrical sleeve (about 160 px across, wall about 13 px)
seen from above, two steel rods (about 32 px across) arriving from one side and ending against
it, and distractors that look locally like a rod end: frame rods ending in the open or against
a fixture block, rods passing by. The light is uneven, the lens vignettes and blurs slightly,
the sensor is noisy, weld spatter and dust lie around, and now and then a region is
overexposed.

Every shape is drawn from its exact signed distance with a one-pixel box filter (coverage
``clip(0.5 - d, 0, 1)``, pixel centres at integers), so an edge sits where the geometry puts
it to a small fraction of a pixel and the labels are sub-pixel exact. The labelled point is
the middle of a rod's end face where it meets the sleeve. The boxes are drawn as a person
draws them in a labelling tool: loose, of varying size, their centres off the point.

Everything an image shows is a function of ``(seed, index)`` alone (:func:`scene_rng`).
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from fgam._atomic import atomic_write_with
from fgam._progress import progress
from fgam.dataset import CATEGORY, Annotation, Dataset, ImageRecord, save_coco

__all__ = [
    "IMAGE_SIZE",
    "SIDES",
    "GLARE_DEFAULT",
    "check_glare",
    "SceneLabel",
    "Scene",
    "scene_rng",
    "render_scene",
    "write_synthetic_dataset",
]

IMAGE_SIZE = (1024, 1280)
"""``(height, width)`` of a rendered scene."""

SIDES = ("left", "top", "right", "bottom")
"""Where the labelled rods come from; the rods point along ``(cos a, sin a)``, a = 0, 90, ..."""

_SLEEVE_RADIUS = 80.0
_SLEEVE_WALL = 13.0
_ROD_RADIUS = 16.0

GLARE_DEFAULT = 0.05
"""Default share of scenes with an overexposed glare (the bundled model's dataset has it)."""


def check_glare(glare: float) -> float:
    """`glare` as a float if it is a probability in ``[0, 1]``; else ValueError."""
    if isinstance(glare, bool) or not isinstance(glare, (int, float, np.integer, np.floating)):
        raise ValueError(f"glare must be a number in [0, 1], got {glare!r}")
    if not 0.0 <= float(glare) <= 1.0:
        raise ValueError(f"glare must be in [0, 1], got {glare!r}")
    return float(glare)


@dataclass(frozen=True)
class SceneLabel:
    """One labelled weld point of a scene.

    Attributes
    ----------
    bbox : tuple of float
        COCO ``(x, y, w, h)`` of the loose box around the point.
    point : tuple of float
        ``(x, y)`` of the middle of the rod's end face (pixel centres at integers).
    direction : tuple of float
        Unit vector along the rod, pointing from the rod towards the sleeve.
    """

    bbox: tuple[float, float, float, float]
    point: tuple[float, float]
    direction: tuple[float, float]


@dataclass(frozen=True)
class Scene:
    """A rendered scene.

    Attributes
    ----------
    image : numpy.ndarray
        uint8 ``(1024, 1280)`` grayscale image.
    labels : tuple of SceneLabel
        The two labelled points (rod ends at the sleeve).
    distractors : tuple of tuple of float
        ``(x, y)`` of the rod ends in view that are not at the sleeve (free, or against a
        fixture block), all at least 86 px from the labelled points.
    side : str
        Which side of the sleeve the labelled rods come from (one of :data:`SIDES`).
    overexposed : bool
        Whether an overexposed glare was added.
    """

    image: np.ndarray
    labels: tuple[SceneLabel, ...]
    distractors: tuple[tuple[float, float], ...]
    side: str
    overexposed: bool

    def __iter__(self):
        """Unpack as ``image, [(bbox, point), ...]``."""
        return iter((self.image, [(lab.bbox, lab.point) for lab in self.labels]))


@dataclass
class _Layer:
    """A drawn object: coverage and grey value on the crop ``[y0:y1, x0:x1]``."""

    y0: int
    y1: int
    x0: int
    x1: int
    coverage: np.ndarray
    value: np.ndarray
    casts_shadow: bool = True


def scene_rng(seed: int, index: int) -> np.random.Generator:
    """The random generator of scene `index` of the dataset drawn with `seed`."""
    if seed < 0 or index < 0:
        raise ValueError(f"seed and index must be non-negative, got seed={seed}, index={index}")
    return np.random.default_rng([int(seed), int(index)])


def _crop_grid(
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


def _coverage(sd: np.ndarray) -> np.ndarray:
    """Box-filtered coverage of a pixel by the shape whose signed distance is `sd` (< 0 inside)."""
    return np.clip(0.5 - sd, 0.0, 1.0)


def _rod_layer(
    rng: np.random.Generator,
    tip: tuple[float, float],
    direction: tuple[float, float],
    radius: float,
    length: float,
    light: np.ndarray,
    shape: tuple[int, int],
) -> _Layer | None:
    """A steel rod ending with a flat face whose middle is `tip`, lying along `direction`.

    The rod occupies ``-length <= along <= 0``, ``|across| <= radius`` where ``along`` is
    measured from `tip` along `direction`; it is shaded as a cylinder lit from `light`.
    """
    px, py = tip
    dx, dy = direction
    sx, sy = px - dx * length, py - dy * length
    pad = radius + 2.0
    grid = _crop_grid(
        (min(px, sx) - pad, min(py, sy) - pad, max(px, sx) + pad, max(py, sy) + pad), shape
    )
    if grid is None:
        return None
    y0, y1, x0, x1, xs, ys = grid
    rx, ry = xs - np.float32(px), ys - np.float32(py)
    along = rx * np.float32(dx) + ry * np.float32(dy)
    across = ry * np.float32(dx) - rx * np.float32(dy)
    sd = np.maximum(np.maximum(np.abs(across) - np.float32(radius), along), -length - along)
    cov = _coverage(sd)
    if not cov.any():
        return None
    u = np.clip(across / np.float32(radius), -1.0, 1.0)
    nz = np.sqrt(1.0 - u * u)
    # Surface normal (u * n_across, nz); n_across = (-dy, dx) in the image plane.
    l_across = np.float32(-dy * light[0] + dx * light[1])
    ndotl = np.maximum(u * l_across + nz * np.float32(light[2]), 0.0)
    half = light + np.array([0.0, 0.0, 1.0])
    half /= np.linalg.norm(half)
    h_across = np.float32(-dy * half[0] + dx * half[1])
    ndoth = np.maximum(u * h_across + nz * np.float32(half[2]), 0.0)
    albedo = rng.uniform(70.0, 110.0)
    spec = rng.uniform(60.0, 120.0)
    value = albedo * (0.35 + 0.9 * ndotl) + spec * ndoth ** rng.uniform(18.0, 40.0)
    # Drawing marks along the rod, a slow variation along it, a slightly dark cut edge.
    f = rng.uniform(0.6, 1.4, 3)
    ph = rng.uniform(0.0, 2 * np.pi, 3)
    marks = sum(np.sin(across * np.float32(f[i]) + np.float32(ph[i])) for i in range(3))
    value = value + rng.uniform(1.5, 3.5) * marks
    value *= 1.0 + 0.04 * np.sin(along * np.float32(rng.uniform(0.01, 0.03)) + rng.uniform(0, 6))
    value *= 1.0 - 0.12 * np.exp(np.minimum(along, 0.0) / np.float32(1.2))
    return _Layer(y0, y1, x0, x1, cov, value.astype(np.float32))


def _block_layer(
    rng: np.random.Generator,
    centre: tuple[float, float],
    direction: tuple[float, float],
    half_along: float,
    half_across: float,
    shape: tuple[int, int],
) -> _Layer | None:
    """A fixture block: a bevelled rectangle aligned with `direction`."""
    cx, cy = centre
    dx, dy = direction
    ext = abs(dx) * half_along + abs(dy) * half_across, abs(dy) * half_along + abs(dx) * half_across
    grid = _crop_grid((cx - ext[0] - 2, cy - ext[1] - 2, cx + ext[0] + 2, cy + ext[1] + 2), shape)
    if grid is None:
        return None
    y0, y1, x0, x1, xs, ys = grid
    rx, ry = xs - np.float32(cx), ys - np.float32(cy)
    along = rx * np.float32(dx) + ry * np.float32(dy)
    across = ry * np.float32(dx) - rx * np.float32(dy)
    sd = np.maximum(np.abs(along) - np.float32(half_along), np.abs(across) - half_across)
    cov = _coverage(sd)
    base = rng.uniform(90.0, 160.0)
    tilt = rng.uniform(-0.15, 0.15, 2) / max(half_along, half_across)
    value = base * (1.0 + along * np.float32(tilt[0]) + across * np.float32(tilt[1]))
    value *= 1.0 - 0.3 * np.exp(np.minimum(sd, 0.0) / np.float32(2.0))
    return _Layer(y0, y1, x0, x1, cov, value.astype(np.float32))


def _sleeve_layers(
    rng: np.random.Generator, centre: tuple[float, float], radius: float, wall: float, shape
) -> list[_Layer]:
    """The sleeve seen from above: the dark hole, then the bright ring of its top face."""
    cx, cy = centre
    grid = _crop_grid((cx - radius - 2, cy - radius - 2, cx + radius + 2, cy + radius + 2), shape)
    if grid is None:
        return []
    y0, y1, x0, x1, xs, ys = grid
    rx, ry = xs - np.float32(cx), ys - np.float32(cy)
    r = np.sqrt(rx * rx + ry * ry)
    ang = np.arctan2(ry, rx)
    inner = radius - wall
    hole_cov = _coverage(r - np.float32(inner))
    wall_dir = rng.uniform(-np.pi, np.pi)
    hole = rng.uniform(15.0, 35.0) + rng.uniform(25.0, 60.0) * np.exp(
        -np.maximum(inner - r, 0.0) / np.float32(6.0)
    ) * (0.5 + 0.5 * np.cos(ang - np.float32(wall_dir)))
    ring_cov = _coverage(np.maximum(r - np.float32(radius), np.float32(inner) - r))
    base = rng.uniform(140.0, 190.0)
    ring = base * (1.0 + 0.03 * np.sin(r * np.float32(rng.uniform(1.5, 3.0)) + rng.uniform(0, 6)))
    ring *= 1.0 - 0.35 * np.exp(-np.maximum(radius - r, 0.0) / np.float32(1.5))
    ring *= 1.0 - 0.3 * np.exp(-np.maximum(r - inner, 0.0) / np.float32(1.5))
    glint_ang = rng.uniform(-np.pi, np.pi)
    dang = np.angle(np.exp(1j * (ang - glint_ang)))
    mid = np.float32(radius - wall / 2)
    ring = ring + rng.uniform(40.0, 90.0) * np.exp(-((dang / 0.3) ** 2) - ((r - mid) / 3.0) ** 2)
    return [
        _Layer(y0, y1, x0, x1, hole_cov, hole.astype(np.float32), casts_shadow=False),
        _Layer(y0, y1, x0, x1, ring_cov, ring.astype(np.float32)),
    ]


def _upsampled_noise(rng: np.random.Generator, low: tuple[int, int], shape) -> np.ndarray:
    """Smooth random field: white noise on a `low` grid, cubic-resized to `shape`."""
    small = rng.standard_normal(low, dtype=np.float32)
    return cv2.resize(small, (shape[1], shape[0]), interpolation=cv2.INTER_CUBIC)


def _background(rng: np.random.Generator, shape: tuple[int, int]) -> np.ndarray:
    """The fixture plate: grey steel with blotches, brushing marks and a few drilled holes."""
    h, w = shape
    plate = np.full(shape, rng.uniform(50.0, 95.0), np.float32)
    plate += 10.0 * _upsampled_noise(rng, (8, 10), shape)
    plate += 3.0 * _upsampled_noise(rng, (64, 80), shape)
    streaks = _upsampled_noise(rng, (256, 16), shape) if rng.random() < 0.5 else None
    if streaks is None:
        streaks = _upsampled_noise(rng, (16, 320), shape)
    plate += 3.0 * streaks
    for _ in range(int(rng.integers(0, 4))):
        cx, cy = rng.uniform(0, w), rng.uniform(0, h)
        rad = rng.uniform(8.0, 20.0)
        grid = _crop_grid((cx - rad - 2, cy - rad - 2, cx + rad + 2, cy + rad + 2), shape)
        if grid is None:
            continue
        y0, y1, x0, x1, xs, ys = grid
        r = np.sqrt((xs - np.float32(cx)) ** 2 + (ys - np.float32(cy)) ** 2)
        cov = _coverage(r - np.float32(rad))
        inside = np.float32(rng.uniform(10.0, 30.0)) + 30.0 * np.exp(-(rad - r) / 3.0)
        sub = plate[y0:y1, x0:x1]
        plate[y0:y1, x0:x1] = sub * (1 - cov) + inside * cov
    return plate


def _segment_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> float:
    """Distance from point `p` to the segment ``a-b``."""
    ab = b - a
    t = float(np.clip(np.dot(p - a, ab) / max(float(np.dot(ab, ab)), 1e-9), 0.0, 1.0))
    return float(np.linalg.norm(p - (a + t * ab)))


def _segments_distance(a: np.ndarray, b: np.ndarray, c: np.ndarray, e: np.ndarray) -> float:
    """Distance between the segments ``a-b`` and ``c-e`` (they do not cross) or 0 (they do)."""

    def orient(p, q, r):
        return float(np.sign((q[0] - p[0]) * (r[1] - p[1]) - (q[1] - p[1]) * (r[0] - p[0])))

    if orient(a, b, c) * orient(a, b, e) < 0 and orient(c, e, a) * orient(c, e, b) < 0:
        return 0.0
    return min(
        _segment_distance(a, c, e),
        _segment_distance(b, c, e),
        _segment_distance(c, a, b),
        _segment_distance(e, a, b),
    )


def _unit(angle: float) -> tuple[float, float]:
    return math.cos(angle), math.sin(angle)


def _draw_specks(
    canvas: np.ndarray,
    centres: np.ndarray,
    radii: np.ndarray,
    values: np.ndarray,
) -> None:
    """Composite small anti-aliased discs (spatter, dust) onto `canvas` in place."""
    for (cx, cy), rad, val in zip(centres, radii, values, strict=True):
        grid = _crop_grid((cx - rad - 1, cy - rad - 1, cx + rad + 1, cy + rad + 1), canvas.shape)
        if grid is None:
            continue
        y0, y1, x0, x1, xs, ys = grid
        r = np.sqrt((xs - np.float32(cx)) ** 2 + (ys - np.float32(cy)) ** 2)
        cov = _coverage(r - np.float32(rad))
        sub = canvas[y0:y1, x0:x1]
        canvas[y0:y1, x0:x1] = sub * (1 - cov) + np.float32(val) * cov


def _box_around(
    rng: np.random.Generator, point: tuple[float, float], shape: tuple[int, int]
) -> tuple[float, float, float, float]:
    """A loose box as a person draws it: 84-124 px a side, centre up to 18 px off the point."""
    bw, bh = rng.uniform(84.0, 124.0, 2)
    off_r = 18.0 * math.sqrt(rng.random())
    off_a = rng.uniform(0, 2 * np.pi)
    cx, cy = point[0] + off_r * math.cos(off_a), point[1] + off_r * math.sin(off_a)
    x0 = min(max(cx - bw / 2, 0.0), shape[1] - bw)
    y0 = min(max(cy - bh / 2, 0.0), shape[0] - bh)
    return round(x0, 2), round(y0, 2), round(bw, 2), round(bh, 2)


def render_scene(
    rng: np.random.Generator,
    size: tuple[int, int] = IMAGE_SIZE,
    *,
    glare: float = GLARE_DEFAULT,
) -> Scene:
    """Render one shelf-corner scene.

    Parameters
    ----------
    rng : numpy.random.Generator
        Source of every random choice (see :func:`scene_rng`).
    size : tuple of int
        ``(height, width)``; the default is the camera's ``(1024, 1280)``. Smaller sizes
        (at least 400 x 400) are for tests.
    glare : float
        Probability, in ``[0, 1]``, that the scene gets an overexposed glare (default
        :data:`GLARE_DEFAULT`). One uniform draw ``u`` decides (glare if ``u < glare``),
        so a scene whose decision is the same under two values of `glare` is the same
        image under both: raising `glare` adds glares and leaves the other scenes as they are.

    Returns
    -------
    Scene
        The uint8 image, its two labelled points with their boxes, and where the
        distractor rod ends are.
    """
    glare = check_glare(glare)
    h, w = int(size[0]), int(size[1])
    if h < 400 or w < 400:
        raise ValueError(f"size must be at least (400, 400), got {size}")
    shape = (h, w)
    scale = rng.uniform(0.95, 1.05)
    side_index = int(rng.integers(0, 4))
    angle = side_index * np.pi / 2 + np.deg2rad(rng.uniform(-3.0, 3.0))
    d = _unit(angle)
    n = (-d[1], d[0])
    centre = (w / 2 + rng.uniform(-60, 60), h / 2 + rng.uniform(-60, 60))
    radius, wall, rod_r = _SLEEVE_RADIUS * scale, _SLEEVE_WALL * scale, _ROD_RADIUS * scale
    # A ring light around the lens (the paper's set-up) lights nearly along the optical axis.
    light = np.array([*rng.uniform(-0.1, 0.1, 2), 1.0])
    light /= np.linalg.norm(light)

    # The two labelled rods: parallel, one each side of the sleeve's axis, ending against it.
    tips = []
    for sign in (-1.0, 1.0):
        offset = sign * rng.uniform(42.0, 47.0) * scale
        gap = rng.uniform(0.2, 1.2)
        back = math.sqrt(radius**2 - (abs(offset) - rod_r) ** 2) + gap
        tips.append(
            (centre[0] + n[0] * offset - d[0] * back, centre[1] + n[1] * offset - d[1] * back)
        )

    layers: list[_Layer] = []
    keep_clear = [np.array(t) for t in tips]
    c_arr = np.array(centre)

    # Distractors: rods ending in the open or against a fixture block, rods passing by.
    distractor_tips: list[tuple[float, float]] = []
    drawn: list[tuple[np.ndarray, np.ndarray]] = []
    n_wanted = int(rng.integers(2, 5))
    for _ in range(40):
        if len(drawn) >= n_wanted:
            break
        t = np.array([rng.uniform(60, w - 60), rng.uniform(60, h - 60)])
        dd = _unit(int(rng.integers(0, 4)) * np.pi / 2 + np.deg2rad(rng.uniform(-4.0, 4.0)))
        length = rng.uniform(150.0, 700.0)
        start = t - np.array(dd) * length
        with_block = rng.random() < 0.4
        reach = t + np.array(dd) * (120.0 if with_block else 0.0)
        if min(np.linalg.norm(t - k) for k in keep_clear + [c_arr]) < 170:
            continue
        if _segment_distance(c_arr, start, reach) < radius + rod_r + 25:
            continue
        if any(_segment_distance(k, start, reach) < rod_r + 70 for k in keep_clear):
            continue
        if any(_segments_distance(start, reach, a, b) < 2 * rod_r + 90 for a, b in drawn):
            continue
        rod = _rod_layer(rng, (t[0], t[1]), dd, rod_r * rng.uniform(0.9, 1.1), length, light, shape)
        if rod is None:
            continue
        layers.append(rod)
        if with_block:
            ha, hc = rng.uniform(25.0, 55.0), rng.uniform(40.0, 80.0)
            gap = rng.uniform(0.3, 2.0)
            bc = (t[0] + dd[0] * (gap + ha), t[1] + dd[1] * (gap + ha))
            block = _block_layer(rng, bc, dd, ha, hc, shape)
            if block is not None:
                layers.append(block)
        distractor_tips.append((float(t[0]), float(t[1])))
        if 0 <= start[0] < w and 0 <= start[1] < h:  # its other end, in the open
            distractor_tips.append((float(start[0]), float(start[1])))
        keep_clear.append(t)
        drawn.append((start, reach))
    if rng.random() < 0.6:  # a frame rod passing by, beside the sleeve
        dd = _unit(
            angle + (np.pi / 2 if rng.random() < 0.5 else 0.0) + np.deg2rad(rng.uniform(-2, 2))
        )
        nn = np.array([-dd[1], dd[0]])
        off = (radius + rod_r + rng.uniform(60.0, 250.0)) * (1 if rng.random() < 0.5 else -1)
        mid = c_arr + nn * off
        far = mid + np.array(dd) * 2000.0
        start, end = mid - np.array(dd) * 2000.0, far
        if all(_segment_distance(k, start, end) > rod_r + 40 for k in keep_clear):
            rod = _rod_layer(rng, (far[0], far[1]), dd, rod_r, 4000.0, light, shape)
            if rod is not None:
                layers.insert(0, rod)

    layers.extend(_sleeve_layers(rng, centre, radius, wall, shape))
    for t in tips:
        rod = _rod_layer(rng, t, d, rod_r, 3000.0, light, shape)
        if rod is not None:
            layers.append(rod)

    # Plate, soft shadows of everything standing on it, then the objects.
    canvas = _background(rng, shape)
    shadow = np.zeros(shape, np.float32)
    sdx, sdy = (int(round(v)) for v in -light[:2] / light[2] * rng.uniform(10.0, 20.0))
    for layer in layers:
        if not layer.casts_shadow:
            continue
        ya, yb = max(0, layer.y0 + sdy), min(h, layer.y1 + sdy)
        xa, xb = max(0, layer.x0 + sdx), min(w, layer.x1 + sdx)
        if ya >= yb or xa >= xb:
            continue
        src = layer.coverage[
            ya - layer.y0 - sdy : yb - layer.y0 - sdy, xa - layer.x0 - sdx : xb - layer.x0 - sdx
        ]
        np.maximum(shadow[ya:yb, xa:xb], src, out=shadow[ya:yb, xa:xb])
    shadow = cv2.GaussianBlur(shadow, (0, 0), rng.uniform(4.0, 8.0))
    canvas *= 1.0 - rng.uniform(0.35, 0.6) * shadow
    for layer in layers:
        sub = canvas[layer.y0 : layer.y1, layer.x0 : layer.x1]
        sub *= 1.0 - layer.coverage
        sub += layer.coverage * layer.value

    # Weld spatter (dark beads with a glint, mostly around the joint) kept off the tips.
    n_spatter = int(rng.integers(15, 70))
    spread = np.where(rng.random(n_spatter) < 0.7, 110.0, 400.0)[:, None]
    pts = c_arr + rng.standard_normal((n_spatter, 2)) * spread
    ok = np.min(np.linalg.norm(pts[:, None, :] - np.array(tips)[None], axis=2), axis=1) > 8.0
    pts = pts[ok]
    radii = rng.uniform(0.8, 2.8, len(pts))
    _draw_specks(canvas, pts, radii, rng.uniform(20.0, 55.0, len(pts)))
    glint = rng.random(len(pts)) < 0.5
    _draw_specks(
        canvas,
        pts[glint] - radii[glint, None] * 0.3,
        radii[glint] * 0.35,
        rng.uniform(160.0, 230.0, int(glint.sum())),
    )

    # Uneven light and vignetting.
    light_field = 1.0 + 0.18 * _upsampled_noise(rng, (3, 4), shape)
    gx, gy = rng.uniform(-0.2, 0.2, 2)
    yy, xx = np.mgrid[0:h:16, 0:w:16].astype(np.float32)
    xn, yn = (xx - w / 2) / (w / 2), (yy - h / 2) / (h / 2)
    vc = rng.uniform(-0.2, 0.2, 2)
    vig = (1.0 - rng.uniform(0.15, 0.35) * ((xn - vc[0]) ** 2 + (yn - vc[1]) ** 2) / 2) ** 2
    low = vig * (1.0 + gx * xn + gy * yn)
    light_field *= cv2.resize(low, (w, h), interpolation=cv2.INTER_LINEAR)
    canvas *= light_field * np.float32(rng.uniform(0.85, 1.2))

    overexposed = bool(rng.random() < glare)
    if overexposed:
        gc = np.array(tips[int(rng.integers(0, 2))]) if rng.random() < 0.5 else c_arr
        gc = gc + rng.uniform(-80, 80, 2)
        gs = rng.uniform(50.0, 160.0)
        grid = _crop_grid((gc[0] - 3 * gs, gc[1] - 3 * gs, gc[0] + 3 * gs, gc[1] + 3 * gs), shape)
        if grid is not None:
            y0, y1, x0, x1, xs, ys = grid
            r2 = ((xs - np.float32(gc[0])) ** 2 + (ys - np.float32(gc[1])) ** 2) / np.float32(gs**2)
            boost = np.float32(rng.uniform(1.5, 4.0)) * np.exp(-r2)
            canvas[y0:y1, x0:x1] *= 1.0 + boost  # metal saturates first

    # Dust: bright specks, and soft dark blobs out of focus on the window.
    n_dust = int(rng.integers(10, 60))
    dust = np.column_stack([rng.uniform(0, w, n_dust), rng.uniform(0, h, n_dust)])
    ok = np.min(np.linalg.norm(dust[:, None, :] - np.array(tips)[None], axis=2), axis=1) > 6.0
    dust = dust[ok]
    _draw_specks(
        canvas, dust, rng.uniform(0.4, 1.2, len(dust)), rng.uniform(90.0, 170.0, len(dust))
    )
    blobs = np.ones((h // 8, w // 8), np.float32)
    for _ in range(int(rng.integers(0, 5))):
        bx, by, br = rng.uniform(0, w / 8), rng.uniform(0, h / 8), rng.uniform(1.5, 4.0)
        yy8, xx8 = np.ogrid[0 : h // 8, 0 : w // 8]
        blobs -= rng.uniform(0.03, 0.08) * np.exp(-((xx8 - bx) ** 2 + (yy8 - by) ** 2) / br**2)
    canvas *= cv2.resize(blobs, (w, h), interpolation=cv2.INTER_LINEAR)

    # Optics and sensor: slight blur, shot and read noise, 8-bit quantisation.
    canvas = cv2.GaussianBlur(canvas, (0, 0), rng.uniform(0.5, 1.0))
    gain, read = rng.uniform(0.03, 0.1), rng.uniform(1.0, 2.5)
    sigma = np.sqrt(read * read + gain * np.maximum(canvas, 0.0))
    canvas += sigma * rng.standard_normal(shape, dtype=np.float32)
    image = np.clip(np.rint(canvas), 0, 255).astype(np.uint8)

    labels = tuple(
        SceneLabel(
            bbox=_box_around(rng, t, shape),
            point=(float(t[0]), float(t[1])),
            direction=(float(d[0]), float(d[1])),
        )
        for t in tips
    )
    return Scene(image, labels, tuple(distractor_tips), SIDES[side_index], overexposed)


def _write_png(path: Path, image: np.ndarray) -> None:
    def write(tmp: Path) -> None:
        if not cv2.imwrite(str(tmp), image, [cv2.IMWRITE_PNG_COMPRESSION, 1]):
            raise OSError(f"could not write {path}")

    atomic_write_with(path, write)


def write_synthetic_dataset(
    out_dir: str | os.PathLike,
    n: int,
    seed: int,
    *,
    show_progress: bool = False,
    size: tuple[int, int] = IMAGE_SIZE,
    glare: float = GLARE_DEFAULT,
) -> Path:
    """Render `n` scenes into ``out_dir/images/NNNN.png`` and write ``out_dir/annotations.json``.

    Parameters
    ----------
    out_dir : path
        Output folder (created if needed). Existing files of the same names are replaced.
    n : int
        Number of images (at least 1).
    seed : int
        Non-negative seed; image ``i`` depends only on ``(seed, i)``.
    show_progress : bool
        Draw a progress bar on stderr.
    size : tuple of int
        ``(height, width)`` of the images (the camera's by default).
    glare : float
        Share of scenes with an overexposed glare, in ``[0, 1]`` (see :func:`render_scene`).
        A value other than the default is recorded in the COCO ``info`` block.

    Returns
    -------
    pathlib.Path
        The COCO keypoints JSON written (category ``"joint"``, keypoints ``["tip"]``).
    """
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
        raise ValueError(f"n must be a positive integer, got {n!r}")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
    glare = check_glare(glare)
    out = Path(out_dir)
    (out / "images").mkdir(parents=True, exist_ok=True)
    records = []
    ann_id = 1
    for i in progress(range(n), desc="synth", enabled=show_progress):
        scene = render_scene(scene_rng(int(seed), i), size, glare=glare)
        name = f"images/{i:04d}.png"
        _write_png(out / name, scene.image)
        anns = []
        for lab in scene.labels:
            anns.append(Annotation(ann_id, i + 1, CATEGORY["id"], lab.bbox, lab.point))
            ann_id += 1
        records.append(ImageRecord(i + 1, name, size[0], size[1], tuple(anns)))
    dataset = Dataset(out, records, [dict(CATEGORY)])
    info = {"description": f"fgam.synth scenes, seed {int(seed)}", "seed": int(seed), "n": int(n)}
    if glare != GLARE_DEFAULT:
        info["glare"] = glare
    return save_coco(dataset, out / "annotations.json", info=info)
