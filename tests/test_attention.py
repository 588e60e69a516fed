import numpy as np
import pytest

from fgam.attention import ROI, decode_heads, nms, physical_cores, preprocess


def _head(grid, anchors, cells, nv=6):
    """A raw head output with strong objects at the given (anchor, row, col, tx, ty, tw, th)."""
    gh, gw = grid
    out = np.full((len(anchors), nv, gh, gw), -12.0, dtype=np.float32)
    for a, r, c, tx, ty, tw, th in cells:
        out[a, :, r, c] = [tx, ty, tw, th, 8.0, 8.0]
    return out.reshape(1, len(anchors) * nv, gh, gw)


def test_decode_places_boxes_as_documented():
    anchors = [[(10.0, 20.0), (30.0, 30.0), (40.0, 12.0)]]
    out = _head((4, 5), anchors[0], [(1, 2, 3, 0.0, 0.0, np.log(2.0), 0.0)])
    boxes, scores, points = decode_heads([out], (8,), anchors, 1, 0.85)
    assert boxes.shape == (1, 4)
    # cx = (sigmoid(0) + col) * stride, w = anchor_w * exp(tw)
    cx, cy, w, h = (0.5 + 3) * 8, (0.5 + 2) * 8, 60.0, 30.0
    np.testing.assert_allclose(boxes[0], [cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2])
    expected = (1 / (1 + np.exp(-8.0))) ** 2
    np.testing.assert_allclose(scores, [expected])
    assert np.isnan(points).all()  # a model without keypoints predicts none


def test_decode_places_keypoints_as_documented():
    anchors = [[(10.0, 20.0), (30.0, 30.0), (40.0, 12.0)]]
    gh, gw, nv = 4, 5, 8
    out = np.full((3, nv, gh, gw), -12.0, dtype=np.float32)
    out[1, :, 2, 3] = [0.0, 0.0, 0.0, 0.0, 8.0, 8.0, 0.25, -0.5]
    boxes, _, points = decode_heads(
        [out.reshape(1, 3 * nv, gh, gw)], (8,), anchors, 1, 0.85, keypoints=1
    )
    # x = (col + kx) * stride, y = (row + ky) * stride
    np.testing.assert_allclose(points, [[(3 + 0.25) * 8, (2 - 0.5) * 8]])
    with pytest.raises(Exception, match="does not match"):
        decode_heads([out.reshape(1, 3 * nv, gh, gw)], (8,), anchors, 1, 0.85)


def test_decode_drops_low_confidence_and_reads_all_heads():
    anchors = [[(10.0, 10.0)] * 3, [(5.0, 5.0)] * 3]
    h8 = _head((4, 4), anchors[0], [(0, 0, 0, 0, 0, 0, 0)])
    h4 = _head((8, 8), anchors[1], [(2, 7, 7, 0, 0, 0, 0)])
    h4_weak = h4.copy().reshape(3, 6, 8, 8)
    h4_weak[2, 4, 7, 7] = 1.0  # sigmoid(1) = 0.73 < 0.85
    boxes, _, _ = decode_heads([h8, h4_weak.reshape(1, 18, 8, 8)], (8, 4), anchors, 1, 0.85)
    assert len(boxes) == 1
    boxes, _, _ = decode_heads([h8, h4], (8, 4), anchors, 1, 0.85)
    assert len(boxes) == 2


def test_decode_rejects_wrong_channel_count():
    from fgam.errors import InvalidModel

    with pytest.raises(InvalidModel, match="does not match"):
        decode_heads([np.zeros((1, 17, 2, 2), np.float32)], (8,), [[(1, 1)] * 3], 1, 0.5)


def test_nms_keeps_best_of_overlapping_boxes():
    boxes = np.array([[0, 0, 10, 10], [1, 1, 11, 11], [50, 50, 60, 60], [0, 0, 10, 9.0]])
    scores = np.array([0.9, 0.95, 0.8, 0.5])
    keep = nms(boxes, scores, 0.5)
    assert keep.tolist() == [1, 2]
    # Nothing overlaps above IoU 0.99 except the near-identical pair.
    assert sorted(nms(boxes, scores, 0.99).tolist()) == [0, 1, 2, 3]


