"""Masked NCC (``mask_level``) of fgam.matcher: image pixels at or above the clip level leave
every window's sums; checked against a float64 reference, across kernel paths and with
hypothesis."""

from __future__ import annotations

import os

import cv2
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from test_matcher_reference import masked_ncc_reference

from fgam.matcher import available_paths, locate, match_template

PATHS = available_paths()
EXAMPLES = 500 if os.environ.get("CI", "").lower() in ("1", "true", "yes") else 100
PROFILE = settings(
    max_examples=EXAMPLES, deadline=None, suppress_health_check=[HealthCheck.too_slow]
)


def glare_scene(seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A textured 90 x 120 image, a 30 x 40 template cut from it, and the same image with a
    saturated blob over half of the template's place."""
    rng = np.random.default_rng(seed)
    img = cv2.GaussianBlur(rng.integers(20, 230, (90, 120), dtype=np.uint8), (5, 5), 0)
    tpl = img[30:60, 40:80].copy()
    glare = img.copy()
    y, x = np.mgrid[0:90, 0:120]
    glare[(x - 75) ** 2 + (y - 40) ** 2 < 15**2] = 255
    return img, tpl, glare


@pytest.mark.parametrize("path", PATHS)
def test_masked_ncc_equals_the_reference(path):
    _, tpl, glare = glare_scene()
    got = match_template(glare, tpl, mask_level=250, path=path)
    ref = masked_ncc_reference(glare, tpl, 250)
    assert np.abs(got - ref).max() < 1e-6
    assert got[30, 40] == pytest.approx(1.0, abs=1e-6)  # the valid pixels match exactly
    assert match_template(glare, tpl, path=path)[30, 40] < 0.9  # the glare spoils plain NCC
    # Windows without a clipped pixel score as without the mask, bit for bit; every path
    # gives the same bits.
    plain = match_template(glare, tpl, path=path)
    clean = (np.lib.stride_tricks.sliding_window_view(glare, tpl.shape) < 250).all(axis=(2, 3))
    assert clean.any() and (~clean).any()
    assert np.array_equal(got[clean], plain[clean])
    assert np.array_equal(got, match_template(glare, tpl, mask_level=250, path="scalar"))


@pytest.mark.parametrize("path", PATHS)
def test_locate_with_a_mask_finds_the_half_clipped_template(path):
    _, tpl, glare = glare_scene(1)
    roi = [[10, 10, 110, 80]]
    masked = locate(glare, tpl, roi, pool=1, subpixel=False, mask_level=250, path=path)
    assert masked.points[0].tolist() == [40 + 19.5, 30 + 14.5]
    assert masked.scores[0] == pytest.approx(1.0, abs=1e-6)
    plain = locate(glare, tpl, roi, pool=1, subpixel=False, path=path)
    assert plain.scores[0] < masked.scores[0]
    # An ROI without clipped pixels gives exactly the unmasked result.
    far = [[0, 50, 60, 90]]
    a = locate(glare, tpl, far, mask_level=250, candidates=3, path=path)
    b = locate(glare, tpl, far, candidates=3, path=path)
    for field in ("points", "scores", "second_scores", "candidate_points", "candidate_scores"):
        assert np.array_equal(getattr(a, field), getattr(b, field), equal_nan=True)


def test_a_window_with_nothing_left_scores_zero():
    img = np.full((20, 20), 255, np.uint8)
    img[:, 12:] = np.arange(8, dtype=np.uint8) * 30
    tpl = np.arange(24, dtype=np.uint8).reshape(4, 6) * 9
    got = match_template(img, tpl, mask_level=255)
    assert (got[:, :7] == 0).all()
    assert np.abs(got - masked_ncc_reference(img, tpl, 255)).max() < 1e-6
    res = locate(img, tpl, [[0, 0, 10, 20]], mask_level=255)
    assert res.status[0] == 3  # flat: nothing valid in any window


@pytest.mark.parametrize("bad", [0, 256, -1, True, 250.0, "250"])
def test_bad_mask_levels_are_rejected(bad):
    img = np.arange(100, dtype=np.uint8).reshape(10, 10)
    with pytest.raises(ValueError, match="mask_level"):
        match_template(img, img[2:5, 2:6], mask_level=bad)
    with pytest.raises(ValueError, match="mask_level"):
        locate(img, img[2:5, 2:6], [[0, 0, 10, 10]], mask_level=bad)


def test_a_mask_needs_uint8():
    img = np.arange(100, dtype=np.uint8).reshape(10, 10)
    with pytest.raises(ValueError, match="uint8"):
        match_template(img.astype(np.float32), img[2:5, 2:6], mask_level=200)
    with pytest.raises(ValueError, match="uint8"):
        locate(img, [img[2:5, 2:6], img[1:4, 1:4].astype(np.float32)], [[0, 0, 9, 9]], mask_level=9)


@st.composite
def masked_case(draw):
    H, W = draw(st.integers(2, 26)), draw(st.integers(2, 26))
    h, w = draw(st.integers(1, H)), draw(st.integers(1, W))
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    style = draw(st.sampled_from(["noise", "levels", "smooth"]))
    if style == "noise":
        img = rng.integers(0, 256, (H, W)).astype(np.uint8)
    elif style == "levels":
        img = (rng.integers(0, 4, (H, W)) * 85).astype(np.uint8)
    else:
        img = cv2.GaussianBlur(rng.integers(0, 256, (H, W), dtype=np.uint8), (3, 3), 0)
    # Saturated patches.
    for _ in range(draw(st.integers(0, 3))):
        y, x = rng.integers(0, H), rng.integers(0, W)
        img[y : y + rng.integers(1, 8), x : x + rng.integers(1, 8)] = 255
    w = 2 if h * w == 1 else w  # a 1 x 1 template is constant
    tpl = rng.integers(0, 256, (h, w)).astype(np.uint8)
    tpl.flat[0], tpl.flat[-1] = 10, 240  # never constant
    level = draw(st.sampled_from([255, 250, 200, 128, 1]))
    return img, tpl, level, draw(st.sampled_from(PATHS))


@PROFILE
@given(masked_case())
def test_masked_match_template_equals_the_reference(case):
    img, tpl, level, path = case
    got = match_template(img, tpl, mask_level=level, path=path)
    assert np.abs(got - masked_ncc_reference(img, tpl, level)).max() < 1e-6
    assert np.array_equal(got, match_template(img, tpl, mask_level=level, path="scalar"))
