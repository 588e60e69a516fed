"""k-means anchors with the IoU distance."""

from __future__ import annotations

import numpy as np
import pytest

from fgam.train.anchors import iou_wh, kmeans_anchors, split_anchors


def test_iou_wh_of_nested_shapes():
    iou = iou_wh(np.array([[10.0, 10.0]]), np.array([[10.0, 10.0], [5.0, 10.0], [20.0, 20.0]]))
    np.testing.assert_allclose(iou, [[1.0, 0.5, 0.25]])


def test_kmeans_recovers_three_clusters_sorted_by_area():
    rng = np.random.default_rng(0)
    centres = np.array([[10.0, 30.0], [25.0, 25.0], [60.0, 40.0]])
    wh = np.concatenate([c * rng.uniform(0.95, 1.05, (40, 2)) for c in centres])
    anchors = kmeans_anchors(wh, 3, seed=1)
    np.testing.assert_allclose(anchors, centres, rtol=0.05)


def test_kmeans_is_repeatable_and_fills_k_from_few_shapes():
    wh = np.array([[20.0, 20.0], [20.0, 20.0], [30.0, 25.0]])
    a = kmeans_anchors(wh, 6, seed=3)
    assert a.shape == (6, 2)
    assert np.all(np.diff(a.prod(axis=1)) >= 0)
    np.testing.assert_array_equal(a, kmeans_anchors(wh, 6, seed=3))


@pytest.mark.parametrize(
    ("wh", "k", "match"),
    [(np.zeros((0, 2)), 3, "at least one box"), (np.array([[1.0, -1.0]]), 1, "positive"),
     (np.array([[1.0, 1.0]]), 0, "k must")],
)  # fmt: skip
def test_kmeans_rejects_bad_input(wh, k, match):
    with pytest.raises(ValueError, match=match):
        kmeans_anchors(wh, k)


def test_split_gives_large_anchors_to_the_coarse_head():
    anchors = np.array([[1.0, 1], [2, 2], [3, 3], [4, 4], [5, 5], [6, 6]])
    heads = split_anchors(anchors, (8, 4), 3)
    assert heads[0] == [(4.0, 4.0), (5.0, 5.0), (6.0, 6.0)]
    assert heads[1] == [(1.0, 1.0), (2.0, 2.0), (3.0, 3.0)]
    assert split_anchors(anchors, (4, 8), 3)[1] == heads[0]
    with pytest.raises(ValueError, match="need 6 anchors"):
        split_anchors(anchors[:5], (8, 4), 3)
