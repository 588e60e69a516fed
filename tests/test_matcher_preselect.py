"""``locate(..., preselect=n)``: a half-resolution pass keeps the n best templates per ROI for
the full match. Checked against a NumPy reference of the coarse pass, on synthetic rotated
tips, across kernel paths, and for bad values."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from fgam.matcher import available_paths, locate, match_template

PATHS = available_paths()
FIELDS = (
    "points",
    "scores",
    "template_index",
    "second_scores",
    "status",
    "candidate_points",
    "candidate_scores",
    "candidate_templates",
)


def assert_same(a, b, what=""):
    for field in FIELDS:
        assert np.array_equal(getattr(a, field), getattr(b, field), equal_nan=True), (what, field)


def tip(angle_deg: float, size: int = 33) -> np.ndarray:
    """A bright textured wedge on a dark ramp, its point at the centre of a size x size uint8
    patch, pointing at `angle_deg` (counter-clockwise from +x)."""
    c = (size - 1) / 2
    y, x = np.mgrid[0:size, 0:size] - c
    a = np.deg2rad(angle_deg)
    along = -(x * np.cos(a) - y * np.sin(a))  # distance behind the point
    across = x * np.sin(a) + y * np.cos(a)
    inside = (along > 0) & (np.abs(across) < 0.45 * along)
    stripes = 20 * np.sin(along / 2.0)
    img = 40 + 0.8 * (x + y) + inside * (150 + stripes)
    return np.clip(img, 0, 255).astype(np.uint8)


ANGLES = [45 * k for k in range(8)]
TEMPLATES = [tip(a) for a in ANGLES]


def tip_scene(seed: int, angle: float, at: tuple[int, int]) -> np.ndarray:
    """A 120 x 140 noisy scene with one tip (pointing at `angle`) centred at `at` = (x, y)."""
    rng = np.random.default_rng(seed)
    img = cv2.GaussianBlur(rng.integers(20, 90, (120, 140), dtype=np.uint8), (5, 5), 0)
    patch = tip(angle, 45).astype(np.int16)
    x, y = at
    img[y - 22 : y + 23, x - 22 : x + 23] = np.clip(
        patch + rng.normal(0, 6, patch.shape), 0, 255
    ).astype(np.uint8)
    return img


def half(a: np.ndarray, mask_level: int | None = None) -> np.ndarray:
    """The 2 x 2 box average the coarse pass uses (uint8 rounded half up; with `mask_level`,
    of the four pixels below it only, and 255 where all four are at or above it)."""
    h, w = a.shape[0] // 2, a.shape[1] // 2
    q = [a[i : 2 * h : 2, j : 2 * w : 2] for i in (0, 1) for j in (0, 1)]
    if a.dtype == np.float32:
        s = q[0].astype(np.float64) + q[1] + q[2] + q[3]
        return (0.25 * s).astype(np.float32)
    level = 256 if mask_level is None else mask_level
    valid = sum((p < level).astype(np.int32) for p in q)
    s = sum(np.where(p < level, p.astype(np.int32), 0) for p in q)
    out = np.full(s.shape, 255, dtype=np.uint8)
    ok = valid > 0
    out[ok] = (2 * s[ok] + valid[ok]) // (2 * valid[ok])
    return out


def kept_reference(img, templates, roi, n, pool=2, mask_level=None):
    """Indices (ascending) of the templates the coarse pass keeps for one ROI."""
    x0, y0, x1, y1 = roi
    region = img[max(y0, 0) : y1, max(x0, 0) : x1]
    fits = [
        i
        for i, t in enumerate(templates)
        if region.shape[0] >= t.shape[0] + pool - 1 and region.shape[1] >= t.shape[1] + pool - 1
    ]
    if len(fits) <= n:
        return fits
    coarse = half(region, mask_level)
    scores = []
    for i in fits:
        ct = half(templates[i])
        if min(ct.shape) == 0 or ct.min() == ct.max():
            scores.append(-np.inf)
        else:
            scores.append(match_template(coarse, ct, mask_level=mask_level).max())
    order = sorted(range(len(fits)), key=lambda k: -scores[k])  # stable: ties by index
    return sorted(fits[k] for k in order[:n])


@pytest.mark.parametrize("path", PATHS)
def test_preselect_of_every_template_is_the_default_bit_for_bit(path):
    img = tip_scene(0, 90, (70, 60))
    rois = [[30, 20, 110, 100], [-10, -10, 60, 50], [0, 0, 140, 120]]
    for kw in [{}, {"candidates": 4}, {"mask_level": 200, "candidates": 3}, {"pool": 1}]:
        base = locate(img, TEMPLATES, rois, path=path, **kw)
        for n in (len(TEMPLATES), len(TEMPLATES) + 1, 10**12):
            assert_same(locate(img, TEMPLATES, rois, preselect=n, path=path, **kw), base, kw)
        assert_same(locate(img, TEMPLATES, rois, preselect=0, path=path, **kw), base, kw)


def test_preselect_one_picks_the_orientation_of_rotated_tips():
    right = 0
    for k, angle in enumerate(ANGLES):
        for seed, jitter in enumerate((-8, 0, 8)):
            img = tip_scene(seed + 10 * k, angle + jitter, (60 + 7 * seed, 55 + 3 * k))
            rois = [[20, 15, 120, 110]]
            one = locate(img, TEMPLATES, rois, preselect=1)
            full = locate(img, TEMPLATES, rois)
            right += int(one.template_index[0] == k)
            # The same winner, hence the same point and score (the rival score may differ:
            # it comes from the kept templates only).
            two = locate(img, TEMPLATES, rois, preselect=2)
            for res in (full, two):
                assert res.template_index[0] == one.template_index[0]
                assert np.array_equal(res.points, one.points)
                assert np.array_equal(res.scores, one.scores)
    assert right == 3 * len(ANGLES)


@pytest.mark.parametrize(
    ("dtype", "mask_level"), [(np.uint8, None), (np.uint8, 120), (np.float32, None)]
)
@pytest.mark.parametrize("n", [1, 2, 5])
def test_preselect_equals_the_full_match_of_the_kept_templates(dtype, mask_level, n):
    img = tip_scene(3, 135, (75, 64))
    img[60:70, 40:52] = 255  # glare: clipped pixels in the coarse pass too
    # Templates of two shapes (rows cropped from the 33 x 33 tips), one odd-sided.
    templates = [t[3:30] if i % 2 else t[:, 2:] for i, t in enumerate(TEMPLATES)]
    img, templates = img.astype(dtype), [t.astype(dtype) for t in templates]
    rois = [[30, 20, 117, 105], [41, 33, 120, 96], [5, 50, 75, 120]]
    for roi in rois:
        got = locate(img, templates, [roi], candidates=4, preselect=n, mask_level=mask_level)
        kept = kept_reference(img, templates, roi, n, mask_level=mask_level)
        assert len(kept) == n
        sub = locate(img, [templates[i] for i in kept], [roi], candidates=4, mask_level=mask_level)
        remap = np.array(kept + [-1])  # index -1 (padding) stays -1
        for field in FIELDS:
            want = getattr(sub, field)
            if field in ("template_index", "candidate_templates"):
                want = remap[want]
            assert np.array_equal(getattr(got, field), want, equal_nan=True), (roi, field)
        assert set(got.candidate_templates[0][got.candidate_templates[0] >= 0]) <= set(kept)


def test_preselect_ranks_templates_it_cannot_score_last():
    img = tip_scene(5, 0, (70, 60))
    line = np.tile(np.arange(0, 200, 10, dtype=np.uint8), (1, 1))  # 1 x 20: no coarse pixel
    checker = (np.indices((12, 12)).sum(axis=0) % 2 * 200).astype(np.uint8)  # flat at half
    templates = [line, checker, TEMPLATES[0], TEMPLATES[4]]
    res = locate(img, templates, [[20, 10, 130, 110]], preselect=1, candidates=4)
    assert res.template_index[0] == 2
    assert set(res.candidate_templates[0][res.candidate_templates[0] >= 0]) == {2}


def test_preselect_is_the_same_on_every_path():
    img = tip_scene(7, 225, (66, 58))
    img[50:58, 60:75] = 255
    rois = [[20, 15, 120, 110], [30, 30, 100, 90], [-20, 60, 60, 140]]
    for kw in [{"preselect": 1}, {"preselect": 2, "candidates": 5, "mask_level": 250}]:
        results = {p: locate(img, TEMPLATES, rois, path=p, **kw) for p in PATHS}
        for p, res in results.items():
            assert_same(res, results["scalar"], (p, kw))


@pytest.mark.parametrize("bad", [-1, True, False, np.bool_(True), 1.0, 1.5, "1", None])
def test_bad_preselect_values_are_rejected(bad):
    img = tip_scene(0, 0, (70, 60))
    with pytest.raises(ValueError, match="preselect"):
        locate(img, TEMPLATES, [[0, 0, 100, 100]], preselect=bad)


def test_preselect_takes_numpy_integers():
    img = tip_scene(0, 0, (70, 60))
    a = locate(img, TEMPLATES, [[0, 0, 100, 100]], preselect=np.int64(2))
    assert_same(a, locate(img, TEMPLATES, [[0, 0, 100, 100]], preselect=2))