@pytest.mark.parametrize("limit", [2, None])  # box by box, and whole arrays at a time
def test_nms_drops_a_box_whose_point_another_kept_box_has(limit):
    # Two loose boxes on one tip (IoU 0.47, below the threshold) and one on another tip.
    boxes = np.array([[0, 0, 80, 80], [20, 20, 100, 100], [300, 0, 380, 80.0]])
    scores = np.array([0.9, 0.8, 0.7])
    points = np.array([[50.0, 50.0], [53.0, 54.0], [340.0, 40.0]])
    assert nms(boxes, scores, 0.5, limit=limit).tolist()[:2] == [0, 1]
    keep = nms(boxes, scores, 0.5, limit=limit, points=points, point_distance=15.0)
    assert keep.tolist() == [0, 2]
    # 5 px apart is two tips for a distance of 5; a box without a point, by its IoU alone.
    assert nms(boxes, scores, 0.5, limit, points, 5.0).tolist() == [0, 1, 2][: limit or 3]
    points[1] = np.nan
    assert nms(boxes, scores, 0.5, limit, points, 15.0).tolist() == [0, 1, 2][: limit or 3]


def test_preprocess_resizes_and_normalises():
    img = np.full((100, 125), 255, np.uint8)
    img[:50] = 0
    x = preprocess(img, (40, 50))
    assert x.shape == (1, 1, 40, 50) and x.dtype == np.float32
    assert x.min() == 0.0 and x.max() == 1.0


def test_search_window_lets_the_template_move_around_the_centre():
    roi = ROI(box=(100.0, 200.0, 140.0, 230.0), confidence=0.9)
    x0, y0, x1, y1 = roi.search_window(20, (40, 30))
    cx, cy = roi.center
    # the template centre can reach cx +- 20 and cy +- 20
    assert x0 + 14.5 <= cx - 20 and x1 - 1 - 14.5 >= cx + 20
    assert y0 + 19.5 <= cy - 20 and y1 - 1 - 19.5 >= cy + 20
    # and the window still holds the whole box
    assert x0 <= 100 and y0 <= 200 and x1 >= 140 and y1 >= 230


def test_search_window_centres_on_the_network_point():
    roi = ROI(box=(100.0, 200.0, 180.0, 290.0), confidence=0.9, point=(150.3, 240.8))
    x0, y0, x1, y1 = roi.search_window(20, (40, 30), point_radius=6.0)
    px, py = roi.point
    # the template centre reaches point +- 6 with 2 px to spare, and no farther than 10 px
    assert x0 + 14.5 <= px - 6 - 2 and x1 - 1 - 14.5 >= px + 6 + 2
    assert y0 + 19.5 <= py - 6 - 2 and y1 - 1 - 19.5 >= py + 6 + 2
    assert x1 - x0 <= 30 + 2 * 10 and y1 - y0 <= 40 + 2 * 10
    # without a radius, or without a point, the box rule holds
    assert roi.search_window(20, (40, 30)) == ROI(roi.box, 0.9).search_window(20, (40, 30))


def test_physical_cores_is_positive():
    assert physical_cores() >= 1


@pytest.mark.parametrize("n", [60, 100])  # box by box, and whole arrays at a time
def test_nms_limit_gives_the_first_of_the_full_result(n):
    rng = np.random.default_rng(n)
    xy = rng.uniform(0, 100, (n, 2))
    boxes = np.concatenate([xy, xy + rng.uniform(5, 30, (n, 2))], axis=1)
    boxes[:4] = boxes[4]  # ties of IoU 1
    scores = rng.uniform(0.5, 1.0, n)
    points = xy + rng.uniform(0, 5, (n, 2))
    for threshold in (0.0, 0.3, 0.9):
        for distance in (0.0, 8.0):
            full = nms(boxes, scores, threshold, points=points, point_distance=distance)
            assert len(full) > 3
            kept = points[full]
            gaps = np.hypot(*(kept[:, None] - kept[None]).transpose(2, 0, 1))
            assert (gaps[np.triu_indices(len(full), 1)] >= distance).all()
            for limit in (0, 1, 3, len(full), len(full) + 5):
                part = nms(boxes, scores, threshold, limit, points, distance)
                assert part.tolist() == full[:limit].tolist()
