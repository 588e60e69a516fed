"""Tests of the synthetic scene renderer (fgam.synth)."""

from __future__ import annotations

import hashlib
import json
import math

import cv2
import numpy as np
import pytest

from fgam.dataset import load_coco
from fgam.scenes.shelf import _rod_layer
from fgam.synth import (
    IMAGE_SIZE,
    SIDES,
    render_scene,
    scene_rng,
    write_synthetic_dataset,
)

LIGHT = np.array([0.0, 0.0, 1.0])


def _tip_offset(image: np.ndarray, point, direction) -> float:
    """Where, along the rod, the image crosses half-way from rod to gap (0 = at `point`)."""
    d = np.asarray(direction, np.float64)
    n = np.array([-d[1], d[0]])
    ts = np.arange(-12.0, 8.0, 0.25)
    profiles = []
    for o in np.arange(-6.0, 6.5, 1.0):
        pts = np.asarray(point) + np.outer(ts, d) + o * n
        mx, my = pts[:, 0].astype(np.float32)[None], pts[:, 1].astype(np.float32)[None]
        profiles.append(cv2.remap(image.astype(np.float32), mx, my, cv2.INTER_LINEAR)[0])
    prof = np.mean(profiles, axis=0)
    hi = prof[(ts >= -9) & (ts <= -4)].mean()
    lo = prof[(ts >= 2) & (ts <= 3)].mean()
    half = (hi + lo) / 2
    i = int(np.flatnonzero((ts > -4) & (prof < half))[0])
    return float(ts[i - 1] + (prof[i - 1] - half) / (prof[i - 1] - prof[i]) * 0.25)


def test_rod_coverage_is_exact_to_subpixel():
    rng = np.random.default_rng(0)
    tip, length, radius = (100.3, 50.7), 60.25, 16.0
    layer = _rod_layer(rng, tip, (1.0, 0.0), radius, length, LIGHT, (120, 200))
    cov = np.zeros((120, 200))
    cov[layer.y0 : layer.y1, layer.x0 : layer.x1] = layer.coverage
    # Along a row through the rod the coverage adds up to the length, and ends at the tip.
    row = cov[51]
    assert row.sum() == pytest.approx(length, abs=1e-4)
    xs = np.arange(200)
    assert (row * xs).sum() / row.sum() == pytest.approx(tip[0] - length / 2, abs=1e-3)
    # Across, it adds up to the diameter, centred on the axis.
    col = cov[:, 80]
    assert col.sum() == pytest.approx(2 * radius, abs=1e-4)
    assert (col * np.arange(120)).sum() / col.sum() == pytest.approx(tip[1], abs=1e-3)


def test_tilted_rod_has_the_right_area_and_centroid():
    rng = np.random.default_rng(1)
    a = math.radians(33.0)
    d = (math.cos(a), math.sin(a))
    tip, length, radius = (150.2, 130.9), 80.0, 16.0
    layer = _rod_layer(rng, tip, d, radius, length, LIGHT, (260, 260))
    cov = np.zeros((260, 260))
    cov[layer.y0 : layer.y1, layer.x0 : layer.x1] = layer.coverage
    assert cov.sum() == pytest.approx(2 * radius * length, rel=2e-3)
    ys, xs = np.mgrid[0:260, 0:260]
    cx, cy = (cov * xs).sum() / cov.sum(), (cov * ys).sum() / cov.sum()
    assert cx == pytest.approx(tip[0] - d[0] * length / 2, abs=0.02)
    assert cy == pytest.approx(tip[1] - d[1] * length / 2, abs=0.02)


@pytest.fixture(scope="module")
def scenes():
    return [render_scene(scene_rng(3, i)) for i in (1, 3, 6)]


def test_scene_image_and_labels(scenes):
    for scene in scenes:
        h, w = IMAGE_SIZE
        assert scene.image.dtype == np.uint8 and scene.image.shape == (h, w)
        assert scene.side in SIDES
        assert len(scene.labels) == 2
        assert 20 < scene.image.mean() < 200 and scene.image.std() > 10
        for lab in scene.labels:
            x, y = lab.point
            bx, by, bw, bh = lab.bbox
            assert 50 < x < w - 50 and 50 < y < h - 50
            assert bx <= x <= bx + bw and by <= y <= by + bh
            assert 0 <= bx and bx + bw <= w and 0 <= by and by + bh <= h
            assert 80 <= bw <= 130 and 80 <= bh <= 130
            assert math.hypot(bx + bw / 2 - x, by + bh / 2 - y) <= 20.0
            # The rod arrives along `direction`, which is one of the four sides, a few degrees off.
            angle = math.degrees(math.atan2(lab.direction[1], lab.direction[0]))
            side_angle = 90.0 * SIDES.index(scene.side)
            assert abs((angle - side_angle + 180) % 360 - 180) <= 3.0
        for dx, dy in scene.distractors:
            assert (
                min(math.hypot(dx - lab.point[0], dy - lab.point[1]) for lab in scene.labels) > 85
            )


def test_label_is_the_middle_of_the_rod_end(scenes):
    for scene in scenes:
        assert not scene.overexposed
        for lab in scene.labels:
            assert abs(_tip_offset(scene.image, lab.point, lab.direction)) < 0.5
        # The two rods come from the same side, parallel, about 90 px apart.
        (x0, y0), (x1, y1) = (lab.point for lab in scene.labels)
        assert 75 < math.hypot(x1 - x0, y1 - y0) < 110


def test_scene_unpacks_as_image_and_labels(scenes):
    image, objects = scenes[0]
    assert image is scenes[0].image
    assert [pt for _, pt in objects] == [lab.point for lab in scenes[0].labels]


