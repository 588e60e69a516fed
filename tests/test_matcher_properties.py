"""Property-based tests of fgam.matcher (hypothesis) over shapes, dtypes, strides and ROIs.

Each property runs 1,000 examples when the environment sets ``CI=true`` and 100 otherwise.
"""

from __future__ import annotations

import os

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from test_matcher_reference import locate_reference, ncc_reference

from fgam.matcher import STATUS_OK, available_paths, locate, match_template

EXAMPLES = 1000 if os.environ.get("CI", "").lower() in ("1", "true", "yes") else 100
PROFILE = settings(
    max_examples=EXAMPLES, deadline=None, suppress_health_check=[HealthCheck.too_slow]
)
PATHS = available_paths()


@st.composite
def image_and_template(draw):
    """A small image (any dtype the matcher takes, any strides) and a non-constant template."""
    dtype = draw(st.sampled_from([np.uint8, np.float32]))
    H, W = draw(st.integers(1, 24)), draw(st.integers(2, 24))
    h, w = draw(st.integers(1, H)), draw(st.integers(2 if H == 1 else 1, W))
    h = max(h, 2) if w == 1 else h  # a 1 x 1 template is always constant
    seed = draw(st.integers(0, 2**32 - 1))
    rng = np.random.default_rng(seed)
    style = draw(st.sampled_from(["noise", "levels", "offset", "smooth"]))
    if style == "noise":
        img = rng.integers(0, 256, (H, W)).astype(np.float64)
    elif style == "levels":  # few grey levels: many flat windows and ties
        img = rng.integers(0, 3, (H, W)).astype(np.float64) * 90
    elif style == "offset" and dtype == np.float32:  # large offset, little contrast
        img = 1e4 + rng.standard_normal((H, W))
    else:
        y, x = np.mgrid[0:H, 0:W]
        img = 128 + 100 * np.sin(x / 2.5 + seed % 7) * np.cos(y / 3.5)
    img = np.round(img) if dtype == np.uint8 else img
    tpl = img[:h, :w].copy() if draw(st.booleans()) else rng.integers(0, 256, (h, w))
    tpl = np.asarray(tpl, dtype=np.float64)
    if tpl.std() <= 1e-5 * abs(tpl.mean()):  # (near) constant: rejected by design
        tpl.flat[0] += 1.0 if tpl.flat[0] < 200 else -1.0
    image = img.astype(dtype)
    # Strided views of the same values.
    layout = draw(st.sampled_from(["c", "f", "reversed", "step"]))
    if layout == "f":
        image = np.asfortranarray(image)
    elif layout == "reversed":
        image = image[::-1, ::-1].copy()[::-1, ::-1]
    elif layout == "step":
        image = np.repeat(np.repeat(image, 2, axis=0), 3, axis=1)[::2, ::3]
    return image, tpl.astype(dtype), draw(st.sampled_from(PATHS))


@PROFILE
@given(image_and_template())
def test_match_template_equals_reference(case):
    image, tpl, path = case
    got = match_template(image, tpl, path=path)
    assert got.shape == (image.shape[0] - tpl.shape[0] + 1, image.shape[1] - tpl.shape[1] + 1)
    assert got.dtype == np.float32 and np.isfinite(got).all()
    assert np.abs(got - ncc_reference(image, tpl)).max() < 1e-4


@st.composite
def rois_for(draw, shape):
    H, W = shape
    n = draw(st.integers(0, 5))
    rois = []
    for _ in range(n):
        x0, y0 = draw(st.integers(-10, W + 5)), draw(st.integers(-10, H + 5))
        rois.append([x0, y0, x0 + draw(st.integers(1, W + 12)), y0 + draw(st.integers(1, H + 12))])
    return np.array(rois, dtype=np.int64).reshape(n, 4)


@PROFILE
@given(image_and_template(), st.data(), st.sampled_from([1, 2, 3]))
def test_locate_equals_reference(case, data, pool):
    image, tpl, path = case
    rois = data.draw(rois_for(image.shape))
    res = locate(image, tpl, rois, pool=pool, subpixel=False, path=path)
    sub = locate(image, tpl, rois, pool=pool, subpixel=True, path=path)
    h, w = tpl.shape
    for k, roi in enumerate(rois):
        ref = locate_reference(image, tpl, roi, pool)
        if ref is None:
            assert res.status[k] != STATUS_OK and np.isnan(res.points[k]).all()
            assert res.scores[k] == -np.inf and res.template_index[k] == -1
            continue
        x, y, score, pooled = ref
        if res.status[k] != STATUS_OK:  # only a flat ROI may give no point
            assert np.all(pooled == 0)
            continue
        assert res.scores[k] == np.float64(res.scores[k])
        assert abs(res.scores[k] - score) < 1e-4
        # The point is the reference's unless another pooled value ties within tolerance.
        if np.sum(pooled >= score - 2e-4) == 1:
            assert res.points[k].tolist() == [x, y]
        # Sub-pixel moves the point by at most one pixel and keeps it inside the ROI.
        assert np.abs(sub.points[k] - res.points[k]).max() <= 1.0
        x0, y0 = max(roi[0], 0), max(roi[1], 0)
        x1, y1 = min(roi[2], image.shape[1]), min(roi[3], image.shape[0])
        assert x0 + (w - 1) / 2 <= sub.points[k][0] <= x1 - 1 - (w - 1) / 2
        assert y0 + (h - 1) / 2 <= sub.points[k][1] <= y1 - 1 - (h - 1) / 2
        assert res.second_scores[k] <= res.scores[k]
