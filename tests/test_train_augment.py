"""Augmentation moves boxes and points with the image."""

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
    params = AugmentParams(noise=(0.0, 0.0), gain=(1, 1), offset=0.0, gamma=(1, 1))
    out, b, p = augment(img, boxes, points, np.random.default_rng(seed), params)
    assert out.dtype == np.float32 and out.shape == img.shape
    assert b.shape == (1, 4) and p.shape == (1, 2)
    # the bright disc's centroid is where the point went, and the box is centred on it
    ys, xs = np.nonzero(out > 130)
    centroid = np.array([xs.mean(), ys.mean()])
    np.testing.assert_allclose(p[0], centroid, atol=1.0)
    np.testing.assert_allclose((b[0, :2] + b[0, 2:]) / 2, centroid, atol=1.0)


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
