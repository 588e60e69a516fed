"""The runtime's plain types and their geometry (fgam.types)."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from fgam.safeguards import PointEvidence, assess
from fgam.templates import cut_patch
from fgam.types import (
    ROI,
    Safeguards,
    box_iou,
    centre_range,
    clip_window,
    patch_box,
    search_window,
)

coords = st.floats(-50.0, 300.0, allow_nan=False)
shapes = st.tuples(st.integers(3, 41), st.integers(3, 41))


@settings(max_examples=200, deadline=None)
@given(coords, coords, st.floats(0.0, 30.0), shapes, st.integers(1, 2))
def test_a_peak_within_the_radius_is_never_at_the_windows_edge(cx, cy, radius, shape, pool):
    window = search_window((cx, cy), radius, shape)
    lo_x, lo_y, hi_x, hi_y = centre_range(window, shape, pool)
    # the edge check of the safeguards rejects a peak closer than 1 px to the range's end
    assert lo_x + 1.0 <= cx - radius and hi_x - 1.0 >= cx + radius
    assert lo_y + 1.0 <= cy - radius and hi_y - 1.0 >= cy + radius


def test_the_safeguards_edge_check_agrees_with_the_window():
    template = np.zeros((11, 21), np.uint8)
    window = search_window((100.0, 80.0), 6.0, template.shape)
    sg = Safeguards(ncc_floor=-1.0, offset_radius=1e9, ambiguity_ratio=2.0)
    roi = ROI((90.0, 70.0, 110.0, 90.0), 1.0)
    gray = np.zeros((200, 200), np.uint8)
    for x, edge in ((106.0, False), (100.0 - 6.0, False), (window[0] + 10.5, True)):
        ev = PointEvidence((x, 80.0), 0.9, -np.inf, template, window)
        assert ("peak_at_edge" in assess(ev, roi, gray, sg, pool=2)) == edge


@settings(max_examples=100, deadline=None)
@given(coords, coords, st.floats(0.0, 40.0), shapes)
def test_a_box_window_holds_the_box_and_the_centres_reach(cx, cy, margin, shape):
    box = (cx - 13.2, cy - 7.9, cx + 13.2, cy + 7.9)
    roi = ROI(box, 0.9)
    window = roi.search_window(margin, shape)
    x0, y0, x1, y1 = window
    assert x0 <= box[0] and y0 <= box[1] and x1 >= box[2] and y1 >= box[3]
    lo_x, lo_y, hi_x, hi_y = centre_range(window, shape, 2)
    assert lo_x + 1.0 <= cx - margin and hi_x - 1.0 >= cx + margin
    assert lo_y + 1.0 <= cy - margin and hi_y - 1.0 >= cy + margin
    assert window == search_window(roi.center, margin, shape, box=box)


@settings(max_examples=60, deadline=None)
@given(st.floats(3.0, 40.0), st.floats(3.0, 30.0), shapes)
def test_a_bilinear_patch_reads_only_its_patch_box(x, y, shape):
    rng = np.random.default_rng(0)
    image = rng.integers(0, 256, (80, 90), dtype=np.uint8)
    x0, y0, x1, y1 = patch_box((x, y), shape, bilinear=True, image_shape=image.shape)
    outside = image.copy()
    mask = np.ones(image.shape, bool)
    mask[y0:y1, x0:x1] = False
    outside[mask] = 255 - outside[mask]
    np.testing.assert_array_equal(
        cut_patch(image, (x, y), shape), cut_patch(outside, (x, y), shape)
    )


def test_patch_box_is_the_patch_nearest_to_its_centre():
    assert patch_box((10.0, 20.0), (5, 3)) == (9, 18, 12, 23)
    assert patch_box((10.0, 20.0), (5, 3), image_shape=(21, 11)) == (9, 18, 11, 21)


def test_clip_window_keeps_the_image():
    assert clip_window((-5, -1, 300, 40), (100, 200)) == (0, 0, 200, 40)
    assert clip_window((3, 4, 5, 6), (100, 200)) == (3, 4, 5, 6)
    assert clip_window((250, -9, 260, -2), (100, 200)) == (200, 0, 200, 0)  # empty


def test_box_iou():
    a = np.array([[0.0, 0, 10, 10], [0, 0, 10, 9], [20, 20, 10, 10]])
    m = box_iou(a, a)
    np.testing.assert_allclose(np.diag(m)[:2], [1.0, 1.0])
    assert m[2, 2] == 0.0  # an inverted box has no area
    np.testing.assert_allclose(m, m.T)
    assert m[0, 1] == 0.9
    assert box_iou(np.zeros((0, 4)), a).shape == (0, 3)


def test_the_types_import_nothing_heavy():
    code = (
        "import sys, fgam.types, fgam.safeguards; "
        "print(sorted(m for m in ('onnxruntime', 'torch', 'fgam.attention', 'fgam.modeldir') "
        "if m in sys.modules))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


def test_result_to_dict_is_asdict_with_json_safe_numbers():
    import dataclasses
    import json

    from fgam.types import Point, Rejection, Result

    box = (10.0, 20.0, 110.0, 120.0)
    result = Result(
        points=(Point(60.5, 70.25, 0.91, box, 0.97, 3),),
        ok=False,
        alarm="1 of 2 points found",
        rejected=(
            Rejection(box, 0.9, float("nan"), float("nan"), float("-inf"), ("no_fit",)),
            Rejection(box, 0.88, 61.0, 72.0, 0.7, ("verifier", "far_from_network")),
        ),
        rois=(ROI(box, 0.97, (60.0, 70.0)), ROI(box, 0.9)),
        timings_ms={"attention": 4.0, "total": float("inf")},
        image_size=(1024, 1280),
        k=2,
    )
    d = result.to_dict()
    expected = dataclasses.asdict(result)
    expected["rejected"][0].update(x=None, y=None, score=None)
    expected["timings_ms"]["total"] = None

    def lists(v):  # JSON has no tuples
        if isinstance(v, dict):
            return {k: lists(x) for k, x in v.items()}
        return [lists(x) for x in v] if isinstance(v, (list, tuple)) else v

    assert d == lists(expected)
    assert list(d) == list(expected) and list(d["points"][0]) == list(expected["points"][0])
    assert json.loads(json.dumps(d, allow_nan=False)) == d
    # a copy: changing it leaves the result as it was
    d["timings_ms"]["attention"] = 0.0
    assert result.timings_ms["attention"] == 4.0
