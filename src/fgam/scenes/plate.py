"""Family ``plate``: parts welded to the edge of a plate, a tube or an angle bracket.

A camera looks down on a welding table. On it lies the *base*: a flat plate, a round tube
lying across the view, or an L-shaped angle bracket, its faces ground bright. Two *parts*
of one kind end against its edges, each with a gap of 0.2 to 1.2 px: round rods (21 to 30
px across, with a flat, chamfered or rounded end), flat bars (19 to 28 px wide) or square
tubes with rounded corners (20 to 29 px). They come from one side (160 to 300 px apart),
from opposite sides of a tube, or at right angles against the two legs of a bracket. The
labelled point is the middle of a part's end face, on its axis: for a tilted part the end
corner nearest the edge keeps the gap.

What it varies against :mod:`fgam.scenes.shelf`:

- geometry: straight edges instead of a sleeve's ring; rods of other diameters and end
  shapes, flat bars, square tubes; joints at right angles or facing each other;
- surfaces: a dark table with a grid of holes, brushed steel, mottled mill scale, or a
  scratched painted top; drawn-steel parts brighter than the table and darker than the
  ground base;
- distractors that look locally like a tip: loose parts and offcuts of the same kind with
  free ends, parts ending against a stop block, hex nuts, chalk marks, a cable;
- light: one directional lamp (65 to 85 degrees up; 35 to 60 in the harsh look) with
  hard shadows, strong linear gradients and a spot;
- camera: scale 0.9 to 1.1, more blur (sometimes motion blur), more noise, row noise.

The joint's look is kept within what one set of tip templates can learn (one material
pairing, widths within 30 %); the variety lies around it.

Every shape is drawn from its exact signed distance (:mod:`fgam.scenes._raster`).
"""

from __future__ import annotations

import math
from collections.abc import Callable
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
from fgam.scenes._scene import Scene, SceneLabel, side_of

__all__ = ["PlateLook", "LOOKS", "PART_KINDS", "BASE_KINDS", "render"]

PART_KINDS = ("rod", "bar", "box")
"""Round rod, flat bar, square tube."""

BASE_KINDS = ("plate", "tube", "bracket")
"""What the parts are welded to."""

_GAP = (0.2, 1.2)
_SQRT2 = math.sqrt(2.0)


@dataclass(frozen=True)
class PlateLook:
    """The ranges a look of the plate family draws its clutter, light and camera from.

    Integer ranges are ``[low, high)`` as in ``Generator.integers``; float ranges are those
    of ``Generator.uniform``.
    """

    distractors: tuple[int, int]
    """Loose parts, offcuts and parts against a stop block."""
    attempts: int
    """Placement tries for them."""
    clutter: tuple[int, int]
    """Hex nuts, chalk marks and cables."""
    spatter: tuple[int, int]
    dust: tuple[int, int]
    elevation: tuple[float, float]
    """Height of the lamp above the table (degrees): the lower, the longer the shadows."""
    shadow: tuple[float, float]
    """How much of the lamp's light a shadow takes away."""
    gradient: tuple[float, float]
    """Linear gradient of the light across half the image."""
    spot: tuple[float, float]
    """How much the lamp's spot falls off at the image's corners."""
    vignette: tuple[float, float]
    blur: tuple[float, float]
    """Sigma (px) of the lens blur."""
    motion: float
    """Probability of a motion blur of 2 to 5 px on top."""
    gain: tuple[float, float]
    read: tuple[float, float]
    glare: float
    """Default share of scenes with an overexposed glare."""


LOOKS = {
    "standard": PlateLook(
        distractors=(2, 5),
        attempts=60,
        clutter=(2, 6),
        spatter=(0, 30),
        dust=(10, 50),
        elevation=(65.0, 85.0),
        shadow=(0.25, 0.45),
        gradient=(0.1, 0.35),
        spot=(0.1, 0.35),
        vignette=(0.1, 0.3),
        blur=(0.7, 1.4),
        motion=0.2,
        gain=(0.05, 0.15),
        read=(1.5, 3.5),
        glare=0.05,
    ),
    "harsh": PlateLook(
        distractors=(5, 10),
        attempts=200,
        clutter=(6, 14),
        spatter=(20, 80),
        dust=(50, 160),
        elevation=(35.0, 60.0),
        shadow=(0.4, 0.7),
        gradient=(0.35, 0.7),
        spot=(0.3, 0.6),
        vignette=(0.4, 0.7),
        blur=(1.2, 2.2),
        motion=0.5,
        gain=(0.15, 0.35),
        read=(3.0, 6.0),
        glare=0.8,
    ),
}
"""The looks of the family."""


@dataclass(frozen=True)
class _Part:
    """The kind of part a scene welds, shared by its two joints and its loose parts."""

    kind: str
    half_width: float
    end: str
    chamfer: float
    corner: float
    albedo: float
    shine: float
    gloss: float
    height: float


@dataclass(frozen=True)
class _Joint:
    """A labelled joint: the tip (middle of the end face) and the part's direction."""

    tip: np.ndarray
    direction: np.ndarray
    length: float


def _box_sd(u: np.ndarray, v: np.ndarray, hu: float, hv: float) -> np.ndarray:
    """Exact signed distance to the rectangle ``|u| <= hu, |v| <= hv``."""
    qu, qv = np.abs(u) - np.float32(hu), np.abs(v) - np.float32(hv)
    outside = np.sqrt(np.maximum(qu, 0.0) ** 2 + np.maximum(qv, 0.0) ** 2)
    return outside + np.minimum(np.maximum(qu, qv), 0.0)


