"""The YOLO loss: zero for the ideal output, positive otherwise, and differentiable."""

from __future__ import annotations

import math

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from fgam.train.loss import YoloLoss  # noqa: E402

ANCHORS = [[(40.0, 40.0), (50.0, 50.0), (60.0, 60.0)], [(10.0, 10.0), (20.0, 20.0), (30.0, 30.0)]]
STRIDES = (8, 4)
SIZE = (64, 80)


def _logit(p):
    return math.log(p / (1 - p))


def _ideal(box):
    """Raw outputs that the loss should score (almost) zero for one box of 20 x 20."""
    outs = [torch.full((1, 18, SIZE[0] // s, SIZE[1] // s), -20.0) for s in STRIDES]
    cx, cy = (box[0] + box[2]) / 2, (box[1] + box[3]) / 2
    col, row = int(cx // 4), int(cy // 4)
    a = 1  # 20 x 20 matches anchor (20, 20) of the stride-4 head
    v = outs[1][0, a * 6 : a * 6 + 6, row, col]
    v[0], v[1] = _logit(cx / 4 - col), _logit(cy / 4 - row)
    v[2], v[3] = 0.0, 0.0
    v[4], v[5] = 20.0, 20.0
    return outs


def test_ideal_output_has_no_loss_and_others_do():
    box = np.array([[31.0, 21.0, 51.0, 41.0]])
    loss_fn = YoloLoss(ANCHORS, STRIDES)
    loss, parts = loss_fn(tuple(_ideal(box[0])), [box])
    assert float(loss) < 1e-6
    assert parts.total == pytest.approx(parts.coord + parts.conf + parts.cls, abs=1e-9)
    # the same object predicted by the wrong cell: a missed object and a false one
    outs = _ideal(box[0])
    outs[1] = torch.roll(outs[1], shifts=3, dims=3)
    loss2, parts2 = loss_fn(tuple(outs), [box])
    assert parts2.conf > 0.9 and parts2.cls > 0.9 and parts2.coord > 0
    assert float(loss2) > 1.0


def test_background_term_uses_lambda_noobj():
    outs = tuple(torch.zeros(2, 18, SIZE[0] // s, SIZE[1] // s) for s in STRIDES)
    n_pred = sum(3 * (SIZE[0] // s) * (SIZE[1] // s) for s in STRIDES)
    for lam in (0.5, 1.0):
        loss, parts = YoloLoss(ANCHORS, STRIDES, lambda_noobj=lam)(outs, [np.zeros((0, 4))] * 2)
        assert parts.conf == pytest.approx(lam * n_pred * 0.25, rel=1e-5)
        assert parts.coord == 0 and parts.cls == 0


def test_overlapping_unassigned_prediction_is_ignored():
    box = np.array([[31.0, 21.0, 51.0, 41.0]])
    outs = _ideal(box[0])
    # anchor 2 (30 x 30) of the same cell overlaps the box with IoU 0.44 if shrunk: make it
    # predict the box itself (IoU 1) with high confidence: ignored, not background
    cx, cy = 41.0, 31.0
    col, row = int(cx // 4), int(cy // 4)
    v = outs[1][0, 12:18, row, col]
    v[0], v[1] = _logit(cx / 4 - col), _logit(cy / 4 - row)
    v[2] = v[3] = math.log(20 / 30)
    v[4] = 20.0
    loss, _ = YoloLoss(ANCHORS, STRIDES, ignore_iou=0.5)(tuple(outs), [box])
    assert float(loss) < 1e-6
    loss, _ = YoloLoss(ANCHORS, STRIDES, ignore_iou=1.01)(tuple(outs), [box])
    assert float(loss) == pytest.approx(0.5, rel=1e-4)


def test_gradient_descent_reduces_the_loss():
    torch.manual_seed(0)
    params = [torch.zeros(1, 18, SIZE[0] // s, SIZE[1] // s, requires_grad=True) for s in STRIDES]
    box = [np.array([[31.0, 21.0, 51.0, 41.0], [5.0, 5.0, 55.0, 55.0]])]
    loss_fn = YoloLoss(ANCHORS, STRIDES)
    opt = torch.optim.Adam(params, lr=0.1)
    first = None
    for _ in range(30):
        loss, _ = loss_fn(tuple(params), box)
        first = float(loss.detach()) if first is None else first
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert float(loss.detach()) < 0.1 * first


def test_keypoint_term_is_zero_at_the_label_and_grows_with_the_error():
    box = np.array([[31.0, 21.0, 51.0, 41.0]])
    point = np.array([[43.0, 28.5]])
    nv = 8
    outs = [torch.full((1, 3 * nv, SIZE[0] // s, SIZE[1] // s), -20.0) for s in STRIDES]
    cx, cy = (box[0, 0] + box[0, 2]) / 2, (box[0, 1] + box[0, 3]) / 2
    col, row = int(cx // 4), int(cy // 4)
    a = 1
    v = outs[1][0, a * nv : a * nv + nv, row, col]
    v[0], v[1] = _logit(cx / 4 - col), _logit(cy / 4 - row)
    v[2], v[3], v[4], v[5] = 0.0, 0.0, 20.0, 20.0
    v[6], v[7] = point[0, 0] / 4 - col, point[0, 1] / 4 - row
    loss_fn = YoloLoss(ANCHORS, STRIDES, keypoints=1, lambda_point=2.0)
    loss, parts = loss_fn(tuple(outs), [box], points=[point])
    assert float(loss) < 1e-6 and parts.point < 1e-9
    v[6] += 0.5  # half a cell off in x: lambda_point * 0.25
    loss, parts = loss_fn(tuple(outs), [box], points=[point])
    assert parts.point == pytest.approx(2.0 * 0.25, rel=1e-5)
    assert parts.total == pytest.approx(parts.coord + parts.conf + parts.cls + parts.point)
    with pytest.raises(ValueError, match="needs the points"):
        loss_fn(tuple(outs), [box])


def test_mismatched_anchor_lists_raise():
    with pytest.raises(ValueError, match="one list per stride"):
        YoloLoss(ANCHORS[:1], STRIDES)


def test_darknet_gradient_keeps_the_value_and_drops_the_sigmoid_derivative():
    outs = [torch.zeros(1, 18, SIZE[0] // s, SIZE[1] // s) for s in STRIDES]
    outs[1][0, 4, 0, 0] = 3.0  # a confident false positive of anchor 0
    values, grads = {}, {}
    for mode in ("squared", "darknet"):
        o = [t.clone().requires_grad_(True) for t in outs]
        loss, _ = YoloLoss(ANCHORS, STRIDES, lambda_noobj=1.0, gradient=mode)(
            tuple(o), [np.zeros((0, 4))]
        )
        loss.backward()
        values[mode] = float(loss.detach())
        grads[mode] = float(o[1].grad[0, 4, 0, 0])
    assert values["squared"] == pytest.approx(values["darknet"], rel=1e-6)
    s = 1 / (1 + math.exp(-3.0))
    assert grads["squared"] == pytest.approx(2 * s * s * (1 - s), rel=1e-5)
    assert grads["darknet"] == pytest.approx(2 * s, rel=1e-5)
    with pytest.raises(ValueError, match="gradient"):
        YoloLoss(ANCHORS, STRIDES, gradient="l1")


def test_assign_iou_adds_positives_for_similar_anchors():
    box = [np.array([[31.0, 21.0, 51.0, 41.0]])]  # 20 x 20: IoU 1 with (20, 20), 0.44 with 30
    outs = tuple(torch.zeros(1, 18, SIZE[0] // s, SIZE[1] // s) for s in STRIDES)
    one = YoloLoss(ANCHORS, STRIDES, assign_iou=1.0)(outs, box)[1]
    two = YoloLoss(ANCHORS, STRIDES, assign_iou=0.4)(outs, box)[1]
    # (10, 10) has IoU 0.25, (30, 30) 0.44: one more positive with the 0.4 threshold
    assert two.cls == pytest.approx(2 * one.cls)
