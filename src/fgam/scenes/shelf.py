"""Family ``shelf``: a camera looking down on a sleeve and the rods welded to it.

The paper's shelf corner: 8-bit grayscale images of a hollow cylindrical sleeve (about 160
px across, wall about 13 px) seen from above, two steel rods (about 32 px across) arriving
from one side and ending against it, and distractors that look locally like a rod end: frame
rods ending in the open or against a fixture block, rods passing by. A ring light lights
nearly along the optical axis; the light is uneven, the lens vignettes and blurs slightly,
the sensor is noisy, weld spatter and dust lie around, and now and then a region is
overexposed. The labelled point is the middle of a rod's end face where it meets the sleeve.

This is the family the bundled model's dataset was rendered with: its ``standard`` look
draws exactly the random numbers it always drew, so ``fgam synth --n 159 --seed 0`` is
byte-identical to the dataset ``models/README.md`` describes.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from fgam.scenes._raster import (
    Layer,
    box_around,
    cast_shadows,
    composite,
    coverage,
    crop_grid,
    draw_specks,
    segment_distance,
    segments_distance,
    sensor,
    unit,
    upsampled_noise,
)
from fgam.scenes._scene import SIDES, Scene, SceneLabel

__all__ = ["ShelfLook", "LOOKS", "render"]

_SLEEVE_RADIUS = 80.0
_SLEEVE_WALL = 13.0
_ROD_RADIUS = 16.0


@dataclass(frozen=True)
class ShelfLook:
    """The ranges a look of the shelf family draws its clutter, light and camera from.

    Integer ranges are ``[low, high)`` as in ``Generator.integers``; float ranges are those
    of ``Generator.uniform``.
    """

    distractors: tuple[int, int]
    """Number of frame rods ending in view."""
    attempts: int
    """Placement tries for them."""
    passing_rod: float
    """Probability of a frame rod passing by."""
    spatter: tuple[int, int]
    dust: tuple[int, int]
    blobs: tuple[int, int]
    """Soft dark blobs out of focus."""
    light_noise: float
    """Amplitude of the smooth unevenness of the light."""
    gradient: float
    """Largest linear gradient of the light across half the image."""
    vignette: tuple[float, float]
    blur: tuple[float, float]
    """Sigma (px) of the lens blur."""
    gain: tuple[float, float]
    """Shot noise: variance per grey level."""
    read: tuple[float, float]
    """Read noise (grey levels)."""
    glare: float
    """Default share of scenes with an overexposed glare."""


LOOKS = {
    "standard": ShelfLook(
        distractors=(2, 5),
        attempts=40,
        passing_rod=0.6,
        spatter=(15, 70),
        dust=(10, 60),
        blobs=(0, 5),
        light_noise=0.18,
        gradient=0.2,
        vignette=(0.15, 0.35),
        blur=(0.5, 1.0),
        gain=(0.03, 0.1),
        read=(1.0, 2.5),
        glare=0.05,
    ),
    "harsh": ShelfLook(
        distractors=(5, 10),
        attempts=160,
        passing_rod=0.9,
        spatter=(50, 160),
        dust=(60, 200),
        blobs=(3, 10),
        light_noise=0.3,
        gradient=0.5,
        vignette=(0.45, 0.75),
        blur=(1.0, 1.8),
        gain=(0.12, 0.3),
        read=(2.5, 5.0),
        glare=0.8,
    ),
}
"""The looks of the family; ``standard`` is the one the bundled model was trained on."""


def _rod_layer(
    rng: np.random.Generator,
    tip: tuple[float, float],
    direction: tuple[float, float],
    radius: float,
    length: float,
    light: np.ndarray,
    shape: tuple[int, int],
) -> Layer | None:
    """A steel rod ending with a flat face whose middle is `tip`, lying along `direction`.

    The rod occupies ``-length <= along <= 0``, ``|across| <= radius`` where ``along`` is
    measured from `tip` along `direction`; it is shaded as a cylinder lit from `light`.
    """
    px, py = tip
    dx, dy = direction
    sx, sy = px - dx * length, py - dy * length
    pad = radius + 2.0
    grid = crop_grid(
        (min(px, sx) - pad, min(py, sy) - pad, max(px, sx) + pad, max(py, sy) + pad), shape
    )
    if grid is None:
        return None
    y0, y1, x0, x1, xs, ys = grid
    rx, ry = xs - np.float32(px), ys - np.float32(py)
    along = rx * np.float32(dx) + ry * np.float32(dy)
    across = ry * np.float32(dx) - rx * np.float32(dy)
    sd = np.maximum(np.maximum(np.abs(across) - np.float32(radius), along), -length - along)
    cov = coverage(sd)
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
    return Layer(y0, y1, x0, x1, cov, value.astype(np.float32))


def _block_layer(
    rng: np.random.Generator,
    centre: tuple[float, float],
    direction: tuple[float, float],
    half_along: float,
    half_across: float,
    shape: tuple[int, int],
) -> Layer | None:
    """A fixture block: a bevelled rectangle aligned with `direction`."""
    cx, cy = centre
    dx, dy = direction
    ext = abs(dx) * half_along + abs(dy) * half_across, abs(dy) * half_along + abs(dx) * half_across
    grid = crop_grid((cx - ext[0] - 2, cy - ext[1] - 2, cx + ext[0] + 2, cy + ext[1] + 2), shape)
    if grid is None:
        return None
    y0, y1, x0, x1, xs, ys = grid
    rx, ry = xs - np.float32(cx), ys - np.float32(cy)
    along = rx * np.float32(dx) + ry * np.float32(dy)
    across = ry * np.float32(dx) - rx * np.float32(dy)
    sd = np.maximum(np.abs(along) - np.float32(half_along), np.abs(across) - half_across)
    cov = coverage(sd)
    base = rng.uniform(90.0, 160.0)
    tilt = rng.uniform(-0.15, 0.15, 2) / max(half_along, half_across)
    value = base * (1.0 + along * np.float32(tilt[0]) + across * np.float32(tilt[1]))
    value *= 1.0 - 0.3 * np.exp(np.minimum(sd, 0.0) / np.float32(2.0))
    return Layer(y0, y1, x0, x1, cov, value.astype(np.float32))


def _sleeve_layers(
    rng: np.random.Generator, centre: tuple[float, float], radius: float, wall: float, shape
) -> list[Layer]:
    """The sleeve seen from above: the dark hole, then the bright ring of its top face."""
    cx, cy = centre
    grid = crop_grid((cx - radius - 2, cy - radius - 2, cx + radius + 2, cy + radius + 2), shape)
    if grid is None:
        return []
    y0, y1, x0, x1, xs, ys = grid
    rx, ry = xs - np.float32(cx), ys - np.float32(cy)
    r = np.sqrt(rx * rx + ry * ry)
    ang = np.arctan2(ry, rx)
    inner = radius - wall
    hole_cov = coverage(r - np.float32(inner))
    wall_dir = rng.uniform(-np.pi, np.pi)
    hole = rng.uniform(15.0, 35.0) + rng.uniform(25.0, 60.0) * np.exp(
        -np.maximum(inner - r, 0.0) / np.float32(6.0)
    ) * (0.5 + 0.5 * np.cos(ang - np.float32(wall_dir)))
    ring_cov = coverage(np.maximum(r - np.float32(radius), np.float32(inner) - r))
    base = rng.uniform(140.0, 190.0)
    ring = base * (1.0 + 0.03 * np.sin(r * np.float32(rng.uniform(1.5, 3.0)) + rng.uniform(0, 6)))
    ring *= 1.0 - 0.35 * np.exp(-np.maximum(radius - r, 0.0) / np.float32(1.5))
    ring *= 1.0 - 0.3 * np.exp(-np.maximum(r - inner, 0.0) / np.float32(1.5))
    glint_ang = rng.uniform(-np.pi, np.pi)
    dang = np.angle(np.exp(1j * (ang - glint_ang)))
    mid = np.float32(radius - wall / 2)
    ring = ring + rng.uniform(40.0, 90.0) * np.exp(-((dang / 0.3) ** 2) - ((r - mid) / 3.0) ** 2)
    return [
        Layer(y0, y1, x0, x1, hole_cov, hole.astype(np.float32), casts_shadow=False),
        Layer(y0, y1, x0, x1, ring_cov, ring.astype(np.float32)),
    ]


def _background(rng: np.random.Generator, shape: tuple[int, int]) -> np.ndarray:
    """The fixture plate: grey steel with blotches, brushing marks and a few drilled holes."""
    h, w = shape
    plate = np.full(shape, rng.uniform(50.0, 95.0), np.float32)
    plate += 10.0 * upsampled_noise(rng, (8, 10), shape)
    plate += 3.0 * upsampled_noise(rng, (64, 80), shape)
    streaks = upsampled_noise(rng, (256, 16), shape) if rng.random() < 0.5 else None
    if streaks is None:
        streaks = upsampled_noise(rng, (16, 320), shape)
    plate += 3.0 * streaks
    for _ in range(int(rng.integers(0, 4))):
        cx, cy = rng.uniform(0, w), rng.uniform(0, h)
        rad = rng.uniform(8.0, 20.0)
        grid = crop_grid((cx - rad - 2, cy - rad - 2, cx + rad + 2, cy + rad + 2), shape)
        if grid is None:
            continue
        y0, y1, x0, x1, xs, ys = grid
        r = np.sqrt((xs - np.float32(cx)) ** 2 + (ys - np.float32(cy)) ** 2)
        cov = coverage(r - np.float32(rad))
        inside = np.float32(rng.uniform(10.0, 30.0)) + 30.0 * np.exp(-(rad - r) / 3.0)
        sub = plate[y0:y1, x0:x1]
        plate[y0:y1, x0:x1] = sub * (1 - cov) + inside * cov
    return plate


def render(
    rng: np.random.Generator, shape: tuple[int, int], look: ShelfLook, glare: float
) -> Scene:
    """Render one shelf-corner scene.

    Parameters
    ----------
    rng : numpy.random.Generator
        Source of every random choice.
    shape : tuple of int
        ``(height, width)``, at least 400 x 400 (checked by the caller).
    look : ShelfLook
        The ranges of clutter, light and camera (one of :data:`LOOKS`).
    glare : float
        Probability, in ``[0, 1]``, that the scene gets an overexposed glare.

    Returns
    -------
    Scene
        The uint8 image, its two labelled points with their boxes, and where the
        distractor rod ends are.
    """
    h, w = shape
    scale = rng.uniform(0.95, 1.05)
    side_index = int(rng.integers(0, 4))
    angle = side_index * np.pi / 2 + np.deg2rad(rng.uniform(-3.0, 3.0))
    d = unit(angle)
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

    layers: list[Layer] = []
    keep_clear = [np.array(t) for t in tips]
    c_arr = np.array(centre)

    # Distractors: rods ending in the open or against a fixture block, rods passing by.
    distractor_tips: list[tuple[float, float]] = []
    drawn: list[tuple[np.ndarray, np.ndarray]] = []
    n_wanted = int(rng.integers(*look.distractors))
    for _ in range(look.attempts):
        if len(drawn) >= n_wanted:
            break
        t = np.array([rng.uniform(60, w - 60), rng.uniform(60, h - 60)])
        dd = unit(int(rng.integers(0, 4)) * np.pi / 2 + np.deg2rad(rng.uniform(-4.0, 4.0)))
        length = rng.uniform(150.0, 700.0)
        start = t - np.array(dd) * length
        with_block = rng.random() < 0.4
        reach = t + np.array(dd) * (120.0 if with_block else 0.0)
        if min(np.linalg.norm(t - k) for k in keep_clear + [c_arr]) < 170:
            continue
        if segment_distance(c_arr, start, reach) < radius + rod_r + 25:
            continue
        if any(segment_distance(k, start, reach) < rod_r + 70 for k in keep_clear):
            continue
        if any(segments_distance(start, reach, a, b) < 2 * rod_r + 90 for a, b in drawn):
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
    if rng.random() < look.passing_rod:  # a frame rod passing by, beside the sleeve
        dd = unit(
            angle + (np.pi / 2 if rng.random() < 0.5 else 0.0) + np.deg2rad(rng.uniform(-2, 2))
        )
        nn = np.array([-dd[1], dd[0]])
        off = (radius + rod_r + rng.uniform(60.0, 250.0)) * (1 if rng.random() < 0.5 else -1)
        mid = c_arr + nn * off
        far = mid + np.array(dd) * 2000.0
        start, end = mid - np.array(dd) * 2000.0, far
        if all(segment_distance(k, start, end) > rod_r + 40 for k in keep_clear):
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
    offset = tuple(int(round(v)) for v in -light[:2] / light[2] * rng.uniform(10.0, 20.0))
    shadow = cast_shadows(layers, shape, offset)
    shadow = cv2.GaussianBlur(shadow, (0, 0), rng.uniform(4.0, 8.0))
    canvas *= 1.0 - rng.uniform(0.35, 0.6) * shadow
    composite(canvas, layers)

    # Weld spatter (dark beads with a glint, mostly around the joint) kept off the tips.
    n_spatter = int(rng.integers(*look.spatter))
    spread = np.where(rng.random(n_spatter) < 0.7, 110.0, 400.0)[:, None]
    pts = c_arr + rng.standard_normal((n_spatter, 2)) * spread
    ok = np.min(np.linalg.norm(pts[:, None, :] - np.array(tips)[None], axis=2), axis=1) > 8.0
    pts = pts[ok]
    radii = rng.uniform(0.8, 2.8, len(pts))
    draw_specks(canvas, pts, radii, rng.uniform(20.0, 55.0, len(pts)))
    glint = rng.random(len(pts)) < 0.5
    draw_specks(
        canvas,
        pts[glint] - radii[glint, None] * 0.3,
        radii[glint] * 0.35,
        rng.uniform(160.0, 230.0, int(glint.sum())),
    )

    # Uneven light and vignetting.
    light_field = 1.0 + look.light_noise * upsampled_noise(rng, (3, 4), shape)
    gx, gy = rng.uniform(-look.gradient, look.gradient, 2)
    yy, xx = np.mgrid[0:h:16, 0:w:16].astype(np.float32)
    xn, yn = (xx - w / 2) / (w / 2), (yy - h / 2) / (h / 2)
    vc = rng.uniform(-0.2, 0.2, 2)
    vig = (1.0 - rng.uniform(*look.vignette) * ((xn - vc[0]) ** 2 + (yn - vc[1]) ** 2) / 2) ** 2
    low = vig * (1.0 + gx * xn + gy * yn)
    light_field *= cv2.resize(low, (w, h), interpolation=cv2.INTER_LINEAR)
    canvas *= light_field * np.float32(rng.uniform(0.85, 1.2))

    overexposed = bool(rng.random() < glare)
    if overexposed:
        gc = np.array(tips[int(rng.integers(0, 2))]) if rng.random() < 0.5 else c_arr
        gc = gc + rng.uniform(-80, 80, 2)
        gs = rng.uniform(50.0, 160.0)
        grid = crop_grid((gc[0] - 3 * gs, gc[1] - 3 * gs, gc[0] + 3 * gs, gc[1] + 3 * gs), shape)
        if grid is not None:
            y0, y1, x0, x1, xs, ys = grid
            r2 = ((xs - np.float32(gc[0])) ** 2 + (ys - np.float32(gc[1])) ** 2) / np.float32(gs**2)
            boost = np.float32(rng.uniform(1.5, 4.0)) * np.exp(-r2)
            canvas[y0:y1, x0:x1] *= 1.0 + boost  # metal saturates first

    # Dust: bright specks, and soft dark blobs out of focus on the window.
    n_dust = int(rng.integers(*look.dust))
    dust = np.column_stack([rng.uniform(0, w, n_dust), rng.uniform(0, h, n_dust)])
    ok = np.min(np.linalg.norm(dust[:, None, :] - np.array(tips)[None], axis=2), axis=1) > 6.0
    dust = dust[ok]
    draw_specks(canvas, dust, rng.uniform(0.4, 1.2, len(dust)), rng.uniform(90.0, 170.0, len(dust)))
    blobs = np.ones((h // 8, w // 8), np.float32)
    for _ in range(int(rng.integers(*look.blobs))):
        bx, by, br = rng.uniform(0, w / 8), rng.uniform(0, h / 8), rng.uniform(1.5, 4.0)
        yy8, xx8 = np.ogrid[0 : h // 8, 0 : w // 8]
        blobs -= rng.uniform(0.03, 0.08) * np.exp(-((xx8 - bx) ** 2 + (yy8 - by) ** 2) / br**2)
    canvas *= cv2.resize(blobs, (w, h), interpolation=cv2.INTER_LINEAR)

    # Optics and sensor: slight blur, shot and read noise, 8-bit quantisation.
    canvas = cv2.GaussianBlur(canvas, (0, 0), rng.uniform(*look.blur))
    gain, read = rng.uniform(*look.gain), rng.uniform(*look.read)
    image = sensor(rng, canvas, gain, read)

    labels = tuple(
        SceneLabel(
            bbox=box_around(rng, t, shape),
            point=(float(t[0]), float(t[1])),
            direction=(float(d[0]), float(d[1])),
        )
        for t in tips
    )
    return Scene(image, labels, tuple(distractor_tips), SIDES[side_index], overexposed)