def _hexagon_sd(u: np.ndarray, v: np.ndarray, apothem: float) -> np.ndarray:
    """Exact signed distance to a regular hexagon with flat sides at ``|v| = apothem``."""
    kx, ky, kz = -0.8660254, 0.5, 0.57735027
    u, v = np.abs(u), np.abs(v)
    dot = np.minimum(kx * u + ky * v, 0.0)
    u, v = u - 2.0 * dot * kx, v - 2.0 * dot * ky
    qu = u - np.clip(u, -kz * apothem, kz * apothem)
    qv = v - np.float32(apothem)
    return np.sqrt(qu * qu + qv * qv) * np.sign(qv)


def _frame(xs, ys, origin, direction):
    """Coordinates along `direction` and across it (to its left), from `origin`."""
    rx, ry = xs - np.float32(origin[0]), ys - np.float32(origin[1])
    dx, dy = np.float32(direction[0]), np.float32(direction[1])
    return rx * dx + ry * dy, ry * dx - rx * dy


def _end_vertices(part: _Part) -> np.ndarray:
    """``(along, across)`` of the end's outline points that can touch an edge first."""
    hw = part.half_width
    if part.end == "round":
        t = np.linspace(-np.pi / 2, np.pi / 2, 181)
        return np.column_stack([-hw + hw * np.cos(t), hw * np.sin(t)])
    if part.end == "chamfer":
        c = part.chamfer
        return np.array([[0.0, hw - c], [0.0, -(hw - c)], [-c, hw], [-c, -hw]])
    return np.array([[0.0, hw], [0.0, -hw]])


def _tip_against(
    part: _Part, edge_point: np.ndarray, normal: np.ndarray, direction: np.ndarray, gap: float
) -> np.ndarray:
    """Where the tip lies so that the end's nearest point is `gap` from the edge.

    The edge is the line through `edge_point` with outward unit `normal` (pointing away
    from the base, towards the part); the part points along `direction`.
    """
    across = np.array([-direction[1], direction[0]])
    v = _end_vertices(part)
    reach = v[:, 0] * float(direction @ normal) + v[:, 1] * float(across @ normal)
    return edge_point + normal * (gap - float(reach.min()))


def _part_sd(part: _Part, a: np.ndarray, s: np.ndarray, length: float) -> np.ndarray:
    """Signed distance to a part in its frame: ``a`` along it (0 at the tip), ``s`` across."""
    hw = part.half_width
    if part.end == "round":
        return np.sqrt((a - np.clip(a, -length, -hw)) ** 2 + s * s) - np.float32(hw)
    sd = _box_sd(a + np.float32(length / 2), s, length / 2, hw)
    if part.end == "chamfer":
        cut = (a + np.abs(s) - np.float32(hw - part.chamfer)) / np.float32(_SQRT2)
        sd = np.maximum(sd, cut)
    return sd


def _part_layer(
    rng: np.random.Generator,
    part: _Part,
    tip: np.ndarray,
    direction: np.ndarray,
    length: float,
    light: np.ndarray,
    shape: tuple[int, int],
) -> Layer | None:
    """A part lying along `direction`, its end's middle at `tip`, `length` long."""
    d = (float(direction[0]), float(direction[1]))
    hw = part.half_width
    start = tip - direction * length
    pad = hw + 3.0
    grid = crop_grid(
        (
            min(tip[0], start[0]) - pad,
            min(tip[1], start[1]) - pad,
            max(tip[0], start[0]) + pad,
            max(tip[1], start[1]) + pad,
        ),
        shape,
    )
    if grid is None:
        return None
    y0, y1, x0, x1, xs, ys = grid
    a, s = _frame(xs, ys, tip, d)
    sd = _part_sd(part, a, s, length)
    cov = coverage(sd)
    if not cov.any():
        return None
    # Surface normal in the part's frame (along, across, up).
    if part.kind == "rod":
        n_s = np.clip(s / np.float32(hw), -1.0, 1.0)
        n_a = np.zeros_like(a)
        if part.end == "round":
            cap = a > -hw
            n_a = np.where(cap, np.clip((a + np.float32(hw)) / np.float32(hw), -1.0, 1.0), 0.0)
    else:
        rc = np.float32(part.corner)
        q = np.clip((np.abs(s) - (np.float32(hw) - rc)) / rc, 0.0, 1.0)
        n_s, n_a = np.sign(s) * q, np.zeros_like(a)
    if part.end == "chamfer":  # the bevel's band, seen from above, faces forward
        bevel = a > -np.float32(part.chamfer)
        n_a = np.where(bevel, np.float32(0.7), n_a)
        n_s = np.where(bevel, n_s * np.float32(0.7), n_s)
    norm2 = np.minimum(n_a * n_a + n_s * n_s, 1.0)
    scale = np.where(norm2 > 0.98, np.sqrt(0.98 / np.maximum(norm2, 1e-6)), 1.0)
    n_a, n_s = n_a * scale, n_s * scale
    n_z = np.sqrt(np.maximum(1.0 - n_a * n_a - n_s * n_s, 0.0))
    across = (-d[1], d[0])
    l_a = np.float32(d[0] * light[0] + d[1] * light[1])
    l_s = np.float32(across[0] * light[0] + across[1] * light[1])
    ndotl = np.maximum(n_a * l_a + n_s * l_s + n_z * np.float32(light[2]), 0.0)
    half = light + np.array([0.0, 0.0, 1.0])
    half /= np.linalg.norm(half)
    h_a = np.float32(d[0] * half[0] + d[1] * half[1])
    h_s = np.float32(across[0] * half[0] + across[1] * half[1])
    ndoth = np.maximum(n_a * h_a + n_s * h_s + n_z * np.float32(half[2]), 0.0)
    value = part.albedo * (0.3 + 0.8 * ndotl) + part.shine * ndoth**part.gloss
    # Drawing or rolling marks along the part, a slow variation, the rim of the cut.
    f = rng.uniform(0.4, 1.6, 3)
    ph = rng.uniform(0.0, 2 * np.pi, 3)
    marks = sum(np.sin(s * np.float32(f[i]) + np.float32(ph[i])) for i in range(3))
    value = value + rng.uniform(1.0, 4.0) * marks
    value *= 1.0 + 0.05 * np.sin(a * np.float32(rng.uniform(0.01, 0.04)) + rng.uniform(0, 6))
    value *= 1.0 + rng.uniform(-0.2, 0.15) * np.exp(np.minimum(a, 0.0) / np.float32(1.2))
    if part.kind == "box" and rng.random() < 0.4:  # the welded seam of the tube
        off = rng.uniform(-0.5, 0.5) * hw
        value *= 1.0 - 0.15 * np.exp(-(((s - np.float32(off)) / np.float32(1.2)) ** 2))
    return Layer(y0, y1, x0, x1, cov, value.astype(np.float32), height=part.height)


