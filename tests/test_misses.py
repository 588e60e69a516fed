"""Misses counted by the stage that lost them."""

import numpy as np
import pytest

from fgam.evaluate import format_table, score_image, score_rows
from fgam.misses import MISS_CAUSES, count_causes, format_causes, miss_candidate, miss_cause
from fgam.types import ROI, JudgedCandidate, Rejection, Result

LABEL = (100.0, 100.0)
BOX = (80.0, 80.0, 130.0, 120.0)


def _result(rois=(), rejected=()):
    return Result((), False, "alarm", tuple(rejected), tuple(rois), {}, (1024, 1280), 2)


def _cand(x, y, logit, roi=0):
    return JudgedCandidate(roi, x, y, 0.7, 0, logit)


@pytest.mark.parametrize(
    "rois, candidates, expected",
    [
        ((), (), "no_roi"),
        # an ROI elsewhere, with a right-looking candidate of its own: still no ROI here
        ((ROI((300.0, 300.0, 340.0, 330.0), 0.9),), (_cand(101.0, 100.0, 5.0),), "no_roi"),
        ((ROI(BOX, 0.9),), (_cand(120.0, 100.0, 1.0),), "no_candidate"),  # 20 px off
        ((ROI(BOX, 0.9),), (_cand(103.0, 104.0, None),), "out_of_reach"),
        ((ROI(BOX, 0.9),), (_cand(103.0, 100.0, 2.0), _cand(125.0, 100.0, 4.0)), "rule"),
        ((ROI(BOX, 0.9),), (_cand(101.0, 100.0, 2.5), _cand(104.0, 99.0, None)), "safeguard"),
        # the right candidate of another ROI holding the label counts too
        ((ROI((0.0, 0.0, 9.0, 9.0), 0.99), ROI(BOX, 0.5)), (_cand(100, 101, 3.0, 1),), "safeguard"),
    ],
)
def test_each_stage_is_named(rois, candidates, expected):
    assert miss_cause(_result(rois), candidates, LABEL, 7.0, 2.41) == expected


def test_a_candidate_is_held_to_its_own_threshold():
    rois = (ROI(BOX, 0.5),)  # a fill ROI: its candidates clear a margin more
    fill = JudgedCandidate(0, 101.0, 100.0, 0.7, 0, 3.0, 3.41)
    assert miss_cause(_result(rois), (fill,), LABEL, 7.0, 2.41) == "rule"
    sure = JudgedCandidate(0, 101.0, 100.0, 0.7, 0, 3.0, 2.41)
    assert miss_cause(_result(rois), (sure,), LABEL, 7.0, 2.41) == "safeguard"


def test_the_candidate_that_tells_the_story_of_a_miss():
    rois = (ROI(BOX, 0.9), ROI((300.0, 300.0, 340.0, 330.0), 0.95))
    result = _result(rois)
    elsewhere = _cand(101.0, 100.0, 9.0, roi=1)  # another ROI's, whose box misses the label
    low, high, unjudged = _cand(103.0, 100.0, 1.0), _cand(99.0, 96.0, 2.0), _cand(100, 101, None)
    far, farther = _cand(112.0, 100.0, 4.0), _cand(125.0, 100.0, 5.0)
    # within the tolerance, the one the rule scores highest; one without a logit last
    assert miss_candidate(result, (elsewhere, low, unjudged, high, far), LABEL, 7.0) is high
    assert miss_candidate(result, (unjudged, far), LABEL, 7.0) is unjudged
    # none within it: the nearest of the ROIs that hold the label
    assert miss_candidate(result, (farther, far, elsewhere), LABEL, 7.0) is far
    # no ROI holds it, or its ROIs gave nothing
    assert miss_candidate(_result(), (low,), LABEL, 7.0) is None
    assert miss_candidate(result, (elsewhere,), LABEL, 7.0) is None


def test_a_model_without_a_rule_reads_its_rejected_peak():
    rois = (ROI(BOX, 0.9),)
    near = Rejection(BOX, 0.9, 102.0, 101.0, 0.6, ("low_ncc",))
    far = Rejection(BOX, 0.9, 125.0, 101.0, 0.6, ("ambiguous",))
    assert miss_cause(_result(rois, [near]), (), LABEL, 7.0, None) == "safeguard"
    assert miss_cause(_result(rois, [far]), (), LABEL, 7.0, None) == "no_candidate"
    assert miss_cause(_result(), (), LABEL, 7.0, None) == "no_roi"


def test_counts_name_every_cause_and_refuse_an_unknown_one():
    counts = count_causes(["rule", "no_roi", "rule"])
    assert list(counts) == list(MISS_CAUSES) and sum(counts.values()) == 3
    assert format_causes(counts) == (
        "1 no ROI holds it, 2 its candidate turned down by the accept rule"
    )
    assert format_causes(count_causes([])) == "none"
    with pytest.raises(ValueError, match="unknown miss cause"):
        count_causes(["tired"])


def test_the_table_gives_fgams_misses_by_cause():
    labels = np.array([[0.0, 0.0], [100.0, 0.0]])
    scores = [score_image(labels[:1], labels, 7, 5.0), score_image(labels[:0], labels, 7, 5.0)]
    scores[0].miss_causes = ["rule"]
    scores[1].miss_causes = ["no_roi", "no_roi"]
    row = score_rows("FGAM", scores, ["a", "b"], threshold=2.4, causes=True)
    assert row.misses["no_roi"] == 2 and row.misses["rule"] == 1 and sum(row.misses.values()) == 3
    assert (
        "FGAM's 3 misses, by the stage that lost them: 2 no ROI holds it, "
        "1 its candidate turned down by the accept rule."
    ) in format_table([row])
    assert score_rows("ITMM", scores, ["a", "b"]).misses == {}