def test_scenes_are_deterministic_per_seed_and_index():
    a = render_scene(scene_rng(5, 2), (400, 400))
    b = render_scene(scene_rng(5, 2), (400, 400))
    c = render_scene(scene_rng(5, 3), (400, 400))
    assert np.array_equal(a.image, b.image) and a.labels == b.labels
    assert not np.array_equal(a.image, c.image)


def test_orientations_vary_and_some_scenes_are_overexposed():
    sides, over = set(), None
    for i in range(60):
        scene = render_scene(scene_rng(0, i), (400, 400))
        sides.add(scene.side)
        if scene.overexposed and over is None:
            over = scene
        if len(sides) == 4 and over is not None:
            break
    assert sides == set(SIDES)
    assert over is not None
    assert (over.image == 255).mean() > 0.005


def test_write_synthetic_dataset(tmp_path):
    path = write_synthetic_dataset(tmp_path / "a", 2, seed=7)
    assert path == tmp_path / "a" / "annotations.json"
    data = load_coco(path)
    assert [r.file_name for r in data.images] == ["images/0000.png", "images/0001.png"]
    assert data.categories[0]["name"] == "joint" and data.categories[0]["keypoints"] == ["tip"]
    for i, rec in enumerate(data.images):
        assert (rec.height, rec.width) == IMAGE_SIZE and len(rec.annotations) == 2
        scene = render_scene(scene_rng(7, i))
        assert np.array_equal(data.read(rec), scene.image)
        got = np.array([a.point for a in rec.annotations])
        np.testing.assert_allclose(got, [lab.point for lab in scene.labels], atol=1e-9)
    ids = [a.id for r in data.images for a in r.annotations]
    assert len(set(ids)) == len(ids) == 4
    # Same seed, same files.
    again = write_synthetic_dataset(tmp_path / "b", 2, seed=7)
    assert (
        json.loads(again.read_text())["annotations"] == json.loads(path.read_text())["annotations"]
    )


@pytest.mark.parametrize("n, seed", [(0, 1), (-1, 1), (2.5, 1), (1, -3), (True, 1)])
def test_write_synthetic_dataset_rejects_bad_arguments(tmp_path, n, seed):
    with pytest.raises(ValueError):
        write_synthetic_dataset(tmp_path, n, seed)


def test_render_rejects_tiny_sizes():
    with pytest.raises(ValueError, match="at least"):
        render_scene(np.random.default_rng(0), (100, 100))


def test_glare_share_changes_only_the_scenes_it_decides():
    # One draw decides; scenes that get no glare at either share are the same image, and a
    # share of 1 puts a glare in every scene, 0 in none.
    for i in range(4):
        base = render_scene(scene_rng(0, i), (400, 400))
        none = render_scene(scene_rng(0, i), (400, 400), glare=0.0)
        every = render_scene(scene_rng(0, i), (400, 400), glare=1.0)
        assert not none.overexposed and every.overexposed
        if not base.overexposed:
            assert np.array_equal(base.image, none.image) and base.labels == none.labels
        assert every.labels[0].point == base.labels[0].point
        assert (every.image == 255).sum() > (none.image == 255).sum()


@pytest.mark.parametrize("glare", [-0.1, 1.01, float("nan"), "0.5", True])
def test_render_rejects_bad_glare(glare):
    with pytest.raises(ValueError, match="glare"):
        render_scene(scene_rng(0, 0), (400, 400), glare=glare)


def test_glare_share_is_recorded_only_when_not_the_default(tmp_path):
    info = json.loads(write_synthetic_dataset(tmp_path / "a", 1, seed=2).read_text())["info"]
    assert "glare" not in info
    path = write_synthetic_dataset(tmp_path / "b", 1, seed=2, glare=0.6)
    assert json.loads(path.read_text())["info"]["glare"] == 0.6


def test_default_scenes_are_the_bundled_models_dataset():
    # `fgam synth --n 159 --seed 0` made the bundled model's data; its scenes must not move.
    # Labels hang on NumPy's generator only; the image also on OpenCV's resize and blur.
    scene = render_scene(scene_rng(0, 0))
    assert [lab.point for lab in scene.labels] == [
        (660.1837970072228, 592.1566906498251),
        (655.5351246493194, 498.6847788206074),
    ]
    assert [lab.bbox for lab in scene.labels] == [
        (606.85, 539.59, 93.1, 110.7),
        (602.39, 465.51, 85.24, 86.79),
    ]
    assert hashlib.md5(scene.image.tobytes()).hexdigest() == "dfad0eb2319ec822db14d39c7da44747"


def test_harsh_shelf_is_harsher():
    std = [render_scene(scene_rng(8, i)) for i in range(4)]
    harsh = [render_scene(scene_rng(8, i), look="harsh", glare=0.0) for i in range(4)]
    assert all(s.look == "harsh" and s.family == "shelf" for s in harsh)
    assert sum(len(s.distractors) for s in harsh) > sum(len(s.distractors) for s in std)

    # Sensor noise: the spread of the difference of neighbouring pixels.
    def noise(s):
        return float(np.median(np.abs(np.diff(s.image.astype(np.float32), axis=1))))

    assert np.mean([noise(s) for s in harsh]) > np.mean([noise(s) for s in std])
    # Labels stay exact in the harsh look too.
    for s in harsh:
        for lab in s.labels:
            assert abs(_tip_offset(s.image, lab.point, lab.direction)) < 0.6


@pytest.mark.parametrize("family", ["shelf", "plate"])
def test_harsh_looks_put_a_glare_in_most_scenes(family):
    scenes = [
        render_scene(scene_rng(2, i), (400, 400), family=family, look="harsh") for i in range(20)
    ]
    assert sum(s.overexposed for s in scenes) >= 12
