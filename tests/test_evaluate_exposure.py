"""Recall and mean error by the clipped share of each label's patch, and the detector's row."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from fgam.evaluate import (
    DETECTOR,
    EXPOSURE_CLASSES,
    clipped_shares,
    exposure_class,
    format_table,
    match_rois,
    rows_json,
    score_image,
    score_rois,
    score_rows,
)
from fgam.safeguards import saturated_fraction

NAMES = [name for name, _, _ in EXPOSURE_CLASSES]


@pytest.mark.parametrize(
    ("share", "name"),
    [
        (0.0, "0 %"),
        (1e-6, "up to 50 %"),
        (0.5, "up to 50 %"),
        (0.5001, "50-80 %"),
        (0.8, "50-80 %"),
        (0.8001, "over 80 %"),
        (1.0, "over 80 %"),
    ],
)
def test_exposure_classes_have_closed_upper_bounds(share, name):
    assert NAMES[exposure_class(share)] == name


@pytest.mark.parametrize("share", [-0.01, 1.01, float("nan")])
def test_a_share_outside_zero_one_is_refused(share):
    with pytest.raises(ValueError, match="clipped share"):
        exposure_class(share)


def _tip(h: int, w: int) -> np.ndarray:
    """A bright bar across the middle of an h x w dark patch: a template with structure."""
    t = np.full((h, w), 60, np.uint8)
    t[h // 2 - 1 : h // 2 + 1, :] = 200
    t[:, w // 2 - 1 : w // 2 + 1] = 140
    return t


def test_clipped_share_counts_the_patch_of_the_template_size_at_the_label():
    template = _tip(10, 6)  # the patch of a label at (x, y) is rows y-4.5.., cols x-2.5..
    gray = np.full((60, 80), 90, np.uint8)
    labels = np.array([[10.5, 20.5], [30.5, 20.5], [50.5, 20.5], [70.5, 20.5]])
    for x, y in labels:
        gray[int(y - 4.5) : int(y + 5.5), int(x - 2.5) : int(x + 3.5)] = template
    # label 1: 2 of its 6 columns clipped; label 2: 4 of 6; label 3: all of it
    gray[16:26, 28:30] = 255
    gray[16:26, 48:52] = 250  # at the level counts as clipped
    gray[16:26, 68:74] = 255
    gray[30:40, 8:14] = 255  # below label 0's patch: not in it
    shares = clipped_shares(gray, labels, [template], level=250)
    np.testing.assert_allclose(shares, [0.0, 2 / 6, 4 / 6, 1.0])
    assert [NAMES[exposure_class(s)] for s in shares] == NAMES


def test_clipped_share_takes_the_best_matching_templates_shape():
    texture = np.random.default_rng(0).integers(40, 200, (2, 6, 10)).astype(np.uint8)
    wide, tall = texture[0], texture[1].T.copy()  # unrelated patterns of the two shapes
    gray = np.full((40, 40), 90, np.uint8)
    gray[18:24, 16:26] = wide  # a 6 x 10 tip centred on (20.5, 20.5)
    gray[18:24, 24:26] = 255  # clips 12 of its 60 pixels, none of a 10 x 6 patch there
    label = (20.5, 20.5)
    assert saturated_fraction(gray, label, tall.shape, 250) == 0.0
    shares = clipped_shares(gray, np.array([label]), [tall, wide], level=250)
    np.testing.assert_allclose(shares, [12 / 60])


def test_recall_and_error_are_split_by_exposure_class():
    labels = np.array([[0.0, 0.0], [100.0, 0.0], [200.0, 0.0], [300.0, 0.0]])
    clipped = np.array([0.0, 0.3, 0.6, 0.95])
    scores = [
        # finds the clear and the half-clipped tips, 1 and 2 px off; misses the others
        score_image(np.array([[1.0, 0.0], [100.0, 2.0]]), labels, 7, 5.0, clipped=clipped),
        # finds all but the 95 % tip, 3 px off each, and gives one wrong point
        score_image(labels[:3] + [0.0, 3.0], labels, 7, 5.0, clipped=clipped),
        score_image(np.array([[150.0, 50.0]]), np.zeros((0, 2)), 7, 5.0, clipped=np.zeros(0)),
    ]
    row = score_rows("FGAM", scores, ["a", "b", "c"])
    got = {e.share: (e.labels, e.tp, e.fn) for e in row.by_exposure}
    assert got == {
        "0 %": (2, 2, 0),
        "up to 50 %": (2, 2, 0),
        "50-80 %": (2, 1, 1),
        "over 80 %": (2, 0, 2),
    }
    by = {e.share: e for e in row.by_exposure}
    assert by["0 %"].mean_error_px == pytest.approx(2.0)
    assert by["up to 50 %"].mean_error_px == pytest.approx(2.5)
    assert by["50-80 %"].recall == 0.5 and by["50-80 %"].mean_error_px == pytest.approx(3.0)
    assert by["over 80 %"].recall == 0.0 and np.isnan(by["over 80 %"].mean_error_px)
    assert (row.tp, row.fp, row.fn) == (5, 1, 3)
    assert sum(e.tp for e in row.by_exposure) == row.tp


def test_rois_are_matched_to_the_labels_they_hold_one_to_one():
    labels = np.array([[50.0, 50.0], [60.0, 50.0], [300.0, 300.0]])
    boxes = np.array(
        [
            [20.0, 20, 90, 80],  # holds both near labels; its centre (55, 50) is nearer 50
            [40.0, 30, 80, 70],  # holds both too; centre (60, 50): takes the second
            [45.0, 45, 55, 55],  # holds the first, already claimed by a nearer ROI
            [500.0, 500, 600, 600],  # holds nothing
        ]
    )
    pairs, fps, fns = match_rois(boxes, labels)
    assert sorted((i, j) for i, j, _ in pairs) == [(1, 1), (2, 0)]
    assert fps == [0, 3] and fns == [2]
    s = score_rois(boxes, labels, 3.0, clipped=np.array([0.0, 0.9, 0.0]))
    assert (s.tp, s.fp, s.fn) == (2, 2, 1) and s.found == [True, True, False]
    assert s.errors == [] and all(np.isnan(s.label_errors))


def test_a_roi_edge_holds_its_label():
    pairs, fps, fns = match_rois(np.array([[0.0, 0, 10, 10]]), np.array([[10.0, 0.0]]))
    assert len(pairs) == 1 and fps == [] and fns == []


def _rows():
    labels = np.array([[0.0, 0.0], [100.0, 0.0]])
    clipped = np.array([0.0, 0.9])
    fgam = score_rows("FGAM", [score_image(labels[:1], labels, 7, 5.0, clipped=clipped)], ["a"])
    itmm = score_rows(
        "Template matching (ITMM) alone",
        [score_image(np.array([[0.5, 0.0], [40.0, 0.0]]), labels, 7, 5.0, clipped=clipped)],
        ["a"],
    )
    boxes = np.array([[-10.0, -10, 10, 10]])
    det = score_rows(DETECTOR, [score_rois(boxes, labels, 2.0, clipped=clipped)], ["a"])
    return [itmm, det, fgam]


def test_the_table_shows_each_class_and_the_detector():
    table = format_table(_rows())
    lines = table.splitlines()
    assert "| FGAM | 0 % | 1 | 1 | 0 | 1.000 | 0.00 |" in lines
    assert "| FGAM | over 80 % | 1 | 0 | 1 | 0.000 | - |" in lines
    assert "| FGAM | 50-80 % | 0 | 0 | 0 | - | - |" in lines
    assert "| FGAM | all (FP: 0) | 2 | 1 | 1 | 0.500 | 0.00 |" in lines
    assert "| Template matching (ITMM) alone | all (FP: 1) | 2 | 1 | 1 | 0.500 | 0.50 |" in lines
    assert f"| {DETECTOR} | 0 % | 1 | 1 | 0 | 1.000 | - |" in lines
    # the detector has a table of its own, not a row of table I
    table_one = table.split("\n\n")[0]
    assert DETECTOR not in table_one and "| FGAM | 1 | 0 | 1 |" in table_one
    assert f"| {DETECTOR} | 1 | 0 | 1 | 1.000 | 0.500 |" in table


def test_json_is_strict_and_carries_the_classes():
    rows = json.loads(rows_json(_rows()), parse_constant=lambda c: pytest.fail(f"got {c}"))
    fgam = next(r for r in rows if r["model"] == "FGAM")
    by = {e["share"]: e for e in fgam["by_exposure"]}
    assert list(by) == NAMES
    assert by["over 80 %"] == {
        "share": "over 80 %",
        "labels": 1,
        "tp": 0,
        "fn": 1,
        "recall": 0.0,
        "mean_error_px": None,
    }
    assert by["50-80 %"]["recall"] is None
    detector = next(r for r in rows if r["model"] == DETECTOR)
    assert detector["mean_error_px"] is None and detector["precision"] == 1.0


def test_evaluate_splits_real_scenes_by_exposure(tmp_path, scenes, localizer):
    from fgam.dataset import Annotation, Dataset, ImageRecord
    from fgam.evaluate import evaluate

    records = []
    white = None
    for i, scene in enumerate(scenes[:2]):
        image = np.minimum(scene.image, 240)  # nothing clipped ...
        if i == 1:  # ... but one tip of the second scene, wholly
            x, y = (int(round(v)) for v in scene.labels[0].point)
            image[y - 30 : y + 31, x - 30 : x + 31] = 255
            white = (i, 0)
        cv2.imwrite(str(tmp_path / f"{i}.png"), image)
        anns = tuple(
            Annotation(10 * i + j, i + 1, 1, lab.bbox, lab.point)
            for j, lab in enumerate(scene.labels)
        )
        records.append(ImageRecord(i + 1, f"{i}.png", *image.shape, anns))
    dataset = Dataset(tmp_path, records, [{"id": 1, "name": "joint"}])
    rows = evaluate(dataset, localizer, report=tmp_path / "report", show_progress=False)
    by_model = {r.model: r for r in rows}
    assert set(by_model) >= {"FGAM", DETECTOR, "Template matching (ITMM) alone"}
    assert white is not None
    for row in rows:
        counts = {e.share: e.labels for e in row.by_exposure}
        assert counts == {"0 %": 3, "up to 50 %": 0, "50-80 %": 0, "over 80 %": 1}, row.model
        assert sum(e.tp for e in row.by_exposure) == row.tp
    fgam = {e.share: e for e in by_model["FGAM"].by_exposure}
    assert fgam["over 80 %"].tp == 0 and by_model["FGAM"].fp == 0  # a white tip is an alarm
    report = (tmp_path / "report" / "table.md").read_text()
    assert "| FGAM | over 80 % | 1 | 0 | 1 | 0.000 | - |" in report
    saved = json.loads((tmp_path / "report" / "table.json").read_text())
    assert [r["model"] for r in saved] == [r.model for r in rows]
    # How close wrong candidates came: on these scenes the rule accepted none.
    row = by_model["FGAM"]
    assert row.threshold == localizer.verifier.threshold and row.wrong_candidates >= 0
    if row.top_wrong_logit is not None:
        assert row.top_wrong_logit <= row.threshold
    assert saved[-1]["threshold"] == row.threshold and "accept rule judged" in report
    # Every miss, with its clipped share, its cause and the candidate that tells how.
    misses = json.loads((tmp_path / "report" / "misses.json").read_text())
    assert len(misses) == row.fn and sum(row.misses.values()) == row.fn
    assert sorted(m["cause"] for m in misses) == sorted(
        cause for cause, n in row.misses.items() for _ in range(n)
    )
    white_label = list(scenes[white[0]].labels[white[1]].point)
    (tip,) = [m for m in misses if m["label"] == pytest.approx(white_label)]
    assert tip["image"] == f"{white[0]}.png" and tip["clipped"] == 1.0
    for m in misses:
        c = m["candidate"]
        if m["cause"] in ("rule", "safeguard", "out_of_reach"):
            assert c["distance_px"] <= 7.0
        if m["cause"] == "rule":
            assert c["logit"] <= c["threshold"]
        if m["cause"] == "no_roi":
            assert c is None
