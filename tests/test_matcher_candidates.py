"""Multi-candidate peaks of fgam.matcher.locate against numpy references (float64 scores on
planted scenes; the kernel's own float32 maps with hypothesis, where ties must break alike)."""

from __future__ import annotations

import os

import cv2
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from test_matcher_reference import candidates_reference, ncc_reference, pool_reference

from fgam.matcher import (
    MAX_CANDIDATES,
    STATUS_OK,
    available_paths,
    locate,
    match_template,
)

PATHS = available_paths()
EXAMPLES = 500 if os.environ.get("CI", "").lower() in ("1", "true", "yes") else 100
PROFILE = settings(
    max_examples=EXAMPLES, deadline=None, suppress_health_check=[HealthCheck.too_slow]
)


def planted_scene(rng: np.random.Generator) -> tuple[np.ndarray, list[np.ndarray]]:
    """A textured 90 x 150 image with three noisy copies of a 16 x 12 patch, and two
    templates: the patch and a 12 x 16 cut elsewhere."""
    img = cv2.GaussianBlur(rng.integers(0, 256, (90, 150), dtype=np.uint8), (5, 5), 0)
    patch = img[5:21, 5:17].copy()
    for k, (y, x) in enumerate([(30, 40), (60, 100), (20, 120)]):
        noise = rng.integers(-8 * k, 8 * k + 1, patch.shape)
        img[y : y + 16, x : x + 12] = np.clip(patch.astype(int) + noise, 0, 255)
    return img, [patch, img[70:82, 10:26].copy()]


@pytest.mark.parametrize("path", PATHS)
@pytest.mark.parametrize("dtype", [np.uint8, np.float32])
@pytest.mark.parametrize("pool", [1, 2])
def test_candidates_equal_the_float64_reference(path, dtype, pool):
    rng = np.random.default_rng(5)
    img, templates = planted_scene(rng)
    img = img.astype(dtype)
    templates = [t.astype(dtype) for t in templates]
    rois = [[0, 0, 150, 90], [30, 10, 150, 90]]
    m = 6
    res = locate(img, templates, rois, pool=pool, subpixel=False, candidates=m, path=path)
    for k, (x0, y0, x1, y1) in enumerate(rois):
        maps = [pool_reference(ncc_reference(img[y0:y1, x0:x1], t), pool) for t in templates]
        shapes = [t.shape for t in templates]
        first = int(np.argmax([mp.max() for mp in maps]))
        excl = min(shapes[first]) / 2
        ref = candidates_reference(maps, shapes, excl, m, pool)
        assert len(ref) == m
        half = (pool - 1) / 2
        for c, (score, t, i, j) in enumerate(ref):
            h, w = shapes[t]
            assert res.candidate_templates[k, c] == t
            assert res.candidate_scores[k, c] == pytest.approx(score, abs=1e-5)
            assert res.candidate_points[k, c].tolist() == [
                x0 + j + half + (w - 1) / 2,
                y0 + i + half + (h - 1) / 2,
            ]
    # The five best of the full ROI: the patch, its three copies and the second template,
    # each at its top-left corner (without pooling, which may shift a peak by a pixel).
    if pool != 1:
        return
    half = 0.0
    corners = {
        (
            int(t),
            x - half - (templates[t].shape[1] - 1) / 2,
            y - half - (templates[t].shape[0] - 1) / 2,
        )
        for t, (x, y) in zip(
            res.candidate_templates[0, :5], res.candidate_points[0, :5], strict=True
        )
    }
    assert corners == {(0, 5, 5), (0, 40, 30), (0, 100, 60), (0, 120, 20), (1, 10, 70)}


