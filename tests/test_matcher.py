"""fgam.matcher against OpenCV, scikit-image and the float64 reference, on every kernel path."""

from __future__ import annotations

import threading

import cv2
import numpy as np
import pytest
from skimage.feature import match_template as sk_match_template
from test_matcher_reference import (
    local_maxima,
    locate_reference,
    ncc_reference,
    pool_reference,
)

from fgam.errors import InvalidImage
from fgam.matcher import (
    MAX_POOL,
    MAX_ROI_PIXELS,
    STATUS_OK,
    STATUS_REASONS,
    STATUS_ROI_FLAT,
    STATUS_ROI_OUTSIDE,
    STATUS_ROI_TOO_SMALL,
    LocateResult,
    available_paths,
    kernel_path,
    locate,
    match_template,
)

PATHS = available_paths()


def blurred(rng: np.random.Generator, shape: tuple[int, int], k: int = 5) -> np.ndarray:
    return cv2.GaussianBlur(rng.integers(0, 256, shape, dtype=np.uint8), (k, k), 0)


def structured(shape: tuple[int, int]) -> np.ndarray:
    y, x = np.mgrid[0 : shape[0], 0 : shape[1]]
    img = 100 + 60 * np.sin(x / 3.0) * np.cos(y / 5.0) + ((x // 7 + y // 9) % 2) * 40
    return img.astype(np.uint8)


def test_paths_are_reported():
    assert "scalar" in PATHS
    assert kernel_path() in PATHS
    assert kernel_path() == [p for p in PATHS if p != "avx512bw"][-1]
    with pytest.raises(ValueError, match="not available"):
        match_template(np.eye(5, dtype=np.uint8), np.eye(2, dtype=np.uint8), path="sse9")


@pytest.mark.parametrize("path", PATHS)
@pytest.mark.parametrize("kind", ["random", "structured", "sharp"])
@pytest.mark.parametrize("dtype", [np.uint8, np.float32])
def test_parity_with_opencv_skimage_and_reference(path, kind, dtype):
    rng = np.random.default_rng(1)
    if kind == "random":
        img = blurred(rng, (90, 110))
    elif kind == "structured":
        img = structured((90, 110))
    else:
        img = rng.integers(0, 256, (90, 110), dtype=np.uint8)
    tpl = img[30:70, 41:71].copy()
    tpl[::3, ::5] = rng.integers(0, 256, tpl[::3, ::5].shape)
    img, tpl = img.astype(dtype), tpl.astype(dtype)
    got = match_template(img, tpl, path=path)
    assert got.dtype == np.float32 and got.shape == (51, 81)
    assert np.isfinite(got).all()
    assert np.abs(got - ncc_reference(img, tpl)).max() < 1e-4
    assert np.abs(got - cv2.matchTemplate(img, tpl, cv2.TM_CCOEFF_NORMED)).max() < 1e-3
    sk = sk_match_template(img.astype(np.float64), tpl.astype(np.float64))
    assert np.abs(got - sk).max() < 1e-3


@pytest.mark.parametrize("path", PATHS)
def test_uint8_path_is_exact(path):
    rng = np.random.default_rng(2)
    img = blurred(rng, (70, 80), k=9)
    tpl = blurred(rng, (40, 30), k=3)
    assert np.abs(match_template(img, tpl, path=path) - ncc_reference(img, tpl)).max() < 1e-6


@pytest.mark.parametrize("path", PATHS)
def test_large_offset_low_contrast_float(path):
    rng = np.random.default_rng(3)
    img = (1e4 + rng.standard_normal((60, 70))).astype(np.float32)
    tpl = img[10:40, 20:45].copy()
    got = match_template(img, tpl, path=path)
    ref = ncc_reference(img, tpl)
    assert np.abs(got - ref).max() < 1e-4
    assert got[10, 20] == pytest.approx(1.0, abs=1e-6)
    # OpenCV correlates in float32 before subtracting the means and is far off here.
    assert np.abs(cv2.matchTemplate(img, tpl, cv2.TM_CCOEFF_NORMED) - ref).max() > 1e-2


@pytest.mark.parametrize("path", PATHS)
@pytest.mark.parametrize("dtype", [np.uint8, np.float32])
def test_flat_windows_score_zero(path, dtype):
    img = np.full((30, 40), 200, dtype)
    img[:, 25:] = (np.arange(15) * 3).astype(dtype)[None, :]
    img[::2, 25:] += 1
    tpl = structured((6, 5)).astype(dtype)
    got = match_template(img, tpl, path=path)
    assert (got[:, :21] == 0).all()
    ref = cv2.matchTemplate(img, tpl, cv2.TM_CCOEFF_NORMED)
    assert np.abs(got - ref).max() < 1e-3
    assert np.abs(got - ncc_reference(img, tpl)).max() < 1e-4


@pytest.mark.parametrize("dtype", [np.uint8, np.float32])
def test_constant_template_is_rejected(dtype):
    img = structured((20, 20)).astype(dtype)
    with pytest.raises(ValueError, match="constant"):
        match_template(img, np.full((4, 4), 9, dtype))
    with pytest.raises(ValueError, match="constant"):
        locate(img, [structured((4, 4)), np.full((3, 3), 1, dtype)], [[0, 0, 20, 20]])


@pytest.mark.parametrize("path", PATHS)
def test_template_cut_from_image_scores_one_at_its_place(path):
    rng = np.random.default_rng(4)
    img = blurred(rng, (120, 140))
    for x0, y0 in [(0, 0), (17, 33), (110, 80)]:
        tpl = img[y0 : y0 + 40, x0 : x0 + 30].copy()
        ncc = match_template(img, tpl, path=path)
        assert ncc[y0, x0] == pytest.approx(1.0, abs=1e-6)
        assert np.unravel_index(np.argmax(ncc), ncc.shape) == (y0, x0)
        res = locate(img, tpl, [[0, 0, 140, 120]], subpixel=False, path=path)
        cx, cy = x0 + 14.5, y0 + 19.5
        # 2x2 pooling puts the integer peak half a pixel from the true place.
        assert np.abs(res.points[0] - (cx, cy)).max() <= 0.5
        res = locate(img, tpl, [[0, 0, 140, 120]], pool=1, path=path)
        assert np.allclose(res.points[0], (cx, cy), atol=0.05)
        assert res.scores[0] == pytest.approx(1.0, abs=1e-6)


def test_template_as_large_as_image():
    img = structured((12, 9))
    assert match_template(img, img).shape == (1, 1)
    assert match_template(img, img)[0, 0] == pytest.approx(1.0, abs=1e-6)
    res = locate(img, img, [[0, 0, 9, 12]], pool=1)
    assert res.status[0] == STATUS_OK and np.allclose(res.points[0], (4.0, 5.5))
    assert locate(img, img, [[0, 0, 9, 12]]).status[0] == STATUS_ROI_TOO_SMALL


@pytest.mark.parametrize("path", PATHS)
def test_any_strides_give_the_same_result(path):
    rng = np.random.default_rng(5)
    base = blurred(rng, (80, 90))
    tpl = base[20:35, 30:42].copy()
    cases = [
        np.asfortranarray(base),
        base[::-1, ::-1].copy()[::-1, ::-1],
        np.repeat(np.repeat(base, 2, axis=0), 2, axis=1)[::2, ::2],
        base.T.copy().T,
    ]
    want = match_template(base, tpl, path=path)
    rois = [[5, 5, 60, 70], [30, 10, 90, 80]]
    want_loc = locate(base, tpl, rois, path=path)
    for view in cases:
        assert not view.flags.c_contiguous or view is cases[1]
        np.testing.assert_array_equal(match_template(view, tpl, path=path), want)
        np.testing.assert_array_equal(locate(view, tpl, rois, path=path).points, want_loc.points)
    np.testing.assert_array_equal(match_template(base, np.asfortranarray(tpl), path=path), want)
    fimg = base.astype(np.float32)
    np.testing.assert_array_equal(
        match_template(fimg[:, ::-1], tpl[:, ::-1].astype(np.float32), path=path),
        match_template(np.ascontiguousarray(fimg[:, ::-1]), tpl[:, ::-1].astype(np.float32)),
    )


@pytest.mark.parametrize(
    ("array", "message"),
    [
        (np.zeros((10, 10), np.float64), "float64"),
        (np.zeros((10, 10), np.int32), "int32"),
        (np.zeros((10, 10), np.complex64), "complex64"),
        (np.zeros((10, 10, 3), np.uint8), "2-D"),
        (np.zeros((0, 10), np.uint8), "empty"),
        (np.array([[1.0, np.nan], [2.0, 3.0]] * 5, np.float32), "NaN"),
        (np.array([[1.0, np.inf], [2.0, 3.0]] * 5, np.float32), "NaN or inf"),
    ],
)
def test_bad_images_are_rejected(array, message):
    tpl = structured((2, 2))
    with pytest.raises(InvalidImage, match=message):
        match_template(array, tpl)
    with pytest.raises(ValueError, match=message):
        locate(array, tpl, [[0, 0, 5, 5]])
    if array.ndim == 2 and array.size and array.shape[0] >= 2:
        with pytest.raises(ValueError, match=message):
            match_template(structured((20, 20)), array[:2, :2])


def test_lossless_dtypes_are_converted():
    img = structured((30, 30))
    tpl = img[5:15, 6:14]
    want = match_template(img.astype(np.float32), tpl.astype(np.float32))
    for dt in [np.int16, np.uint16, np.float16]:
        got = match_template(img.astype(dt), tpl.astype(dt))
        assert np.abs(got - want).max() < 1e-6
    big_endian = img.astype(">f4")
    np.testing.assert_array_equal(match_template(big_endian, tpl.astype(np.float32)), want)
    mask = img > 120
    assert (
        np.abs(match_template(mask, mask[3:9, 3:9]) - ncc_reference(mask, mask[3:9, 3:9])).max()
        < 1e-6
    )


def test_template_larger_than_image_is_rejected():
    with pytest.raises(ValueError, match="larger than the image"):
        match_template(structured((10, 10)), structured((11, 4)))
    with pytest.raises(ValueError, match="larger than the image"):
        locate(structured((10, 10)), [structured((4, 4)), structured((4, 11))], [[0, 0, 5, 5]])


@pytest.mark.parametrize(
    ("rois", "message"),
    [
        (np.zeros((3,)), r"shape \(n, 4\)"),
        (np.zeros((2, 5)), r"shape \(n, 4\)"),
        ([[0, 0, 10, 10], [5, 5, 5, 9]], "ROI 1 .* malformed"),
        ([[10, 0, 3, 9]], "malformed"),
        ([[0.0, np.nan, 4.0, 4.0]], "NaN"),
        ([["a", "b", "c", "d"]], "numbers"),
    ],
)
def test_malformed_rois_are_rejected(rois, message):
    with pytest.raises(ValueError, match=message):
        locate(structured((20, 20)), structured((4, 4)), rois)


def test_bad_parameters_are_rejected():
    img, tpl, rois = structured((20, 20)), structured((4, 4)), [[0, 0, 20, 20]]
    for pool in [0, -1, 2.0, True]:
        with pytest.raises(ValueError, match="pool"):
            locate(img, tpl, rois, pool=pool)
    for excl in [-1.0, np.nan]:
        with pytest.raises(ValueError, match="exclusion"):
            locate(img, tpl, rois, exclusion=excl)
    with pytest.raises(ValueError, match="no template"):
        locate(img, [], rois)


def test_pool_is_bounded():
    img, tpl, rois = structured((20, 30)), structured((4, 4)), [[0, 0, 30, 20]]
    for pool in [MAX_POOL + 1, 2**31, 2**40, np.int64(2**62)]:
        with pytest.raises(ValueError, match=rf"pool must be an integer in \[1, {MAX_POOL}\]"):
            locate(img, tpl, rois, pool=pool)
    assert locate(img, tpl, rois, pool=MAX_POOL).status.tolist() == [STATUS_OK]
    assert locate(img, tpl, [[0, 0, 18, 18]], pool=MAX_POOL).status.tolist() == [
        STATUS_ROI_TOO_SMALL
    ]


@pytest.mark.parametrize("bad", ["no", "", 1, 0, None, 1.0, np.array([True])])
def test_subpixel_must_be_a_bool(bad):
    img, tpl = structured((20, 20)), structured((4, 4))
    with pytest.raises(ValueError, match="subpixel must be a bool"):
        locate(img, tpl, [[0, 0, 20, 20]], subpixel=bad)


def test_numpy_bools_choose_subpixel():
    img, tpl = structured((40, 40)), structured((40, 40))[5:14, 7:19]
    rois = [[0, 0, 40, 40]]
    for flag in (True, False):
        want = locate(img, tpl, rois, subpixel=flag)
        got = locate(img, tpl, rois, subpixel=np.bool_(flag))
        assert np.array_equal(got.points, want.points)
    assert not np.array_equal(
        locate(img, tpl, rois, subpixel=True).points, locate(img, tpl, rois, subpixel=False).points
    )


@pytest.mark.parametrize("rois", [[], (), np.empty((0, 4)), np.empty((0, 4), dtype=np.int32)])
def test_no_roi_gives_an_empty_result(rois):
    img, tpl = structured((20, 20)), structured((4, 4))
    res = locate(img, [tpl, tpl.T.copy()], rois, candidates=3)
    assert len(res) == 0
    assert res.points.shape == (0, 2) and res.scores.shape == (0,)
    assert res.candidate_points.shape == (0, 3, 2) and res.candidate_templates.shape == (0, 3)
    assert res.status.dtype == np.int8 and res.template_index.dtype == np.int64
    with pytest.raises(ValueError, match="constant"):  # the templates are still checked
        locate(img, np.zeros((4, 4), np.uint8), rois)


def test_roi_area_is_bounded_after_clipping():
    side = int(np.ceil(np.sqrt(MAX_ROI_PIXELS))) + 1
    img = np.zeros((side, side), np.uint8)
    tpl = structured((8, 8))
    with pytest.raises(ValueError, match=f"ROI 1 .* at most {MAX_ROI_PIXELS}"):
        locate(img, tpl, [[0, 0, 10, 10], [-5, -5, side + 5, side + 5]])
    # A huge box over a small image is clipped first.
    small = structured((50, 60))
    res = locate(small, tpl, [[-(2**40), -(2**40), 2**40, 2**40]])
    assert res.status.tolist() == [STATUS_OK]


@pytest.mark.parametrize("path", PATHS)
def test_rois_are_clipped_and_statuses_explained(path):
    rng = np.random.default_rng(6)
    img = blurred(rng, (100, 120))
    tpl = img[50:90, 80:110].copy()
    flat = img.copy()
    flat[:50, :60] = 77
    rois = np.array(
        [
            [60, 40, 200, 200],  # clipped to the image, holds the template
            [130, 0, 160, 50],  # outside
            [-50, -50, 20, 20],  # clipped to 20 x 20: too small
            [0, 0, 50, 45],  # flat
            [80, 50, 111, 91],  # exactly template + pool - 1
        ]
    )
    res = locate(flat, tpl, rois, path=path)
    assert isinstance(res, LocateResult) and len(res) == 5
    assert res.status.dtype == np.int8 and res.template_index.dtype == np.int64
    assert res.points.dtype == np.float64 and res.points.shape == (5, 2)
    assert res.status.tolist() == [
        STATUS_OK,
        STATUS_ROI_OUTSIDE,
        STATUS_ROI_TOO_SMALL,
        STATUS_ROI_FLAT,
        STATUS_OK,
    ]
    assert np.allclose(res.points[0], (94.5, 69.5), atol=0.1)
    for i in (1, 2, 3):
        assert np.isnan(res.points[i]).all() and res.scores[i] == -np.inf
        assert res.template_index[i] == -1 and res.second_scores[i] == -np.inf
        assert res.status[i] in STATUS_REASONS and STATUS_REASONS[res.status[i]] != "ok"
    # One pooled position only: no sub-pixel fit, no second peak.
    assert res.second_scores[4] == -np.inf
    assert np.allclose(res.points[4], (95.0, 70.0))
    assert locate(img, tpl, np.zeros((0, 4), np.int64), path=path).points.shape == (0, 2)


@pytest.mark.parametrize("path", PATHS)
def test_points_stay_inside_the_roi(path):
    rng = np.random.default_rng(7)
    img = blurred(rng, (80, 80))
    tpl = blurred(rng, (10, 8))
    rois = rng.integers(-20, 100, (60, 2))
    rois = np.concatenate([rois, rois + rng.integers(1, 40, (60, 2))], axis=1)
    res = locate(img, tpl, rois, path=path)
    for roi, p, s in zip(rois, res.points, res.status, strict=True):
        if s != STATUS_OK:
            continue
        x0, y0 = max(roi[0], 0), max(roi[1], 0)
        x1, y1 = min(roi[2], 80), min(roi[3], 80)
        assert x0 + 3.5 <= p[0] <= x1 - 1 - 3.5 and y0 + 4.5 <= p[1] <= y1 - 1 - 4.5


@pytest.mark.parametrize("path", PATHS)
def test_locate_matches_the_reference_pipeline(path):
    rng = np.random.default_rng(8)
    img = blurred(rng, (140, 160))
    tpl = blurred(rng, (40, 30), k=3)
    rois = [[3, 7, 103, 107], [50, 30, 150, 130], [20, 40, 97, 111]]
    for pool in (1, 2, 3):
        res = locate(img, tpl, rois, pool=pool, subpixel=False, path=path)
        for k, roi in enumerate(rois):
            x, y, score, _ = locate_reference(img, tpl, roi, pool)
            assert res.points[k].tolist() == [x, y]
            assert res.scores[k] == pytest.approx(score, abs=1e-6)


def test_float_rois_are_rounded_outwards():
    rng = np.random.default_rng(9)
    img = blurred(rng, (60, 60))
    tpl = img[10:30, 10:25].copy()
    a = locate(img, tpl, [[2.2, 3.7, 40.1, 50.5]])
    b = locate(img, tpl, [[2, 3, 41, 51]])
    np.testing.assert_array_equal(a.points, b.points)


@pytest.mark.parametrize("path", PATHS)
def test_multiple_templates_keep_the_best(path):
    rng = np.random.default_rng(10)
    img = blurred(rng, (120, 200))
    t0 = img[20:60, 20:50].copy()  # 40 x 30
    t1 = img[60:90, 130:170].copy()  # 30 x 40, another orientation
    rois = [[0, 0, 90, 90], [100, 40, 200, 110]]
    res = locate(img, [t0, t1], rois, path=path)
    assert res.template_index.tolist() == [0, 1]
    assert np.allclose(res.points, [[34.5, 39.5], [149.5, 74.5]], atol=0.1)
    stacked = locate(img, np.stack([t0, t0[::-1]]), rois, path=path)
    assert stacked.template_index[0] == 0
    single = locate(img, t1, rois, path=path)
    assert single.scores[1] == res.scores[1]


@pytest.mark.parametrize("path", PATHS)
def test_second_scores(path):
    rng = np.random.default_rng(11)
    img = blurred(rng, (80, 160))
    patch = img[20:60, 20:50].copy()
    img[25:65, 100:130] = patch  # a second copy 80 px to the right, 5 px lower
    res = locate(img, patch, [[0, 0, 160, 80]], path=path)
    x, y, best, pooled = locate_reference(img, patch, [0, 0, 160, 80])
    assert best == pytest.approx(res.scores[0], abs=1e-6)
    # Pooled element (i, j) puts the template centre at (j + 0.5 + 14.5, i + 0.5 + 19.5).
    i, j = np.mgrid[0 : pooled.shape[0], 0 : pooled.shape[1]]
    dist = np.hypot(j + 15.0 - x, i + 20.0 - y)
    rivals = pooled[(dist > 15.0) & local_maxima(pooled)]
    assert res.second_scores[0] == pytest.approx(rivals.max(), abs=1e-6)
    assert res.second_scores[0] > 0.75  # the copy
    res = locate(img, patch, [[0, 0, 160, 80]], exclusion=200.0, path=path)
    assert res.second_scores[0] == -np.inf
    res = locate(img, patch, [[0, 0, 70, 80]], exclusion=0.0, path=path)
    ref = pool_reference(ncc_reference(img[:, :70], patch), 2)
    ref = np.sort(ref[local_maxima(ref)])
    assert res.second_scores[0] == pytest.approx(ref[-2], abs=1e-6)


@pytest.mark.parametrize("path", PATHS)
def test_the_flank_of_the_peak_is_no_rival(path):
    # One smooth blob: outside the exclusion radius the map only falls away from the
    # peak, so there is no rival although the flank stays high.
    y, x = np.mgrid[0:90, 0:90]
    img = (120 + 100 * np.exp(-((x - 45.0) ** 2 + (y - 45.0) ** 2) / 400.0)).astype(np.float32)
    tpl = img[25:65, 30:60].copy()
    res = locate(img, tpl, [[0, 0, 90, 90]], exclusion=5.0, path=path)
    x0, y0, best, pooled = locate_reference(img, tpl, [0, 0, 90, 90])
    i, j = np.mgrid[0 : pooled.shape[0], 0 : pooled.shape[1]]
    flank = pooled[np.hypot(j + 15.0 - x0, i + 20.0 - y0) > 5.0].max()
    assert flank > 0.8
    assert res.second_scores[0] < flank - 0.2


def render(f, shape, cx, cy):
    y, x = np.mgrid[0 : shape[0], 0 : shape[1]]
    return f(x - cx, y - cy)


def blob_texture(rng):
    n = 8
    xs, ys = rng.uniform(-18, 18, n), rng.uniform(-22, 22, n)
    amp, sig = rng.uniform(-1, 1, n), rng.uniform(3, 7, n)

    def f(x, y):
        return sum(
            a * np.exp(-((x - u) ** 2 + (y - v) ** 2) / (2 * s * s))
            for a, u, v, s in zip(amp, xs, ys, sig, strict=True)
        )

    return f


@pytest.mark.parametrize("dtype", [np.float32, np.uint8])
def test_subpixel_accuracy_on_a_rendered_scene(dtype):
    """A smooth texture rendered at known sub-pixel places; the pooled, refined peak finds it."""
    rng = np.random.default_rng(12)
    h, w = 40, 30
    errors = []
    for _ in range(60):
        f = blob_texture(rng)
        tpl = render(f, (h, w), (w - 1) / 2, (h - 1) / 2)
        cx, cy = 50 + rng.uniform(-8, 8), 50 + rng.uniform(-8, 8)
        scene = render(f, (100, 100), cx, cy)
        if dtype == np.uint8:
            lo, hi = min(tpl.min(), scene.min()), max(tpl.max(), scene.max())
            tpl, scene = ((np.round((a - lo) / (hi - lo) * 255)) for a in (tpl, scene))
        res = locate(scene.astype(dtype), tpl.astype(dtype), [[0, 0, 100, 100]])
        errors.append(res.points[0] - (cx, cy))
    err = np.array(errors)
    rms = float(np.sqrt((err**2).sum(axis=1).mean()))
    mean = float(np.linalg.norm(err, axis=1).mean())
    print(f"sub-pixel {dtype.__name__}: RMS {rms:.4f} px, mean {mean:.4f} px")
    assert rms < 0.05
    assert np.abs(err.mean(axis=0)).max() < 0.02  # no half-pixel bias


def test_subpixel_refinement_beats_the_integer_peak():
    rng = np.random.default_rng(13)
    f = blob_texture(rng)
    tpl = render(f, (40, 30), 14.5, 19.5).astype(np.float32)
    err_int, err_sub = [], []
    for _ in range(20):
        cx, cy = 50 + rng.uniform(-3, 3), 50 + rng.uniform(-3, 3)
        scene = render(f, (100, 100), cx, cy).astype(np.float32)
        for subpixel, errs in ((False, err_int), (True, err_sub)):
            p = locate(scene, tpl, [[0, 0, 100, 100]], subpixel=subpixel).points[0]
            errs.append(np.hypot(p[0] - cx, p[1] - cy))
    assert np.mean(err_sub) < 0.5 * np.mean(err_int)


def test_locate_runs_in_threads():
    rng = np.random.default_rng(14)
    img = blurred(rng, (300, 300))
    tpl = img[100:140, 100:130].copy()
    rois = rng.integers(0, 200, (50, 2))
    rois = np.concatenate([rois, rois + 100], axis=1)
    want = locate(img, tpl, rois)
    results = [None] * 4

    def work(i):
        results[i] = locate(img, tpl, rois)

    threads = [threading.Thread(target=work, args=(i,)) for i in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    for r in results:
        np.testing.assert_array_equal(r.points, want.points)


@pytest.mark.parametrize("path", PATHS)
@pytest.mark.parametrize("shape", [(7, 34), (33, 40), (12, 70), (50, 3), (1, 65)])
def test_template_shapes_beyond_the_fast_kernels(path, shape):
    """Widths past the AMX (33) and one-tile (64) limits, tall and single-row templates."""
    rng = np.random.default_rng(15)
    img = blurred(rng, (90, 120), k=3)
    tpl = blurred(rng, shape, k=3)
    got = match_template(img, tpl, path=path)
    assert np.abs(got - ncc_reference(img, tpl)).max() < 1e-6


def test_huge_uint8_template_takes_the_float_path():
    """h * w * 255^2 must stay below 2^31 for the integer kernels; larger goes to float."""
    rng = np.random.default_rng(16)
    img = blurred(rng, (200, 196), k=3)
    tpl = img[5:195, 3:183].copy()  # 34,200 pixels
    got = match_template(img, tpl)
    assert np.abs(got - ncc_reference(img, tpl)).max() < 1e-6
    assert got[5, 3] == pytest.approx(1.0, abs=1e-6)


def test_nested_lists_are_one_template():
    img = structured((20, 20))
    tpl = img[2:6, 3:8]
    # Nested lists of Python ints become int64, which is refused with its name (not as a
    # sequence of 1-D templates).
    with pytest.raises(ValueError, match="int64"):
        match_template(img, tpl.tolist())
    with pytest.raises(ValueError, match="template has dtype int64"):
        locate(img, tpl.tolist(), [[0, 0, 20, 20]])


def test_unpickled_arrays_are_accepted():
    import pickle

    rng = np.random.default_rng(5)
    img = rng.integers(0, 256, (60, 70), dtype=np.uint8)
    tpl = img[10:50, 20:50].copy()
    direct = locate(img, [tpl], [[0, 0, 70, 60]])
    img2, tpl2 = pickle.loads(pickle.dumps((img, tpl)))
    again = locate(img2, [tpl2], [[0, 0, 70, 60]])
    np.testing.assert_array_equal(direct.points, again.points)
    np.testing.assert_array_equal(match_template(img2, tpl2), match_template(img, tpl))


def test_arrays_of_the_other_byte_order_are_read_as_their_numbers():
    from fgam.imageio import as_gray

    rng = np.random.default_rng(3)
    img = rng.integers(0, 4096, (60, 70)).astype(np.uint16)
    tpl = img[10:40, 20:40]
    native = match_template(img, tpl)
    for dtype in (">u2", ">i2"):
        swapped = match_template(img.astype(dtype), tpl.astype(dtype))
        np.testing.assert_array_equal(swapped, native)
    np.testing.assert_array_equal(
        as_gray(img.astype(">u2"), bit_depth=12), as_gray(img, bit_depth=12)
    )


def test_rois_far_outside_the_image_are_outside_not_malformed():
    rng = np.random.default_rng(4)
    img = rng.integers(0, 256, (80, 80)).astype(np.uint8)
    tpl = img[10:40, 10:30].copy()
    for rois in (
        np.array([[2**63, 0, 2**63 + 100, 10]], np.uint64),
        np.array([[1e300, 0.0, 2e300, 10.0]]),
        np.array([[-2e300, 0.0, -1e300, 10.0]]),
    ):
        assert locate(img, tpl, rois).status.tolist() == [STATUS_ROI_OUTSIDE], rois
    for bad in ([[5.7, 0, 5.2, 50]], [[2e300, 0.0, 1e300, 10.0]]):
        with pytest.raises(ValueError, match=r"ROI 0 \(5.7, 0.0, 5.2, 50.0\)|ROI 0 \(2e\+300"):
            locate(img, tpl, np.asarray(bad))
