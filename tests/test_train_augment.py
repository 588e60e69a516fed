"""Augmentation moves boxes and points with the image; glare clips and leaves them alone."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from fgam.train.augment import AugmentParams, augment


def _disc_image(centre, radius=12, size=(128, 160)):
    img = np.full(size, 40, np.uint8)
    cv2.circle(img, (int(centre[0]), int(centre[1])), radius, 220, -1)
    return img


@pytest.mark.parametrize("seed", range(8))
def test_box_and_point_follow_the_object(seed):
    c = np.array([60.0, 50.0])
    img = _disc_image(c)
    boxes = np.array([[c[0] - 12, c[1] - 12, c[0] + 12, c[1] + 12]])
    points = c[None]
    params = AugmentParams(noise=(0.0, 0.0), gain=(1, 1), offset=0.0, gamma=(1, 1), glare_rate=0)
    out, b, p = augment(img, boxes, points, np.random.default_rng(seed), params)
    assert out.dtype == np.float32 and out.shape == img.shape
    assert b.shape == (1, 4) and p.shape == (1, 2)
    # the bright disc's centroid is where the point went, and the box is centred on it
    ys, xs = np.nonzero(out > 130)
    centroid = np.array([xs.mean(), ys.mean()])
    np.testing.assert_allclose(p[0], centroid, atol=1.0)
    np.testing.assert_allclose((b[0, :2] + b[0, 2:]) / 2, centroid, atol=1.0)


@pytest.mark.parametrize("seed", range(6))
def test_a_crop_keeps_the_object_with_its_box_and_point(seed):
    c = np.array([60.0, 50.0])
    img = _disc_image(c)
    boxes = np.array([[c[0] - 12, c[1] - 12, c[0] + 12, c[1] + 12]])
    params = AugmentParams(noise=(0.0, 0.0), gain=(1, 1), offset=0.0, gamma=(1, 1), glare_rate=0)
    rng = np.random.default_rng(seed)
    out, b, p = augment(img, boxes, c[None], rng, params, crop=(64, 96))
    assert out.shape == (64, 96) and out.dtype == np.float32
    if len(b) == 0:  # the crop missed the disc (1 time in 5 it is placed anywhere)
        assert not np.any(out > 130)
        return
    ys, xs = np.nonzero(out > 130)
    centroid = np.array([xs.mean(), ys.mean()])
    assert np.all(b[0, :2] >= 0) and b[0, 2] <= 96 and b[0, 3] <= 64
    if 12 < centroid[0] < 84 and 12 < centroid[1] < 52:  # the whole disc is in the crop
        np.testing.assert_allclose(p[0], centroid, atol=1.0)


def test_photometry_on_a_crop_spares_nothing_of_it():
    img = np.full((128, 160), 100, np.uint8)
    params = AugmentParams(gain=(1.3, 1.3), offset=0.0, gamma=(1, 1), noise=(0, 0), glare_rate=0)
    out, _, _ = augment(img, np.zeros((0, 4)), np.zeros((0, 2)), np.random.default_rng(0), params,
                        crop=(32, 48))  # fmt: skip
    assert out.shape == (32, 48)
    np.testing.assert_allclose(out, 130.0, atol=1e-3)


def test_flips_alone_are_exact():
    img = np.arange(12, dtype=np.uint8).reshape(3, 4) * 10
    params = AugmentParams(
        hflip=1.0, vflip=1.0, zoom=(1, 1), shear=0.0, shift=0.0, gain=(1, 1), offset=0.0,
        gamma=(1, 1), noise=(0, 0),
    )  # fmt: skip
    out, b, p = augment(img, np.array([[0, 0, 1, 1.0]]), np.array([[0.0, 0.0]]),
                        np.random.default_rng(0), params)  # fmt: skip
    np.testing.assert_allclose(out, img[::-1, ::-1].astype(np.float32), atol=1e-3)
    np.testing.assert_allclose(p, [[3.0, 2.0]])
    np.testing.assert_allclose(b, [[2.0, 1.0, 3.0, 2.0]])  # boxes share the points' frame


def test_boxes_leaving_the_image_are_dropped():
    img = _disc_image((5, 5))
    boxes = np.array([[-5.0, -5, 15, 15], [60, 50, 80, 70]])
    points = np.array([[5.0, 5], [70, 60]])
    params = AugmentParams(hflip=0, vflip=0, zoom=(1.15, 1.15), shear=0.0, shift=0.0)
    _, b, p = augment(img, boxes, points, np.random.default_rng(0), params)
    assert b.shape == (1, 4) and p.shape == (1, 2)
    assert np.all(b >= 0) and np.all(b[:, [0, 2]] <= 160) and np.all(b[:, [1, 3]] <= 128)


def test_photometry_stays_in_range_and_changes_levels():
    img = _disc_image((80, 64))
    out, _, _ = augment(img, np.zeros((0, 4)), np.zeros((0, 2)), np.random.default_rng(5))
    assert out.min() >= 0 and out.max() <= 255
    assert not np.allclose(out, img)


# --- glare --------------------------------------------------------------------------------

_FLAT = dict(gain=(1, 1), offset=0.0, gamma=(1, 1), noise=(0, 0))


def _grey(level=90.0, size=(128, 160)):
    return np.full(size, level, np.float32)


def test_glare_clips_at_the_white_level_and_only_brightens():
    img = _disc_image((80, 64))
    boxes, points = np.array([[68.0, 52, 92, 76]]), np.array([[80.0, 64]])
    for seed in range(6):
        on, b_on, p_on = augment(
            img, boxes, points, np.random.default_rng(seed), AugmentParams(glare_rate=1.0, **_FLAT)
        )
        off, b_off, p_off = augment(
            img, boxes, points, np.random.default_rng(seed), AugmentParams(glare_rate=0.0, **_FLAT)
        )
        assert on.max() == 255.0 and np.count_nonzero(on == 255.0) > np.count_nonzero(off == 255)
        assert np.all(on >= off - 1e-4)  # glare adds light, never takes it away
        # boxes and points are those of the same augmentation without glare
        np.testing.assert_array_equal(b_on, b_off)
        np.testing.assert_array_equal(p_on, p_off)


def test_clipped_pixels_stay_clipped_under_the_noise():
    params = AugmentParams(glare_rate=1.0, gain=(1, 1), offset=0.0, gamma=(1, 1), noise=(6, 6))
    out, _, _ = augment(
        _grey(), np.zeros((0, 4)), np.zeros((0, 2)), np.random.default_rng(1), params
    )
    # the glare's core lies far above 255, so noise added before the clip leaves a plateau
    ys, xs = np.nonzero(out == 255.0)
    assert len(ys) > 20
    core = out[
        int(np.median(ys)) - 1 : int(np.median(ys)) + 2,
        int(np.median(xs)) - 1 : int(np.median(xs)) + 2,
    ]
    assert np.all(core == 255.0)


def test_rate_zero_is_exactly_the_augmentation_without_glare():
    # reference: the output of augment() before glare existed (fgam 24cbfaa), same inputs
    img = np.arange(30, dtype=np.float32).reshape(5, 6) * 7 + 20
    boxes, points = np.array([[1.0, 1, 4, 4]]), np.array([[2.5, 2.0]])
    rng = np.random.default_rng(3)
    out, b, p = augment(img, boxes, points, rng, AugmentParams(glare_rate=0))
    expected = [
        [183.177, 175.900, 169.098, 162.015, 154.964, 149.983],
        [142.652, 135.480, 129.652, 122.258, 115.847, 111.530],
        [103.311, 96.165, 90.004, 84.168, 78.844, 72.132],
        [65.088, 59.849, 52.544, 47.010, 41.956, 36.827],
        [30.095, 24.955, 17.176, 14.580, 8.230, 3.649],
    ]
    np.testing.assert_allclose(out, expected, atol=2e-3)
    np.testing.assert_allclose(b, [[0.466, 0.0, 3.737, 3.037]], atol=2e-3)
    np.testing.assert_allclose(p, [[2.110, 1.947]], atol=2e-3)
    # and it drew as many numbers, so the next image of a batch is augmented as before
    assert rng.random() == 0.6576522108732432


def test_rate_zero_never_draws_glare_and_rate_one_always_does():
    for seed in range(20):
        args = (_grey(), np.zeros((0, 4)), np.zeros((0, 2)))
        off, _, _ = augment(
            *args, np.random.default_rng(seed), AugmentParams(glare_rate=0, **_FLAT)
        )
        on, _, _ = augment(*args, np.random.default_rng(seed), AugmentParams(glare_rate=1, **_FLAT))
        np.testing.assert_allclose(off, 90.0, atol=1e-3)
        assert on.max() == 255.0


def test_glare_comes_at_the_stated_rate():
    params = AugmentParams(glare_rate=0.3, **_FLAT)
    rng = np.random.default_rng(0)
    glared = [
        augment(_grey(), np.zeros((0, 4)), np.zeros((0, 2)), rng, params)[0].max() == 255.0
        for _ in range(400)
    ]
    assert 0.24 <= np.mean(glared) <= 0.36  # 400 draws: 0.3 +- 3 standard deviations


def test_glare_is_deterministic_from_the_generator():
    img, boxes, points = (
        _disc_image((80, 64)),
        np.array([[68.0, 52, 92, 76]]),
        np.array([[80.0, 64]]),
    )
    params = AugmentParams(glare_rate=1.0)
    a = augment(img, boxes, points, np.random.default_rng(11), params)
    b = augment(img, boxes, points, np.random.default_rng(11), params)
    c = augment(img, boxes, points, np.random.default_rng(12), params)
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x, y)
    assert not np.array_equal(a[0], c[0])


def test_glare_falls_on_tips_as_well_as_elsewhere():
    from fgam.train.augment import add_glare

    point = np.array([[40.0, 30.0]])
    on_tip = elsewhere = unlabelled_on_tip = 0
    for seed in range(100):
        out = np.minimum(add_glare(_grey(), point, np.random.default_rng(seed)), 255)
        on_tip += bool(np.any(out[25:36, 35:46] == 255))
        elsewhere += bool(np.any(out[:, 80:] == 255))
        free = np.minimum(add_glare(_grey(), np.zeros((0, 2)), np.random.default_rng(seed)), 255)
        unlabelled_on_tip += bool(np.any(free[25:36, 35:46] == 255))
    # about 3 in 4 glares reach the labelled tip, against 1 in 4 placed at random
    assert on_tip >= 55 and unlabelled_on_tip <= 40 and elsewhere >= 40


def test_add_glare_leaves_its_input_alone():
    from fgam.train.augment import add_glare

    img = _grey()
    out = add_glare(img, np.zeros((0, 2)), np.random.default_rng(0))
    assert np.all(img == 90.0) and out.dtype == np.float32 and out.max() > 255


def test_fgam_train_takes_the_glare_rate():
    import argparse
    from pathlib import Path

    from fgam.train.cli import add_train_arguments, options_from_args
    from fgam.train.options import TrainOptions

    parser = argparse.ArgumentParser()
    add_train_arguments(parser)
    base = ["--data", "d.json", "--out", "m"]
    assert options_from_args(parser.parse_args(base)).glare_rate == AugmentParams().glare_rate
    assert options_from_args(parser.parse_args([*base, "--glare-rate", "0"])).glare_rate == 0.0
    for bad in (-0.1, 1.5):
        with pytest.raises(ValueError, match="glare rate"):
            TrainOptions(data=Path("d.json"), out=Path("m"), glare_rate=bad).validate()