@pytest.mark.parametrize("path", PATHS)
def test_candidate_zero_is_the_peak_and_one_the_rival(path):
    rng = np.random.default_rng(6)
    img, templates = planted_scene(rng)
    rois = [[0, 0, 150, 90], [-20, -20, 60, 60], [500, 0, 600, 50], [0, 0, 10, 10], [90, 0, 150]]
    rois[-1].append(45)
    for m in (1, 2, 5, MAX_CANDIDATES):
        res = locate(img, templates, rois, candidates=m, path=path)
        assert res.candidate_points.shape == (5, m, 2) and res.candidate_points.dtype == np.float64
        assert res.candidate_scores.shape == (5, m) and res.candidate_scores.dtype == np.float64
        assert res.candidate_templates.shape == (5, m)
        assert res.candidate_templates.dtype == np.int64
        np.testing.assert_array_equal(res.candidate_points[:, 0], res.points)
        np.testing.assert_array_equal(res.candidate_scores[:, 0], res.scores)
        np.testing.assert_array_equal(res.candidate_templates[:, 0], res.template_index)
        if m >= 2:
            np.testing.assert_array_equal(res.candidate_scores[:, 1], res.second_scores)
        # Scores never increase; padding goes together.
        s = res.candidate_scores
        assert (s[:, 1:] <= s[:, :-1]).all()
        pad = s == -np.inf
        assert (np.isnan(res.candidate_points[pad]).all()) and (
            res.candidate_templates[pad] == -1
        ).all()
        assert np.isfinite(res.candidate_points[~pad]).all()
        assert pad[2:4].all()  # outside, too small
    # The same call with one candidate gives the same main result.
    one = locate(img, templates, rois, path=path)
    np.testing.assert_array_equal(one.points, res.points)
    np.testing.assert_array_equal(one.second_scores, res.second_scores)


def test_candidates_keep_their_distance():
    rng = np.random.default_rng(7)
    img, templates = planted_scene(rng)
    for excl in (0.0, 3.0, 9.5, 40.0):
        res = locate(img, templates, [[0, 0, 150, 90]], exclusion=excl, candidates=8)
        kept = np.isfinite(res.candidate_scores[0])
        # Integer centres (no sub-pixel) are the ones the rule spaces out.
        pts = locate(
            img, templates, [[0, 0, 150, 90]], exclusion=excl, candidates=8, subpixel=False
        ).candidate_points[0][kept]
        d = np.hypot(*(pts[:, None, :] - pts[None, :, :]).transpose(2, 0, 1))
        assert (d[np.triu_indices(len(pts), 1)] > excl).all()
        assert kept.sum() == 8 or excl == 40.0
    # A radius larger than the ROI leaves the main peak alone.
    res = locate(img, templates, [[0, 0, 150, 90]], exclusion=500.0, candidates=3)
    assert np.isfinite(res.candidate_scores[0]).tolist() == [True, False, False]


@pytest.mark.parametrize("bad", [0, -1, MAX_CANDIDATES + 1, True, 2.0, "2", None])
def test_bad_candidates_are_rejected(bad):
    img = np.arange(100, dtype=np.uint8).reshape(10, 10)
    with pytest.raises(ValueError, match="candidates"):
        locate(img, img[2:5, 2:6], [[0, 0, 10, 10]], candidates=bad)


def test_numpy_integer_candidates_are_accepted():
    img = np.arange(100, dtype=np.uint8).reshape(10, 10) ** 2 % 251
    res = locate(img, img[2:5, 2:6], [[0, 0, 10, 10]], candidates=np.int32(3))
    assert res.candidate_scores.shape == (1, 3)


# --- exact property test against a reference built from the kernel's own NCC maps ---------


def pool_float32(ncc: np.ndarray, pool: int) -> np.ndarray:
    """The kernel's pooling, operation for operation in float32."""
    if pool == 1:
        return ncc
    hp, wp = ncc.shape[0] - pool + 1, ncc.shape[1] - pool + 1
    if pool == 2:
        return ((ncc[:-1, :-1] + ncc[:-1, 1:]) + (ncc[1:, :-1] + ncc[1:, 1:])) * np.float32(0.25)
    s = np.zeros((hp, wp), np.float32)
    for a in range(pool):
        for b in range(pool):
            s = s + ncc[a : a + hp, b : b + wp]
    return s * (np.float32(1.0) / np.float32(pool * pool))