def _block_layer(
    rng: np.random.Generator,
    centre: np.ndarray,
    direction: np.ndarray,
    half_along: float,
    half_across: float,
    light: np.ndarray,
    shape: tuple[int, int],
) -> Layer | None:
    """A stop block: a rectangle aligned with `direction`, its bevels lit by `light`."""
    grid = crop_grid(_rect_bounds(centre, direction, half_along, half_across), shape)
    if grid is None:
        return None
    y0, y1, x0, x1, xs, ys = grid
    a, s = _frame(xs, ys, centre, direction)
    sd = _box_sd(a, s, half_along, half_across)
    value = np.full(sd.shape, rng.uniform(60.0, 200.0), np.float32)
    value = _bevel(value, sd, rng.uniform(1.5, 4.0), light)
    return Layer(y0, y1, x0, x1, coverage(sd), value, height=rng.uniform(15.0, 40.0))


def _bevel(value: np.ndarray, sd: np.ndarray, width: float, light: np.ndarray) -> np.ndarray:
    """Shade the band ``-width < sd <= 0`` as a 45-degree bevel lit by `light`."""
    gy, gx = np.gradient(sd)
    norm = np.sqrt(gx * gx + gy * gy) + 1e-6
    ndotl = np.maximum(
        (gx * np.float32(light[0]) + gy * np.float32(light[1])) / norm * np.float32(0.7071)
        + np.float32(0.7071 * light[2]),
        0.0,
    )
    band = (sd > -np.float32(width)) & (sd <= 0.5)
    flat = np.float32(light[2])
    return np.where(band, value * (0.25 + 0.9 * ndotl) / (0.25 + 0.9 * flat), value).astype(
        np.float32
    )


@dataclass
class _Base:
    """What the parts are welded to: its signed distance and where it lies."""

    kind: str
    sd: Callable[[np.ndarray, np.ndarray], np.ndarray]
    bounds: tuple[float, float, float, float]
    axis: np.ndarray | None = None
    """For a tube: a point on its axis, its direction and its radius."""
    tangent: np.ndarray | None = None
    radius: float = 0.0


def _rect_bounds(
    centre: np.ndarray, direction: np.ndarray, half_along: float, half_across: float
) -> tuple[float, float, float, float]:
    """``(xmin, ymin, xmax, ymax)`` of a rectangle aligned with `direction`, with 3 px to spare."""
    ex = abs(direction[0]) * half_along + abs(direction[1]) * half_across + 3.0
    ey = abs(direction[1]) * half_along + abs(direction[0]) * half_across + 3.0
    return centre[0] - ex, centre[1] - ey, centre[0] + ex, centre[1] + ey


def _base_geometry(
    rng: np.random.Generator, kind: str, centre: np.ndarray, normal: np.ndarray, scale: float
) -> tuple[_Base, list[tuple[np.ndarray, np.ndarray, float, float]]]:
    """The base and its contact edges ``(point, outward normal, t_min, t_max)``.

    The first edge runs through `centre` with outward `normal`; points on an edge are
    ``point + t * tangent`` with ``tangent = (-normal_y, normal_x)`` and ``t`` in range.
    """
    tangent = np.array([-normal[1], normal[0]])
    if kind == "tube":
        radius = rng.uniform(35.0, 70.0) * scale
        axis = centre - normal * radius

        def sd(xs, ys):
            _, off = _frame(xs, ys, axis, tangent)
            return np.abs(off) - np.float32(radius)

        edges = [
            (centre, normal, -400.0, 400.0),
            (axis - normal * radius, -normal, -400.0, 400.0),
        ]
        bounds = _rect_bounds(axis, tangent, 2000.0, radius)
        return _Base(kind, sd, bounds, axis, tangent, radius), edges
    if kind == "plate":
        depth = rng.uniform(220.0, 450.0) * scale
        half_len = rng.uniform(200.0, 380.0) * scale
        shift = rng.uniform(-0.3, 0.3) * half_len
        middle = centre - normal * depth / 2 + tangent * shift

        def sd(xs, ys):
            a, s = _frame(xs, ys, middle, -normal)
            return _box_sd(a, s, depth / 2, half_len)

        edges = [(centre, normal, shift - half_len + 40.0, shift + half_len - 40.0)]
        return _Base(kind, sd, _rect_bounds(middle, -normal, depth / 2, half_len)), edges
    # An angle bracket: leg 1 along the first edge, leg 2 from one of its ends, away.
    width = rng.uniform(60.0, 110.0) * scale
    half_len = rng.uniform(160.0, 300.0) * scale
    leg2 = rng.uniform(200.0, 420.0) * scale
    sign = 1.0 if rng.random() < 0.5 else -1.0
    mid1 = centre - normal * width / 2
    end = sign * half_len
    mid2 = centre + tangent * (end - sign * width / 2) - normal * (width + leg2) / 2

    def sd(xs, ys):
        a1, s1 = _frame(xs, ys, mid1, -normal)
        a2, s2 = _frame(xs, ys, mid2, -normal)
        return np.minimum(
            _box_sd(a1, s1, width / 2, half_len), _box_sd(a2, s2, (width + leg2) / 2, width / 2)
        )

    outer = centre + tangent * end
    edges = [
        (centre, normal, -half_len + 40.0, half_len - 40.0),
        (outer, tangent * sign, sign * (width + 45.0), sign * (width + leg2 - 45.0)),
    ]
    b1 = _rect_bounds(mid1, -normal, width / 2, half_len)
    b2 = _rect_bounds(mid2, -normal, (width + leg2) / 2, width / 2)
    bounds = (min(b1[0], b2[0]), min(b1[1], b2[1]), max(b1[2], b2[2]), max(b1[3], b2[3]))
    return _Base(kind, sd, bounds), edges


