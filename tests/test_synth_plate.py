"""Tests of the second scene family, ``plate`` (fgam.scenes.plate), and its looks."""

from __future__ import annotations

import json
import math

import cv2
import numpy as np
import pytest

from fgam.dataset import load_coco
from fgam.scenes._raster import composite
from fgam.scenes.plate import (
    BASE_KINDS,
    PART_KINDS,
    _layout,
    _Part,
    _part_layer,
    _part_sd,
    _tip_against,
)
from fgam.synth import (
    FAMILIES,
    IMAGE_SIZE,
    LOOKS,
    SIDES,
    default_glare,
    render_scene,
    scene_rng,
    write_synthetic_dataset,
)

LIGHT = np.array([0.3, -0.2, 0.93])


def _part(kind="rod", end="flat", hw=14.0, chamfer=3.0):
    return _Part(kind, hw, end, chamfer, 3.0, 120.0, 60.0, 20.0, 2 * hw)


@pytest.mark.parametrize("end", ["flat", "chamfer", "round"])
@pytest.mark.parametrize("tilt", [0.0, 3.5, -5.0])
def test_the_nearest_point_of_the_end_keeps_the_gap(end, tilt):
    part = _part(end=end)
    normal = np.array([0.0, -1.0])  # the edge is the line y = 500, the base below it
    edge = np.array([300.0, 500.0])
    t = math.radians(90.0 + tilt)
    direction = np.array([math.cos(t), math.sin(t)])  # pointing down, at the base
    gap = 0.7
    tip = _tip_against(part, edge, normal, direction, gap)
    # On a fine grid around the end, the part's points (sd <= 0: exact, whatever the
    # distance's error) come no nearer than `gap` to the edge, and one comes that near.
    g = np.arange(-20.0, 20.0, 0.01)
    xs, ys = np.meshgrid(tip[0] + g, tip[1] + np.arange(-3.0, 2.0, 0.01))
    rx, ry = xs - tip[0], ys - tip[1]
    a = rx * direction[0] + ry * direction[1]
    s = ry * direction[0] - rx * direction[1]
    inside = _part_sd(part, a.astype(np.float32), s.astype(np.float32), 300.0) <= 0
    nearest = float((500.0 - ys[inside]).min())
    assert nearest == pytest.approx(gap, abs=0.015)
    if tilt == 0.0:
        assert tip[1] == pytest.approx(500.0 - gap, abs=1e-9)


def test_flat_part_coverage_is_exact_to_subpixel():
    part = _part(kind="bar", hw=12.5)
    tip, length = np.array([150.3, 60.7]), 90.25
    layer = _part_layer(
        np.random.default_rng(0), part, tip, np.array([1.0, 0.0]), length, LIGHT, (130, 220)
    )
    cov = np.zeros((130, 220))
    cov[layer.y0 : layer.y1, layer.x0 : layer.x1] = layer.coverage
    row = cov[61]
    assert row.sum() == pytest.approx(length, abs=1e-4)
    assert (row * np.arange(220)).sum() / row.sum() == pytest.approx(tip[0] - length / 2, abs=1e-3)
    col = cov[:, 100]
    assert col.sum() == pytest.approx(2 * part.half_width, abs=1e-4)
    assert (col * np.arange(130)).sum() / col.sum() == pytest.approx(tip[1], abs=1e-3)


@pytest.mark.parametrize("end", ["flat", "round"])
def test_tilted_part_has_the_right_area_and_reach(end):
    part = _part(end=end, hw=11.0)
    a = math.radians(-28.0)
    d = np.array([math.cos(a), math.sin(a)])
    tip, length = np.array([180.4, 90.2]), 120.0
    layer = _part_layer(np.random.default_rng(2), part, tip, d, length, LIGHT, (300, 300))
    cov = np.zeros((300, 300))
    cov[layer.y0 : layer.y1, layer.x0 : layer.x1] = layer.coverage
    hw = part.half_width
    # A round end makes a capsule (its far end is round too), centred half-way.
    area = 2 * hw * length if end == "flat" else 2 * hw * (length - hw) + math.pi * hw * hw
    middle = length / 2 if end == "flat" else (length + hw) / 2
    assert cov.sum() == pytest.approx(area, rel=2e-3)
    ys, xs = np.mgrid[0:300, 0:300]
    cx, cy = (cov * xs).sum() / cov.sum(), (cov * ys).sum() / cov.sum()
    assert cx == pytest.approx(tip[0] - d[0] * middle, abs=0.02)
    assert cy == pytest.approx(tip[1] - d[1] * middle, abs=0.02)