def quadratic_offset(p: np.ndarray, i: int, j: int) -> tuple[float, float]:
    """Sub-pixel offset (dx, dy) of a 3x3 quadratic least-squares fit, or (0, 0)."""
    if not (1 <= i < p.shape[0] - 1 and 1 <= j < p.shape[1] - 1):
        return 0.0, 0.0
    f = p[i - 1 : i + 2, j - 1 : j + 2].astype(np.float64)
    a, b = np.mgrid[-1:2, -1:2]
    s = f.sum()
    gx, gy = (b * f).sum() / 6, (a * f).sum() / 6
    cxx, cyy = ((b * b * f).sum() - 2 * s / 3) / 2, ((a * a * f).sum() - 2 * s / 3) / 2
    cxy = (a * b * f).sum() / 4
    det = 4 * cxx * cyy - cxy * cxy
    if not (cxx < 0 and det > 0):
        return 0.0, 0.0
    ox, oy = (-2 * cyy * gx + cxy * gy) / det, (-2 * cxx * gy + cxy * gx) / det
    return (ox, oy) if abs(ox) <= 1 and abs(oy) <= 1 else (0.0, 0.0)


@st.composite
def candidate_case(draw):
    dtype = draw(st.sampled_from([np.uint8, np.float32]))
    H, W = draw(st.integers(4, 28)), draw(st.integers(4, 28))
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    style = draw(st.sampled_from(["noise", "levels", "smooth"]))
    if style == "noise":
        img = rng.integers(0, 256, (H, W))
    elif style == "levels":  # few grey levels: plateaus and exact ties
        img = rng.integers(0, 3, (H, W)) * 90
    else:
        img = cv2.GaussianBlur(rng.integers(0, 256, (H, W), dtype=np.uint8), (5, 5), 0)
    img = img.astype(dtype)
    templates = []
    for _ in range(draw(st.integers(1, 3))):
        h, w = draw(st.integers(1, min(H, 6))), draw(st.integers(2, min(W, 6)))
        t = rng.integers(0, 256, (h, w)).astype(dtype)
        t.flat[0], t.flat[-1] = 0, 255  # never constant
        templates.append(t)
    x0, y0 = draw(st.integers(-3, W - 1)), draw(st.integers(-3, H - 1))
    roi = [x0, y0, x0 + draw(st.integers(1, W + 3)), y0 + draw(st.integers(1, H + 3))]
    excl = draw(st.one_of(st.none(), st.floats(0.0, 6.0)))
    return img, templates, roi, excl, draw(st.sampled_from(PATHS))


@PROFILE
@given(candidate_case(), st.sampled_from([1, 2, 3]), st.integers(1, 6))
def test_candidates_equal_the_reference_on_the_kernel_maps(case, pool, m):
    img, templates, roi, excl, path = case
    res = locate(img, templates, [roi], pool=pool, exclusion=excl, candidates=m, path=path)
    x0, y0 = max(roi[0], 0), max(roi[1], 0)
    x1, y1 = min(roi[2], img.shape[1]), min(roi[3], img.shape[0])
    if res.status[0] != STATUS_OK:
        assert (res.candidate_scores == -np.inf).all()
        assert (res.candidate_templates == -1).all() and np.isnan(res.candidate_points).all()
        return
    crop = img[y0:y1, x0:x1]
    maps = []
    for t in templates:
        fits = crop.shape[0] >= t.shape[0] + pool - 1 and crop.shape[1] >= t.shape[1] + pool - 1
        maps.append(pool_float32(match_template(crop, t, path=path), pool) if fits else None)
    shapes = [t.shape for t in templates]
    best = [-np.inf if mp is None else mp.max() for mp in maps]
    first = int(np.argmax(best))
    radius = min(shapes[first]) / 2 if excl is None else excl
    ref = candidates_reference(maps, shapes, radius, m, pool)
    n = len(ref)
    assert (res.candidate_scores[0, n:] == -np.inf).all()
    assert (res.candidate_templates[0, n:] == -1).all()
    half = (pool - 1) / 2
    for c, (score, t, i, j) in enumerate(ref):
        assert res.candidate_scores[0, c] == score
        assert res.candidate_templates[0, c] == t
        h, w = shapes[t]
        dx, dy = quadratic_offset(maps[t], i, j)
        want = [x0 + j + half + (w - 1) / 2 + dx, y0 + i + half + (h - 1) / 2 + dy]
        np.testing.assert_allclose(res.candidate_points[0, c], want, rtol=0, atol=1e-9)
    np.testing.assert_array_equal(res.candidate_points[0, 0], res.points[0])
    if m >= 2:
        assert res.candidate_scores[0, 1] == res.second_scores[0]