def _between(rng: np.random.Generator, a: float, b: float) -> float:
    """A uniform draw between `a` and `b`, in either order."""
    return a + (b - a) * rng.random()


def _edge_tangent(normal: np.ndarray) -> np.ndarray:
    return np.array([-normal[1], normal[0]])


def _base_layer(
    rng: np.random.Generator,
    base: _Base,
    level: float,
    normal: np.ndarray,
    light: np.ndarray,
    shape: tuple[int, int],
    scale: float,
) -> Layer | None:
    """Draw the base: flat steel with a lit bevel, or a shiny cylinder for a tube."""
    grid = crop_grid(base.bounds, shape)
    if grid is None:
        return None
    y0, y1, x0, x1, xs, ys = grid
    sd = base.sd(xs, ys)
    cov = coverage(sd)
    hh, ww = sd.shape
    if base.kind == "tube":
        radius, tangent = base.radius, base.tangent
        _, off = _frame(xs, ys, base.axis, tangent)
        u = np.clip(off / np.float32(radius), -1.0, 1.0)
        n_z = np.sqrt(np.maximum(1.0 - u * u, 0.0))
        n_dir = np.array([-tangent[1], tangent[0]])  # the across direction of _frame's `off`
        l_u = np.float32(n_dir[0] * light[0] + n_dir[1] * light[1])
        ndotl = np.maximum(u * l_u + n_z * np.float32(light[2]), 0.0)
        half = light + np.array([0.0, 0.0, 1.0])
        half /= np.linalg.norm(half)
        h_u = np.float32(n_dir[0] * half[0] + n_dir[1] * half[1])
        ndoth = np.maximum(u * h_u + n_z * np.float32(half[2]), 0.0)
        value = level * (0.5 + 0.6 * ndotl) + rng.uniform(60.0, 160.0) * ndoth ** rng.uniform(
            15.0, 70.0
        )
        value = value * (1.0 + 0.04 * upsampled_noise(rng, (max(2, hh // 64), 4), (hh, ww)))
        return Layer(y0, y1, x0, x1, cov, value.astype(np.float32), height=2 * radius)
    value = np.float32(level) * (
        1.0 + 0.06 * upsampled_noise(rng, (max(2, hh // 40), max(2, ww // 40)), (hh, ww))
    )
    value += np.float32(rng.uniform(1.0, 4.0)) * upsampled_noise(
        rng, (max(2, hh // 4), max(2, ww // 4)), (hh, ww)
    )
    value = _bevel(value.astype(np.float32), sd, rng.uniform(1.5, 4.5) * scale, light)
    thickness = rng.uniform(6.0, 18.0) * scale
    return Layer(y0, y1, x0, x1, cov, value, height=thickness)


def _table(rng: np.random.Generator, shape: tuple[int, int], scale: float, angle: float):
    """The welding table under everything: one of four surfaces; returns it and its level."""
    h, w = shape
    kind = ("grid", "brushed", "mottled", "painted")[int(rng.integers(0, 4))]
    if kind == "brushed":
        level = rng.uniform(80.0, 120.0)
        table = np.full(shape, level, np.float32)
        if rng.random() < 0.5:
            streaks = upsampled_noise(rng, (512, 8), shape)
        else:
            streaks = upsampled_noise(rng, (8, 640), shape)
        table += rng.uniform(5.0, 14.0) * streaks
        table += 6.0 * upsampled_noise(rng, (6, 8), shape)
    elif kind == "mottled":
        level = rng.uniform(40.0, 90.0)
        table = np.full(shape, level, np.float32)
        table += rng.uniform(10.0, 22.0) * upsampled_noise(rng, (16, 20), shape)
        patches = upsampled_noise(rng, (48, 60), shape)
        table -= rng.uniform(8.0, 20.0) * np.clip(patches - 0.8, 0.0, None)
        table += 3.0 * upsampled_noise(rng, (256, 320), shape)
    else:
        level = rng.uniform(50.0, 100.0)
        table = np.full(shape, level, np.float32)
        table += 8.0 * upsampled_noise(rng, (8, 10), shape)
        table += 2.5 * upsampled_noise(rng, (128, 160), shape)
    if kind == "grid":  # holes on a square grid, with a bright chamfer
        period = rng.uniform(90.0, 140.0) * scale
        hole = rng.uniform(0.16, 0.22) * period
        phase = rng.uniform(0.0, period, 2)
        inside, rim = rng.uniform(10.0, 35.0), rng.uniform(20.0, 50.0)
        c, s = math.cos(angle), math.sin(angle)
        reach = int(math.hypot(h, w) / period) + 2
        for i in range(-reach, reach + 1):
            for j in range(-reach, reach + 1):
                u, v = phase[0] + i * period, phase[1] + j * period
                cx, cy = u * c - v * s, u * s + v * c
                grid = crop_grid(
                    (cx - hole - 5, cy - hole - 5, cx + hole + 5, cy + hole + 5), shape
                )
                if grid is None:
                    continue
                y0, y1, x0, x1, xs, ys = grid
                r = np.sqrt((xs - np.float32(cx)) ** 2 + (ys - np.float32(cy)) ** 2)
                cov = coverage(r - np.float32(hole))
                ring = np.exp(-(((r - np.float32(hole)) / 1.5) ** 2)) * (1 - cov)
                sub = table[y0:y1, x0:x1]
                table[y0:y1, x0:x1] = sub * (1 - cov) + np.float32(inside) * cov + rim * ring
    elif kind == "painted":  # fine scratches through the paint
        for _ in range(int(rng.integers(20, 60))):
            a = np.array([rng.uniform(0, w), rng.uniform(0, h)])
            b = a + np.array(unit(rng.uniform(0, np.pi))) * rng.uniform(20.0, 160.0)
            _capsule(table, a, b, rng.uniform(0.4, 1.2), rng.uniform(15.0, 50.0), additive=True)
    return table.astype(np.float32), float(level)


def _capsule(
    canvas: np.ndarray,
    a: np.ndarray,
    b: np.ndarray,
    radius: float,
    value: float,
    *,
    additive: bool = False,
) -> None:
    """Paint the capsule around segment ``a-b`` onto `canvas` (or add `value` under it)."""
    pad = radius + 2
    grid = crop_grid(
        (
            min(a[0], b[0]) - pad,
            min(a[1], b[1]) - pad,
            max(a[0], b[0]) + pad,
            max(a[1], b[1]) + pad,
        ),
        canvas.shape,
    )
    if grid is None:
        return
    y0, y1, x0, x1, xs, ys = grid
    ab = b - a
    ll = max(float(ab @ ab), 1e-9)
    t = np.clip(((xs - a[0]) * ab[0] + (ys - a[1]) * ab[1]) / np.float32(ll), 0.0, 1.0)
    dist = np.sqrt((xs - a[0] - t * ab[0]) ** 2 + (ys - a[1] - t * ab[1]) ** 2)
    cov = coverage(dist - np.float32(radius))
    sub = canvas[y0:y1, x0:x1]
    if additive:
        sub += np.float32(value) * cov
    else:
        sub *= 1.0 - cov
        sub += np.float32(value) * cov


def _polyline_layer(
    points: np.ndarray, radius: float, value: float, shape: tuple[int, int]
) -> Layer | None:
    """A cable: the capsules along `points`, dark with a soft highlight down its middle."""
    pad = radius + 2
    lo, hi = points.min(axis=0) - pad, points.max(axis=0) + pad
    grid = crop_grid((lo[0], lo[1], hi[0], hi[1]), shape)
    if grid is None:
        return None
    y0, y1, x0, x1, xs, ys = grid
    dist = np.full((y1 - y0, x1 - x0), np.inf, np.float32)
    for a, b in zip(points[:-1], points[1:], strict=True):
        ab = b - a
        ll = max(float(ab @ ab), 1e-9)
        t = np.clip(((xs - a[0]) * ab[0] + (ys - a[1]) * ab[1]) / np.float32(ll), 0.0, 1.0)
        dd = np.sqrt((xs - a[0] - t * ab[0]) ** 2 + (ys - a[1] - t * ab[1]) ** 2)
        np.minimum(dist, dd, out=dist)
    cov = coverage(dist - np.float32(radius))
    shade = np.float32(value) * (1.0 + 1.5 * np.exp(-((dist / np.float32(radius * 0.35)) ** 2)))
    return Layer(y0, y1, x0, x1, cov, shade.astype(np.float32), height=2 * radius)


def _nut_layer(
    rng: np.random.Generator, centre: np.ndarray, apothem: float, light, shape
) -> Layer | None:
    """A hex nut: a bevelled hexagon with a dark threaded hole."""
    r = 1.2 * apothem + 2
    grid = crop_grid((centre[0] - r, centre[1] - r, centre[0] + r, centre[1] + r), shape)
    if grid is None:
        return None
    y0, y1, x0, x1, xs, ys = grid
    u, v = _frame(xs, ys, centre, unit(rng.uniform(0, np.pi / 3)))
    sd = _hexagon_sd(u, v, apothem)
    value = np.full(sd.shape, rng.uniform(80.0, 200.0), np.float32)
    value = _bevel(value, sd, rng.uniform(1.5, 3.0), light)
    r = np.sqrt(u * u + v * v)
    hole = coverage(r - np.float32(apothem * rng.uniform(0.45, 0.6)))
    value = value * (1 - hole) + np.float32(rng.uniform(15.0, 40.0)) * hole
    return Layer(y0, y1, x0, x1, coverage(sd), value.astype(np.float32), height=apothem)


def _pick_part(rng: np.random.Generator, scale: float, table_level: float) -> _Part:
    kind = PART_KINDS[int(rng.choice(3, p=[0.45, 0.3, 0.25]))]
    if kind == "rod":
        hw = rng.uniform(11.5, 13.5) * scale
        end = ("flat", "chamfer", "round")[int(rng.choice(3, p=[0.55, 0.25, 0.2]))]
        shine, gloss = rng.uniform(20.0, 70.0), rng.uniform(12.0, 40.0)
        height = 2 * hw
    elif kind == "bar":
        hw = rng.uniform(10.5, 12.5) * scale
        end = "flat" if rng.random() < 0.8 else "chamfer"
        shine, gloss = rng.uniform(10.0, 50.0), rng.uniform(5.0, 15.0)
        height = rng.uniform(5.0, 12.0) * scale
    else:
        hw = rng.uniform(11.0, 13.0) * scale
        end = "flat"
        shine, gloss = rng.uniform(30.0, 90.0), rng.uniform(8.0, 25.0)
        height = 2 * hw
    # Drawn steel parts: brighter than the table, darker than the ground edges they meet.
    albedo = rng.uniform(90.0, 130.0)
    return _Part(
        kind=kind,
        half_width=float(hw),
        end=end,
        chamfer=float(rng.uniform(1.5, max(1.6, 0.25 * hw))),
        corner=float(rng.uniform(2.0, min(6.0, 0.4 * hw))),
        albedo=float(albedo),
        shine=float(shine),
        gloss=float(gloss),
        height=float(height),
    )


def _layout(rng: np.random.Generator, shape: tuple[int, int], scale: float, part: _Part):
    """Choose the base and the two joints so that both tips lie well inside the image."""
    h, w = shape
    margin = 70.0
    for attempt in range(40):
        # After 30 tries, a plate with the joints about the image's centre: that always fits.
        last = attempt >= 30
        kind = BASE_KINDS[int(rng.choice(3, p=[0.4, 0.3, 0.3]))] if not last else "plate"
        side = int(rng.integers(0, 4))
        # The parts point along `side`; the base's outward normal points back at them.
        normal = -np.array(unit(side * np.pi / 2 + np.deg2rad(rng.uniform(-6.0, 6.0))))
        jit = min(120.0, 0.1 * min(h, w)) if not last else 0.0
        centre = np.array([w / 2 + rng.uniform(-jit, jit), h / 2 + rng.uniform(-jit, jit)])
        centre = centre + normal * rng.uniform(-0.1, 0.1) * min(h, w) * (not last)
        base, edges = _base_geometry(rng, kind, centre, normal, scale)
        spacing = rng.uniform(160.0, 300.0)
        if last:
            spacing = min(spacing, 0.3 * min(h, w))
        if kind == "tube" and rng.random() < 0.3:
            chosen = [edges[0], edges[1]]
            where = [rng.uniform(-spacing, spacing) / 2, rng.uniform(-spacing, spacing) / 2]
        elif kind == "bracket" and rng.random() < 0.4:
            chosen = [edges[0], edges[1]]
            where = [_between(rng, *edges[0][2:]), _between(rng, *edges[1][2:])]
        else:
            chosen = [edges[0], edges[0]]
            lo, hi = edges[0][2], edges[0][3]
            mid = _between(rng, min(lo + spacing / 2, 0.0), max(hi - spacing / 2, 0.0)) * (not last)
            where = [mid - spacing / 2, mid + spacing / 2]
        joints = []
        for (point, nrm, lo, hi), t in zip(chosen, where, strict=True):
            t = float(np.clip(t, min(lo, hi), max(lo, hi)))
            tangent = _edge_tangent(nrm)
            delta = np.deg2rad(rng.uniform(-5.0, 5.0))
            c, s = math.cos(delta), math.sin(delta)
            direction = np.array([-nrm[0] * c + nrm[1] * s, -nrm[0] * s - nrm[1] * c])
            tip = _tip_against(part, point + tangent * t, nrm, direction, rng.uniform(*_GAP))
            length = 3000.0 if rng.random() < 0.7 else rng.uniform(260.0, 600.0)
            joints.append(_Joint(tip, direction, length))
        tips = np.array([j.tip for j in joints])
        inside = (tips[:, 0] >= margin) & (tips[:, 0] <= w - margin)
        inside &= (tips[:, 1] >= margin) & (tips[:, 1] <= h - margin)
        far_apart = np.linalg.norm(tips[0] - tips[1]) >= 2 * part.half_width + 40.0
        if inside.all() and far_apart:
            return base, normal, joints
    raise AssertionError("the last layouts always fit")  # pragma: no cover


def render(
    rng: np.random.Generator, shape: tuple[int, int], look: PlateLook, glare: float
) -> Scene:
    """Render one plate scene.

    Parameters
    ----------
    rng : numpy.random.Generator
        Source of every random choice.
    shape : tuple of int
        ``(height, width)``, at least 400 x 400 (checked by the caller).
    look : PlateLook
        The ranges of clutter, light and camera (one of :data:`LOOKS`).
    glare : float
        Probability, in ``[0, 1]``, that the scene gets an overexposed glare.

    Returns
    -------
    Scene
        The uint8 image, its two labelled points with their boxes, and where the
        distractor part ends are.
    """
    h, w = shape
    scale = rng.uniform(0.9, 1.1)
    azimuth, elevation = rng.uniform(-np.pi, np.pi), np.deg2rad(rng.uniform(*look.elevation))
    light = np.array(
        [
            math.cos(elevation) * math.cos(azimuth),
            math.cos(elevation) * math.sin(azimuth),
            math.sin(elevation),
        ]
    )
    table, table_level = _table(rng, shape, scale, rng.uniform(-0.03, 0.03))
    part = _pick_part(rng, scale, table_level)
    base, normal, joints = _layout(rng, shape, scale, part)
    base_level = rng.uniform(165.0, 215.0)  # ground bright steel
    tips = [j.tip for j in joints]
    hw = part.half_width

    layers: list[Layer] = []
    base_layer = _base_layer(rng, base, base_level, normal, light, shape, scale)
    if base_layer is not None:
        layers.append(base_layer)
    for j in joints:
        layer = _part_layer(rng, part, j.tip, j.direction, j.length, light, shape)
        if layer is not None:
            layers.append(layer)
    keep_clear = list(tips)
    distractor_tips: list[tuple[float, float]] = []
    for j in joints:  # a labelled part's other end, when it is in view
        far = j.tip - j.direction * j.length
        if 0 <= far[0] < w and 0 <= far[1] < h:
            distractor_tips.append((float(far[0]), float(far[1])))
            keep_clear.append(far)
    bodies = [(j.tip - j.direction * j.length, j.tip) for j in joints]

    def off_base(start: np.ndarray, reach: np.ndarray, clearance: float) -> bool:
        n = max(2, int(np.linalg.norm(reach - start) / 8.0))
        pts = (start[None] + np.linspace(0.0, 1.0, n)[:, None] * (reach - start)[None]).T
        return bool(base.sd(pts[0].astype(np.float32), pts[1].astype(np.float32)).min() > clearance)

    # Distractors: loose parts and offcuts of the same kind, parts against a stop block.
    n_wanted = int(rng.integers(*look.distractors))
    placed = 0
    for _ in range(look.attempts):
        if placed >= n_wanted:
            break
        t = np.array([rng.uniform(40, w - 40), rng.uniform(40, h - 40)])
        if rng.random() < 0.7:
            ang = int(rng.integers(0, 4)) * np.pi / 2 + np.deg2rad(rng.uniform(-8.0, 8.0))
        else:
            ang = rng.uniform(-np.pi, np.pi)
        dd = np.array(unit(ang))
        style = ("loose", "offcut", "stop")[int(rng.choice(3, p=[0.45, 0.25, 0.3]))]
        length = rng.uniform(40.0, 130.0) if style == "offcut" else rng.uniform(150.0, 700.0)
        start = t - dd * length
        block = None
        reach = t
        if style == "stop":
            ha, hc = rng.uniform(20.0, 45.0), rng.uniform(30.0, 70.0)
            gap = rng.uniform(0.3, 2.0)
            block = (t + dd * (gap + ha), ha, hc)
            reach = t + dd * (gap + 2 * ha)
        if min(np.linalg.norm(t - k) for k in keep_clear) < 170:
            continue
        if min(np.linalg.norm(start - k) for k in keep_clear) < 100:
            continue
        if any(segment_distance(k, start, reach) < hw + 75 for k in tips):
            continue
        if any(segments_distance(start, reach, a, b) < 2 * hw + 60 for a, b in bodies):
            continue
        if not off_base(start, reach, hw + 30.0):
            continue
        layer = _part_layer(rng, part, t, dd, length, light, shape)
        if layer is None:
            continue
        layers.append(layer)
        if block is not None:
            blk = _block_layer(rng, block[0], dd, block[1], block[2], light, shape)
            if blk is not None:
                layers.append(blk)
        for end in (t, start):
            if 0 <= end[0] < w and 0 <= end[1] < h:
                distractor_tips.append((float(end[0]), float(end[1])))
                keep_clear.append(end)
        bodies.append((start, reach))
        placed += 1

    # Clutter: hex nuts, chalk marks and a cable, none of them on a joint.
    chalk = []
    for _ in range(int(rng.integers(*look.clutter))):
        what = ("nut", "chalk", "cable")[int(rng.choice(3, p=[0.4, 0.4, 0.2]))]
        p = np.array([rng.uniform(30, w - 30), rng.uniform(30, h - 30)])
        if what == "nut":
            apothem = rng.uniform(10.0, 26.0) * scale
            if min(np.linalg.norm(p - k) for k in tips) < apothem * 1.2 + 70:
                continue
            if any(segment_distance(p, a, b) < apothem * 1.2 + hw + 4 for a, b in bodies):
                continue
            nut = _nut_layer(rng, p, apothem, light, shape)
            if nut is not None:
                layers.append(nut)
        elif what == "chalk":
            q = p + np.array(unit(rng.uniform(-np.pi, np.pi))) * rng.uniform(60.0, 300.0)
            if any(segment_distance(k, p, q) < 45 for k in tips):
                continue
            chalk.append((p, q, rng.uniform(1.0, 2.2), rng.uniform(170.0, 240.0)))
        else:
            heading = rng.uniform(-np.pi, np.pi)
            pts = [p]
            for _ in range(10):
                heading += rng.uniform(-0.35, 0.35)
                pts.append(pts[-1] + np.array(unit(heading)) * rng.uniform(30.0, 60.0))
            pts = np.array(pts)
            radius = rng.uniform(4.0, 8.0) * scale
            near = min(
                segment_distance(k, a, b)
                for k in tips
                for a, b in zip(pts[:-1], pts[1:], strict=True)
            )
            if near < radius + 60:
                continue
            cable = _polyline_layer(pts, radius, rng.uniform(15.0, 45.0), shape)
            if cable is not None:
                layers.append(cable)

    # The table, hard shadows of everything on it, then the objects and the chalk marks.
    offset = -light[:2] / light[2]
    longest = float(np.hypot(*offset)) * max(layer.height for layer in layers)
    if longest > 90.0:
        offset = offset * 90.0 / longest
    shadow = cast_shadows(layers, shape, (float(offset[0]), float(offset[1])))
    shadow = cv2.GaussianBlur(shadow, (0, 0), rng.uniform(2.0, 5.0))
    canvas = table * (1.0 - rng.uniform(*look.shadow) * shadow)
    composite(canvas, layers)
    for a, b, radius, value in chalk:
        _capsule(canvas, a, b, radius, value)

    # Weld spatter, kept off the tips.
    n_spatter = int(rng.integers(*look.spatter))
    c_arr = np.mean(tips, axis=0)
    pts = (
        c_arr
        + rng.standard_normal((n_spatter, 2))
        * np.where(rng.random(n_spatter) < 0.6, 120.0, 400.0)[:, None]
    )
    ok = np.min(np.linalg.norm(pts[:, None, :] - np.array(tips)[None], axis=2), axis=1) > 10.0
    pts = pts[ok]
    draw_specks(canvas, pts, rng.uniform(0.8, 2.5, len(pts)), rng.uniform(15.0, 60.0, len(pts)))

    # The lamp: a strong linear gradient, its spot, the lens's vignetting.
    yy, xx = np.mgrid[0:h:16, 0:w:16].astype(np.float32)
    xn, yn = (xx - w / 2) / (w / 2), (yy - h / 2) / (h / 2)
    g_dir = unit(rng.uniform(-np.pi, np.pi))
    g = rng.uniform(*look.gradient)
    field = 1.0 + g * (xn * np.float32(g_dir[0]) + yn * np.float32(g_dir[1]))
    sc = rng.uniform(-0.6, 0.6, 2)
    field *= 1.0 - rng.uniform(*look.spot) * np.minimum(
        ((xn - sc[0]) ** 2 + (yn - sc[1]) ** 2), 2.0
    )
    vc = rng.uniform(-0.2, 0.2, 2)
    field *= (1.0 - rng.uniform(*look.vignette) * ((xn - vc[0]) ** 2 + (yn - vc[1]) ** 2) / 2) ** 2
    field = np.maximum(field, 0.12)
    light_field = cv2.resize(field, (w, h), interpolation=cv2.INTER_LINEAR)
    light_field *= 1.0 + 0.08 * upsampled_noise(rng, (4, 5), shape)
    canvas *= light_field * np.float32(rng.uniform(0.85, 1.2))

    overexposed = bool(rng.random() < glare)
    if overexposed:  # a reflection of the lamp: an elongated blob, over a tip or anywhere
        gc = np.array(tips[int(rng.integers(0, 2))]) if rng.random() < 0.5 else c_arr
        gc = gc + rng.uniform(-90, 90, 2)
        sa, sb = rng.uniform(50.0, 170.0), rng.uniform(15.0, 80.0)
        grid = crop_grid((gc[0] - 3 * sa, gc[1] - 3 * sa, gc[0] + 3 * sa, gc[1] + 3 * sa), shape)
        if grid is not None:
            y0, y1, x0, x1, xs, ys = grid
            u, v = _frame(xs, ys, gc, unit(rng.uniform(0, np.pi)))
            boost = np.float32(rng.uniform(1.5, 4.5)) * np.exp(
                -((u / np.float32(sa)) ** 2) - (v / np.float32(sb)) ** 2
            )
            canvas[y0:y1, x0:x1] *= 1.0 + boost

    # Dust on the lens window.
    n_dust = int(rng.integers(*look.dust))
    dust = np.column_stack([rng.uniform(0, w, n_dust), rng.uniform(0, h, n_dust)])
    ok = np.min(np.linalg.norm(dust[:, None, :] - np.array(tips)[None], axis=2), axis=1) > 6.0
    dust = dust[ok]
    draw_specks(canvas, dust, rng.uniform(0.4, 1.3, len(dust)), rng.uniform(90.0, 200.0, len(dust)))

    # Optics and sensor: blur, sometimes a little motion, shot, read and row noise.
    canvas = cv2.GaussianBlur(canvas, (0, 0), rng.uniform(*look.blur))
    if rng.random() < look.motion:  # a centred streak, so that no edge moves on average
        length = rng.uniform(2.0, 5.0)
        half = int(math.ceil(length / 2)) + 1
        kernel = np.zeros((2 * half + 1, 2 * half + 1), np.float32)
        md = np.array(unit(rng.uniform(0, np.pi)))
        _capsule(kernel, half - md * length / 2, half + md * length / 2, 0.5, 1.0)
        canvas = cv2.filter2D(canvas, -1, kernel / kernel.sum(), borderType=cv2.BORDER_REFLECT)
    canvas += rng.uniform(0.3, 1.5) * rng.standard_normal((h, 1), dtype=np.float32)
    image = sensor(rng, canvas, rng.uniform(*look.gain), rng.uniform(*look.read))

    side = 2.0 * hw + 64.0  # a person draws larger boxes around larger parts
    labels = tuple(
        SceneLabel(
            bbox=box_around(
                rng, (float(j.tip[0]), float(j.tip[1])), shape, (side * 0.85, side * 1.3)
            ),
            point=(float(j.tip[0]), float(j.tip[1])),
            direction=(float(j.direction[0]), float(j.direction[1])),
        )
        for j in joints
    )
    return Scene(image, labels, tuple(distractor_tips), side_of(labels[0].direction), overexposed)
