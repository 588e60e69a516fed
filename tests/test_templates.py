"""Tests of the tip templates (fgam.templates)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from fgam.matcher import locate
from fgam.synth import SIDES, render_scene, scene_rng
from fgam.templates import build_templates, cut_patch, find_orientations


def _bar_image(tip_x: float, tip_y: float, from_left: bool = True) -> np.ndarray:
    """A bright 32 px bar ending at (tip_x, tip_y) with an exactly anti-aliased end."""
    xs = np.arange(96, dtype=np.float64)[None, :]
    ys = np.arange(80, dtype=np.float64)[:, None]
    along = (xs - tip_x) if from_left else (tip_x - xs)
    sd = np.maximum(np.abs(ys - tip_y) - 16.0, along)
    cov = np.clip(0.5 - sd, 0.0, 1.0)
    shade = 120.0 + 60.0 * np.cos(np.clip((ys - tip_y) / 16.0, -1, 1) * 1.2)
    return np.rint(30.0 + cov * (shade - 30.0)).astype(np.uint8)


def test_cut_patch_is_centred_on_the_point():
    ramp = np.add.outer(np.arange(60) * 100.0, np.arange(70)).astype(np.float32)
    patch = cut_patch(ramp, (20.3, 30.6), (40, 30))
    assert patch.shape == (40, 30)
    # Pixel (i, j) samples (x - 14.5 + j, y - 19.5 + i): the centre (14.5, 19.5) is the point.
    assert patch[0, 0] == pytest.approx(100 * (30.6 - 19.5) + (20.3 - 14.5), abs=1e-2)
    centre = patch[19:21, 14:16].mean()
    assert centre == pytest.approx(100 * 30.6 + 20.3, abs=1e-2)


def test_one_orientation_gives_one_template_centred_on_the_tip():
    rng = np.random.default_rng(0)
    images, points = [], []
    for _ in range(6):
        x, y = 48 + rng.uniform(-3, 3), 40 + rng.uniform(-3, 3)
        images.append(_bar_image(x, y))
        points.append([(x, y)])
    templates = build_templates(images, points)
    assert len(templates) == 1
    t = templates[0]
    assert t.dtype == np.uint8 and t.shape == (40, 30)
    # Bar on the left half, dark on the right; the edge between columns 14 and 15.
    assert t[20, :14].min() > 100 and t[20, 16:].max() < 40
    # The template matches the tip of a new image at the labelled point.
    img = _bar_image(50.4, 37.7)
    res = locate(img, templates, [(10, 5, 90, 75)], pool=1)
    assert res.points[0] == pytest.approx((50.4, 37.7), abs=0.3)


def test_vertical_tips_get_transposed_templates():
    images = [_bar_image(48 + d, 40 - d).T.copy() for d in (0.0, 0.3, 0.7)]
    points = [[(40 - d, 48 + d)] for d in (0.0, 0.3, 0.7)]
    (t,) = build_templates(images, points)
    assert t.shape == (30, 40)


def test_small_clusters_are_dropped_and_order_is_stable():
    images = [_bar_image(48 + 0.1 * i, 40) for i in range(12)] + [_bar_image(48, 40, False)]
    points = [[(48 + 0.1 * i, 40)] for i in range(12)] + [[(48, 40)]]
    found = find_orientations(images, points)
    assert len(found) == 1 and len(found[0].members) == 12
    assert (12, 0) not in found[0].members
    # With enough of them, the mirrored tips become an orientation of their own.
    images += [_bar_image(48 + 0.2 * i, 40, False) for i in range(4)]
    points += [[(48 + 0.2 * i, 40)] for i in range(4)]
    found = find_orientations(images, points)
    assert [len(o.members) for o in found] == [12, 5]
    assert found[1].template[20, 16:].min() > 100  # bar on the right
    again = find_orientations(images, points)
    assert all(np.array_equal(a.template, b.template) for a, b in zip(found, again, strict=True))


def test_four_orientations_are_found_and_localized():
    """Train on tips from four sides; every orientation is localized in unseen scenes."""
    scenes = {side: [] for side in SIDES}
    i = 0
    while min(len(v) for v in scenes.values()) < 5:
        scene = render_scene(scene_rng(11, i), (400, 400))
        if not scene.overexposed:
            scenes[scene.side].append(scene)
        i += 1
    train = [s for v in scenes.values() for s in v[:4]]
    test = [v[4] for v in scenes.values()]
    templates = build_templates(
        [s.image for s in train], [[lab.point for lab in s.labels] for s in train]
    )
    shapes = sorted(t.shape for t in templates)
    assert 4 <= len(templates) <= 8
    assert (40, 30) in shapes and (30, 40) in shapes
    errors = []
    for scene in test:
        boxes = [(x, y, x + w, y + h) for (x, y, w, h) in (lab.bbox for lab in scene.labels)]
        res = locate(scene.image, templates, boxes)
        for lab, p in zip(scene.labels, res.points, strict=True):
            errors.append(math.hypot(p[0] - lab.point[0], p[1] - lab.point[1]))
            assert errors[-1] <= 7.0, scene.side  # the paper's criterion of a correct point
    assert np.mean(errors) < 2.5


def _turned_bar(degrees: float, tip=(60.0, 60.0), size: int = 120) -> np.ndarray:
    """A bright 32 px bar from the left ending at `tip`, turned by `degrees` about it."""
    a = math.radians(degrees)
    xs = np.arange(size, dtype=np.float64)[None, :] - tip[0]
    ys = np.arange(size, dtype=np.float64)[:, None] - tip[1]
    along, across = xs * math.cos(a) - ys * math.sin(a), xs * math.sin(a) + ys * math.cos(a)
    cov = np.clip(0.5 - np.maximum(np.abs(across) - 16.0, along), 0.0, 1.0)
    shade = 120.0 + 60.0 * np.cos(np.clip(across / 16.0, -1, 1) * 1.2)
    return np.rint(30.0 + cov * (shade - 30.0)).astype(np.uint8)


def test_tips_that_turn_get_one_template_per_angle():
    turns = np.linspace(-20, 20, 30)
    images = [_turned_bar(d) for d in turns]
    points = [[(60.0, 60.0)]] * len(images)
    found = find_orientations(images, points)
    assert len(found) >= 3 and {o.transform for o in found} == {found[0].transform}
    angles = sorted(o.angle for o in found)
    assert angles[0] < -10 and angles[-1] > 10  # the turns are followed, in steps
    members = sorted(m for o in found for m in o.members)
    assert members == [(i, 0) for i in range(len(images))]  # each tip in one angle's
    # A new tip turned near the ends is found where it is, closer than one mean finds it.
    plain = np.mean([cut_patch(im.astype(np.float32), (60.0, 60.0), (40, 30)) for im in images], 0)
    plain = np.clip(np.rint(plain), 0, 255).astype(np.uint8)
    for d in (-17.0, 17.0):
        img = _turned_bar(d, tip=(61.3, 58.6))
        turned = locate(img, [o.template for o in found], [(20, 20, 100, 100)], pool=1)
        single = locate(img, [plain], [(20, 20, 100, 100)], pool=1)
        err = [math.dist(r.points[0], (61.3, 58.6)) for r in (turned, single)]
        assert err[0] < 1.0 and err[0] < err[1], err


def test_tips_that_hardly_turn_keep_one_template():
    images = [_turned_bar(d) for d in np.linspace(-3, 3, 12)]
    (found,) = find_orientations(images, [[(60.0, 60.0)]] * 12)
    assert found.angle == 0.0 and len(found.members) == 12


@pytest.mark.parametrize(
    "images, points, size, match",
    [
        ([np.zeros((9, 9), np.uint8)], [], (40, 30), "1 images but 0"),
        ([np.zeros((9, 9), np.float32)], [[(4, 4)]], (40, 30), "uint8 2-D"),
        ([np.zeros((9, 9), np.uint8)], [[(4, np.nan)]], (40, 30), "finite"),
        ([np.zeros((9, 9), np.uint8)], [np.zeros((0, 2))], (40, 30), "no points"),
        ([np.zeros((9, 9), np.uint8)], [[(4, 4)]], (40, 2), "size"),
    ],
)
def test_bad_inputs_raise(images, points, size, match):
    with pytest.raises(ValueError, match=match):
        build_templates(images, points, size)


def test_unit_vector_is_a_normalized_row_bit_for_bit():
    from fgam.templates import _normalized, unit_vector

    rng = np.random.default_rng(3)
    for shape in [(40, 30), (30, 40), (80, 60), (7,)]:
        for dtype in (np.uint8, np.float32, np.float64):
            a = (rng.random(shape) * 255).astype(dtype)
            u = unit_vector(a)
            assert u.dtype == np.float64 and u.shape == (a.size,)
            np.testing.assert_array_equal(u, _normalized(a[None])[0])
            assert abs(u.sum()) < 1e-9 and u @ u == pytest.approx(1.0)
    assert not unit_vector(np.full((40, 30), 9, np.uint8)).any()  # constant: zeros
    assert unit_vector(np.zeros((0, 3))).shape == (0,)


def test_cut_patch_far_outside_is_the_border_and_nan_is_refused():
    img = np.zeros((20, 30), np.uint8)
    img[:, -1] = 200  # the right-hand border
    img[:, 0] = 50  # the left-hand one
    for x, border in ((-1e20, 50), (-1e6, 50), (1e20, 200), (1e6, 200)):
        patch = cut_patch(img, (x, 10.0), (5, 5))
        assert np.all(patch == border), (x, np.unique(patch))
    for bad in ((math.nan, 3.0), (3.0, math.inf)):
        with pytest.raises(ValueError, match="must be finite"):
            cut_patch(img, bad, (5, 5))
