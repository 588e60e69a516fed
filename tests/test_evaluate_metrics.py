import numpy as np
import pytest

from fgam.evaluate import match_points, score_image, score_rows


def test_exact_and_near_points_are_true_positives():
    labels = np.array([[100.0, 100.0], [300.0, 100.0]])
    preds = np.array([[103.0, 104.0], [300.0, 100.0]])  # 5 px and 0 px off
    pairs, fps, fns = match_points(preds, labels, 7)
    assert len(pairs) == 2 and fps == [] and fns == []
    assert sorted(round(d, 6) for _, _, d in pairs) == [0.0, 5.0]


def test_tolerance_is_inclusive():
    pairs, fps, fns = match_points([[107.0, 100.0]], [[100.0, 100.0]], 7)
    assert len(pairs) == 1


def test_misplaced_prediction_is_one_fp_and_one_fn():
    s = score_image(np.array([[120.0, 100.0]]), np.array([[100.0, 100.0]]), 7, 1.0)
    assert (s.tp, s.fp, s.fn) == (0, 1, 1)


def test_several_wrong_predictions_are_several_fps_and_one_fn():
    s = score_image(
        np.array([[120.0, 100.0], [80.0, 100.0], [100, 140]]), np.array([[100.0, 100.0]]), 7, 1.0
    )
    assert (s.tp, s.fp, s.fn) == (0, 3, 1)


def test_two_predictions_on_one_label_give_one_tp_one_fp():
    s = score_image(np.array([[101.0, 100.0], [98.0, 100.0]]), np.array([[100.0, 100.0]]), 7, 1.0)
    assert (s.tp, s.fp, s.fn) == (1, 1, 0)
    assert s.errors == [1.0]


def test_missing_prediction_is_a_false_negative():
    s = score_image(np.zeros((0, 2)), np.array([[1.0, 1.0], [50.0, 50.0]]), 7, 1.0)
    assert (s.tp, s.fp, s.fn) == (0, 0, 2)


def test_matching_is_one_to_one_nearest_first():
    labels = np.array([[0.0, 0.0], [10.0, 0.0]])
    preds = np.array([[5.5, 0.0], [9.0, 0.0]])  # the second is nearer to label 1
    pairs, fps, fns = match_points(preds, labels, 7)
    assert {(i, j) for i, j, _ in pairs} == {(1, 1), (0, 0)}


def test_rows_aggregate_like_the_paper():
    labels = np.array([[0.0, 0.0], [100.0, 0.0]])
    scores = [
        score_image(labels + 1, labels, 7, 5.0),  # 2 TP
        score_image(np.array([[0.0, 0.0]]), labels, 7, 6.0),  # 1 TP, 1 FN
        score_image(np.array([[0.0, 0.0], [150.0, 0.0]]), labels, 7, 7.0),  # 1 TP, 1 FP, 1 FN
    ]
    row = score_rows("m", scores, ["a", "b", "c"])
    assert (row.tp, row.fp, row.fn) == (4, 1, 2)
    assert row.precision == 4 / 5 and row.recall == 4 / 6
    assert row.images_all_correct == 1 / 3
    assert row.failures == ["b", "c"]
    assert row.time_ms_median == 6.0
    np.testing.assert_allclose(row.mean_error_px, (np.sqrt(2) * 2 + 0 + 0) / 4)


def test_misses_under_overexposure_are_counted_and_reported():
    from fgam.evaluate import format_table

    labels = np.array([[0.0, 0.0], [100.0, 0.0]])
    over = np.array([False, True])
    scores = [
        score_image(np.array([[0.0, 0.0]]), labels, 7, 5.0, over),  # misses the glared label
        score_image(np.array([[100.0, 0.0]]), labels, 7, 5.0, over),  # misses the clear one
    ]
    assert (scores[0].overexposed, scores[0].fn_overexposed) == (1, 1)
    assert (scores[1].overexposed, scores[1].fn_overexposed) == (1, 0)
    row = score_rows("FGAM", scores, ["a", "b"])
    assert (row.overexposed_labels, row.fn_overexposed, row.fn) == (2, 1, 2)
    table = format_table([row])
    assert "2 of 4 labelled points lie under an overexposed patch" in table
    assert "1 of FGAM's 2 misses are among them" in table
    clear = score_rows("FGAM", [score_image(labels, labels, 7, 5.0)], ["a"])
    assert "overexposed" not in format_table([clear])