@pytest.fixture(scope="module")
def scenes():
    return [render_scene(scene_rng(5, i), family="plate", glare=0.0) for i in range(6)]


def _profile(image, point, d, n, ts, offsets):
    rows = []
    for o in offsets:
        pts = np.asarray(point) + np.outer(ts, d) + o * n
        mx, my = pts[:, 0].astype(np.float32)[None], pts[:, 1].astype(np.float32)[None]
        rows.append(cv2.remap(image.astype(np.float32), mx, my, cv2.INTER_LINEAR)[0])
    return np.mean(rows, axis=0)


def _crossing(ts, prof, inner, outer):
    """Where `prof` crosses half-way from its level at `inner` to its level at `outer`."""
    a = prof[np.argmin(np.abs(ts - inner))]
    b = prof[np.argmin(np.abs(ts - outer))]
    half = (a + b) / 2
    sign = np.sign(a - half)
    lo, hi = sorted((inner, outer))
    idx = np.flatnonzero((ts >= lo) & (ts <= hi))
    if outer < inner:
        idx = idx[::-1]
    for i, j in zip(idx[:-1], idx[1:], strict=True):
        if np.sign(prof[i] - half) == sign and np.sign(prof[j] - half) != sign:
            return float(ts[i] + (prof[i] - half) / (prof[i] - prof[j]) * (ts[j] - ts[i]))
    raise AssertionError("no crossing")


def test_scene_image_and_labels(scenes):
    h, w = IMAGE_SIZE
    for scene in scenes:
        assert scene.family == "plate" and scene.look == "standard"
        assert scene.image.dtype == np.uint8 and scene.image.shape == (h, w)
        assert scene.side in SIDES and len(scene.labels) == 2
        assert 15 < scene.image.mean() < 220 and scene.image.std() > 10
        for lab in scene.labels:
            x, y = lab.point
            bx, by, bw, bh = lab.bbox
            assert 70 <= x <= w - 70 and 70 <= y <= h - 70
            assert bx <= x <= bx + bw and by <= y <= by + bh
            assert 0 <= bx and bx + bw <= w and 0 <= by and by + bh <= h
            assert 60 <= bw <= 170 and 60 <= bh <= 170
            assert math.hypot(bx + bw / 2 - x, by + bh / 2 - y) <= 18.0 + 1e-6
            assert math.hypot(*lab.direction) == pytest.approx(1.0)
        for px, py in scene.distractors:
            assert (
                min(math.hypot(px - lab.point[0], py - lab.point[1]) for lab in scene.labels) > 86
            )
        (x0, y0), (x1, y1) = (lab.point for lab in scene.labels)
        assert math.hypot(x1 - x0, y1 - y0) > 40


@pytest.mark.parametrize("tilt", [0.0, 4.0])
def test_a_blurred_part_ends_and_is_centred_at_its_label(tilt):
    # The scene's pipeline on one part against a plate edge: layers, compositing, lens blur.
    # With one grey for the table and the plate, the image is a step at the part's outline.
    shape = (200, 240)
    t = math.radians(90.0 + tilt)
    d = np.array([math.cos(t), math.sin(t)])
    n = np.array([-d[1], d[0]])
    part = _part(kind="bar", hw=13.0)
    tip = _tip_against(part, np.array([120.0, 120.3]), np.array([0.0, -1.0]), d, 0.6)
    layer = _part_layer(np.random.default_rng(1), part, tip, d, 400.0, LIGHT, shape)
    layer.value[:] = 170.0
    canvas = np.full(shape, 40.0, np.float32)
    composite(canvas, [layer])
    image = cv2.GaussianBlur(canvas, (0, 0), 1.2)
    ts = np.arange(-12.0, 8.0, 0.25)
    prof = _profile(image, tip, d, n, ts, [-2.0, 0.0, 2.0])
    assert _crossing(ts, prof, -6.0, 5.0) == pytest.approx(0.0, abs=0.05)
    ts = np.arange(-25.0, 25.0, 0.25)
    prof = _profile(image, tip - 15 * d, n, d, ts, [0.0])
    left, right = _crossing(ts, prof, -8.0, -20.0), _crossing(ts, prof, 8.0, 20.0)
    assert left == pytest.approx(-13.0, abs=0.05) and right == pytest.approx(13.0, abs=0.05)