def test_wrong_candidates_are_those_beyond_the_tolerance_and_the_closest_is_reported():
    from fgam.evaluate import format_table, wrong_candidate_logits
    from fgam.types import JudgedCandidate

    labels = np.array([[0.0, 0.0], [100.0, 0.0]])
    cands = [
        JudgedCandidate(0, 7.0, 0.0, 0.9, 0, 5.0),  # on a label (7 px: inclusive)
        JudgedCandidate(0, 0.0, 8.0, 0.8, 0, -1.5),  # 8 px off
        JudgedCandidate(1, 150.0, 0.0, 0.7, 1, 0.25),  # 50 px off
        JudgedCandidate(1, 300.0, 0.0, 0.9, 1, None),  # out of the network's reach
    ]
    assert wrong_candidate_logits(cands, labels, 7.0) == [-1.5, 0.25]
    assert wrong_candidate_logits(cands[:1], np.zeros((0, 2)), 7.0) == [5.0]  # no label
    scores = [score_image(labels, labels, 7, 5.0), score_image(labels, labels, 7, 5.0)]
    scores[0].wrong_logits = [-1.5, 0.25]
    scores[1].wrong_logits = [-3.0]
    row = score_rows("FGAM", scores, ["a", "b"], threshold=2.4)
    assert (row.wrong_candidates, row.top_wrong_logit, row.threshold) == (3, 0.25, 2.4)
    assert "judged 3 wrong candidates" in format_table([row])
    assert "0.25, lies 2.15 below its threshold 2.40" in format_table([row])
    row.top_wrong_logit = 3.0
    assert "3.00, lies 0.60 above its threshold" in format_table([row])
    # each against the threshold it had to exceed: the one nearest its own is reported
    scores[0].wrong_thresholds = [-1.0, 4.0]
    scores[1].wrong_thresholds = [2.4]
    row = score_rows("FGAM", scores, ["a", "b"], threshold=2.4)
    assert (row.top_wrong_logit, row.threshold) == (-1.5, -1.0)
    assert "closest to being accepted, at logit -1.50, lies 0.50 below its threshold -1.00" in (
        format_table([row])
    )
    # The wrong candidates above their own ROI's threshold, and what stopped them.
    from fgam.evaluate import stopped_candidates

    cands += [
        JudgedCandidate(1, 100.0, 7.5, 0.7, 1, 2.7, 2.4, ("glare_shift",)),  # 7.5 px off
        JudgedCandidate(1, 180.0, 0.0, 0.7, 1, 2.7, 3.4, ()),  # under a fill ROI's threshold
        JudgedCandidate(1, 0.0, 7.0, 0.7, 1, 2.9, 2.4, ()),  # right: 7 px from a label
    ]
    stopped = stopped_candidates(cands, labels, 7.0)
    assert len(stopped) == 1 and stopped[0]["checks"] == ["glare_shift"]
    assert stopped[0]["distance_px"] == pytest.approx(7.5)
    assert stopped[0]["gap"] == pytest.approx(0.3)
    scores[1].stopped = [{"image": "b", **stopped[0]}]
    row = score_rows("FGAM", scores, ["a", "b"], threshold=2.4)
    assert row.stopped == scores[1].stopped
    assert (
        "1 of them lies above the threshold of its ROI, so that only the other safeguards "
        "stop it: b (7.5 px off, 0.30 above): glare_shift."
    ) in format_table([row])
    row.stopped = row.stopped * 2
    assert "2 of them lie above the threshold of their ROI" in format_table([row])
    assert stopped_candidates(cands[:1], np.zeros((0, 2)), 7.0) == []  # no threshold
    # A model without an accept rule says nothing of it.
    assert "accept rule" not in format_table([score_rows("FGAM", scores, ["a", "b"])])


def test_precision_and_recall_without_points_or_labels_are_undefined_not_zero():
    from fgam.evaluate import format_table

    none = np.zeros((0, 2))
    row = score_rows("FGAM", [score_image(none, none, 7, 5.0)], ["empty.png"])
    assert (row.tp, row.fp, row.fn) == (0, 0, 0)
    assert np.isnan(row.precision) and np.isnan(row.recall) and np.isnan(row.mean_error_px)
    assert "| FGAM | 0 | 0 | 0 | - | - | - | - | 1.000 | 5.0 |" in format_table([row])
    found_none = score_rows("FGAM", [score_image(none, np.array([[1.0, 1.0]]), 7, 5.0)], ["a"])
    assert np.isnan(found_none.precision) and found_none.recall == 0.0