def test_scenes_are_deterministic_per_seed_and_index():
    a = render_scene(scene_rng(5, 2), (400, 400), family="plate", look="harsh")
    b = render_scene(scene_rng(5, 2), (400, 400), family="plate", look="harsh")
    c = render_scene(scene_rng(5, 3), (400, 400), family="plate", look="harsh")
    d = render_scene(scene_rng(5, 2), (400, 400), family="shelf", look="harsh")
    assert np.array_equal(a.image, b.image) and a.labels == b.labels
    assert a.distractors == b.distractors
    assert not np.array_equal(a.image, c.image)
    assert not np.array_equal(a.image, d.image)


def test_small_scenes_keep_their_labels_inside():
    for i in range(40):
        scene = render_scene(scene_rng(9, i), (400, 480), family="plate")
        for lab in scene.labels:
            bx, by, bw, bh = lab.bbox
            assert bx <= lab.point[0] <= bx + bw and by <= lab.point[1] <= by + bh
            assert 0 <= bx and bx + bw <= 480 and 0 <= by and by + bh <= 400


def test_the_family_varies_its_geometry():
    small = [render_scene(scene_rng(11, i), (400, 400), family="plate") for i in range(40)]
    assert {s.side for s in small} == set(SIDES)
    # Layouts alone (no drawing): every base, and parts welded side by side, at right
    # angles (the two legs of a bracket) and from both sides of a tube.
    kinds, turns = set(), []
    for i in range(150):
        base, _, joints = _layout(scene_rng(12, i), IMAGE_SIZE, 1.0, _part())
        kinds.add(base.kind)
        turns.append(float(np.dot(joints[0].direction, joints[1].direction)))
        for j in joints:
            assert 70 <= j.tip[0] <= IMAGE_SIZE[1] - 70 and 70 <= j.tip[1] <= IMAGE_SIZE[0] - 70
    assert kinds == set(BASE_KINDS)
    assert max(turns) > 0.99 and min(np.abs(turns)) < 0.2 and min(turns) < -0.99


def test_harsh_plate_is_harsher():
    std = [render_scene(scene_rng(8, i), family="plate", glare=0.0) for i in range(4)]
    harsh = [
        render_scene(scene_rng(8, i), family="plate", look="harsh", glare=0.0) for i in range(4)
    ]
    assert sum(len(s.distractors) for s in harsh) > sum(len(s.distractors) for s in std)

    def noise(s):
        return float(np.median(np.abs(np.diff(s.image.astype(np.float32), axis=1))))

    assert np.mean([noise(s) for s in harsh]) > np.mean([noise(s) for s in std])


def test_families_and_looks_are_named():
    assert FAMILIES == ("shelf", "plate") and LOOKS == ("standard", "harsh")
    assert PART_KINDS == ("rod", "bar", "box")
    assert default_glare("plate") == 0.05 and default_glare("plate", "harsh") == 0.8
    with pytest.raises(ValueError, match="family"):
        render_scene(scene_rng(0, 0), (400, 400), family="sleeve")
    with pytest.raises(ValueError, match="look"):
        render_scene(scene_rng(0, 0), (400, 400), family="plate", look="grim")
    with pytest.raises(ValueError, match="glare"):
        render_scene(scene_rng(0, 0), (400, 400), family="plate", glare=2.0)


def test_write_a_plate_dataset(tmp_path):
    path = write_synthetic_dataset(tmp_path, 2, seed=4, family="plate", look="harsh", glare=0.5)
    info = json.loads(path.read_text())["info"]
    assert info["family"] == "plate" and info["look"] == "harsh" and info["glare"] == 0.5
    data = load_coco(path)
    for i, rec in enumerate(data.images):
        scene = render_scene(scene_rng(4, i), family="plate", look="harsh", glare=0.5)
        assert np.array_equal(data.read(rec), scene.image)
        got = [a.point for a in rec.annotations]
        np.testing.assert_allclose(got, [lab.point for lab in scene.labels], atol=1e-9)
    # The look's own glare share is not written down.
    again = write_synthetic_dataset(
        tmp_path / "b", 1, seed=4, family="plate", look="harsh", glare=0.8
    )
    assert "glare" not in json.loads(again.read_text())["info"]
