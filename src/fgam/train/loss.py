"""The YOLO loss of the paper, eqs. (4)-(7): classification, coordinates, confidence.

Every ground-truth box is assigned to the anchor (over all heads) whose shape fits it
best by IoU, and optionally to every anchor fitting it by at least ``assign_iou``, in the
grid cell holding its centre. For each such prediction the loss has

* coordinates (eq. 6): ``lambda_coord`` times the squared errors of the centre offsets in
  the cell, ``sigmoid(tx), sigmoid(ty)``, and of the log size ratios ``tw, th``;
* confidence (eq. 7): ``(sigmoid(t_obj) - 1)^2``;
* classification (eq. 5): ``sum_c (sigmoid(t_c) - p(c))^2``;
* the keypoint, when the network predicts one: ``lambda_point`` times the squared errors
  of ``kx, ky`` against the labelled point in cell units, ``(x / stride - col,
  y / stride - row)`` (decoded as ``x = (col + kx) * stride``).

Every other prediction adds ``lambda_noobj * sigmoid(t_obj)^2``, except those whose decoded
box already overlaps a ground truth with IoU above ``ignore_iou`` (as in YOLOv3), which
are neither pushed up nor down. The sum is divided by the batch size. By default the
squared errors of sigmoid outputs are back-propagated as darknet does (see `gradient`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from fgam.errors import InvalidArgument
from fgam.train.anchors import iou_wh

__all__ = ["LossParts", "YoloLoss"]


@dataclass
class LossParts:
    """The loss and its terms (floats, per image)."""

    total: float
    coord: float
    conf: float
    cls: float
    point: float = 0.0


class YoloLoss:
    """Loss of a two-head YOLO network.

    Parameters
    ----------
    anchors : list of list of (w, h)
        One list per head, in network-input pixels, in the order of `strides`.
    strides : tuple of int
    num_classes : int
    lambda_coord, lambda_noobj : float
        Weights of eqs. (6) and (7).
    ignore_iou : float
        Predictions overlapping a ground truth by more than this are not counted as
        background.
    assign_iou : float
        Besides its best anchor, a ground truth is also assigned to every anchor whose
        shape IoU with it is at least this (darknet's ``iou_thresh``); 1.0 keeps the
        best anchor only, as YOLOv3.
    keypoints : int
        Points predicted per anchor (0 or 1), after the class channels.
    lambda_point : float
        Weight of the keypoint term.
    gradient : {"darknet", "squared"}
        ``"squared"`` differentiates the squared errors of sigmoid outputs as written;
        ``"darknet"`` keeps their values but back-propagates ``2 (sigmoid - target)`` to
        the logit, dropping the sigmoid's derivative as darknet's YOLO layer does, so
        confidences far from their target still learn quickly.
    """

    def __init__(
        self,
        anchors: list[list[tuple[float, float]]],
        strides: tuple[int, ...],
        num_classes: int = 1,
        lambda_coord: float = 5.0,
        lambda_noobj: float = 0.5,
        ignore_iou: float = 0.5,
        gradient: str = "darknet",
        assign_iou: float = 0.5,
        keypoints: int = 0,
        lambda_point: float = 5.0,
    ):
        if keypoints not in (0, 1):
            raise InvalidArgument(f"keypoints must be 0 or 1, got {keypoints}")
        self.keypoints = keypoints
        self.lambda_point = lambda_point
        if gradient not in ("squared", "darknet"):
            raise InvalidArgument(f"gradient must be 'squared' or 'darknet', got {gradient!r}")
        self.gradient = gradient
        if len(anchors) != len(strides):
            raise InvalidArgument("anchors must hold one list per stride")
        self.anchors = [np.asarray(a, np.float64).reshape(-1, 2) for a in anchors]
        self.strides = tuple(strides)
        self.num_classes = num_classes
        self.lambda_coord = lambda_coord
        self.lambda_noobj = lambda_noobj
        self.ignore_iou = ignore_iou
        self.assign_iou = assign_iou
        self._all = np.concatenate(self.anchors)
        self._head_of = np.concatenate([np.full(len(a), i) for i, a in enumerate(self.anchors)])
        self._index_in = np.concatenate([np.arange(len(a)) for a in self.anchors])

    def __call__(
        self,
        outputs: tuple[torch.Tensor, ...],
        boxes: list[np.ndarray],
        labels: list[np.ndarray] | None = None,
        points: list[np.ndarray] | None = None,
    ) -> tuple[torch.Tensor, LossParts]:
        """Loss of a batch.

        Parameters
        ----------
        outputs : tuple of Tensor
            Raw head outputs ``(B, A * (5 + C + 2 K), gh, gw)``.
        boxes : list of ndarray
            Per image, ``(n, 4)`` ground truth ``(x0, y0, x1, y1)`` in input pixels.
        labels : list of ndarray, optional
            Per image, ``(n,)`` class indices (default all 0).
        points : list of ndarray, optional
            Per image, ``(n, 2)`` labelled points ``(x, y)`` in input pixels, one per box;
            required when the network predicts keypoints.

        Returns
        -------
        loss : Tensor
            Scalar, differentiable.
        parts : LossParts
        """
        nv = 5 + self.num_classes + 2 * self.keypoints
        if self.keypoints and points is None:
            raise InvalidArgument("the network predicts keypoints: the loss needs the points")
        batch = outputs[0].shape[0]
        point = outputs[0].new_zeros(())
        coord = outputs[0].new_zeros(())
        conf = outputs[0].new_zeros(())
        cls = outputs[0].new_zeros(())
        heads = []
        for out, anchors in zip(outputs, self.anchors, strict=True):
            b, _, gh, gw = out.shape
            heads.append(out.view(b, len(anchors), nv, gh, gw).permute(0, 1, 3, 4, 2))
        for h, (p, anchors, stride) in enumerate(
            zip(heads, self.anchors, self.strides, strict=True)
        ):
            obj_mask = torch.zeros(p.shape[:4], dtype=torch.bool)
            noobj = torch.ones(p.shape[:4], dtype=torch.bool)
            sel, tgt_xy, tgt_wh, tgt_cls, tgt_pt = [], [], [], [], []
            _, na, gh, gw, _ = p.shape
            with torch.no_grad():
                pred_boxes = self._decode(p, anchors, stride)
            for i in range(batch):
                gt = np.asarray(boxes[i], np.float64).reshape(-1, 4)
                if gt.shape[0] == 0:
                    continue
                lab = (
                    np.zeros(gt.shape[0], np.int64)
                    if labels is None
                    else np.asarray(labels[i], np.int64)
                )
                pts = np.asarray(points[i], np.float64).reshape(-1, 2) if self.keypoints else None
                gt_t = torch.as_tensor(gt, dtype=pred_boxes.dtype)
                ious = _box_iou(pred_boxes[i].reshape(-1, 4), gt_t).amax(dim=1)
                noobj[i] &= (ious <= self.ignore_iou).view(na, gh, gw)
                wh = np.maximum(gt[:, 2:] - gt[:, :2], 1e-3)
                shape_iou = iou_wh(wh, self._all)
                chosen = shape_iou >= self.assign_iou
                chosen[np.arange(gt.shape[0]), np.argmax(shape_iou, axis=1)] = True
                for j, k in zip(*np.nonzero(chosen & (self._head_of == h)[None, :]), strict=True):
                    a = int(self._index_in[k])
                    cx, cy = (gt[j, :2] + gt[j, 2:]) / 2 / stride
                    col = int(np.clip(np.floor(cx), 0, gw - 1))
                    row = int(np.clip(np.floor(cy), 0, gh - 1))
                    if obj_mask[i, a, row, col]:
                        continue  # two boxes in one cell and anchor: keep the first
                    obj_mask[i, a, row, col] = True
                    noobj[i, a, row, col] = False
                    sel.append((i, a, row, col))
                    tgt_xy.append((cx - col, cy - row))
                    tgt_wh.append(np.log(wh[j] / anchors[a]))
                    tgt_cls.append(int(lab[j]))
                    if pts is not None:
                        tgt_pt.append((pts[j, 0] / stride - col, pts[j, 1] / stride - row))
            conf = conf + self.lambda_noobj * self._sq(p[..., 4][noobj], 0.0).sum()
            if sel:
                idx = torch.as_tensor(sel, dtype=torch.long).T
                q = p[idx[0], idx[1], idx[2], idx[3]]
                txy = torch.as_tensor(np.array(tgt_xy), dtype=q.dtype)
                twh = torch.as_tensor(np.array(tgt_wh), dtype=q.dtype)
                coord = coord + self.lambda_coord * (
                    self._sq(q[:, :2], txy).sum() + ((q[:, 2:4] - twh) ** 2).sum()
                )
                conf = conf + self._sq(q[:, 4], 1.0).sum()
                onehot = torch.zeros(len(sel), self.num_classes, dtype=q.dtype)
                onehot[torch.arange(len(sel)), torch.as_tensor(tgt_cls)] = 1.0
                c_end = 5 + self.num_classes
                cls = cls + self._sq(q[:, 5:c_end], onehot).sum()
                if self.keypoints:
                    tpt = torch.as_tensor(np.array(tgt_pt), dtype=q.dtype)
                    point = point + self.lambda_point * ((q[:, c_end : c_end + 2] - tpt) ** 2).sum()
        total = (coord + conf + cls + point) / batch
        parts = LossParts(
            float(total.detach()),
            float(coord.detach()) / batch,
            float(conf.detach()) / batch,
            float(cls.detach()) / batch,
            float(point.detach()) / batch,
        )
        return total, parts

    def _sq(self, logit: torch.Tensor, target: torch.Tensor | float) -> torch.Tensor:
        """``(sigmoid(logit) - target)^2``, differentiated as `gradient` says."""
        s = torch.sigmoid(logit)
        value = (s - target) ** 2
        if self.gradient == "squared":
            return value
        # darknet: the same value, with gradient 2 (s - target) per logit (no sigmoid factor)
        return value.detach() + 2.0 * (s - target).detach() * (logit - logit.detach())

    @staticmethod
    def _decode(p: torch.Tensor, anchors: np.ndarray, stride: int) -> torch.Tensor:
        """Boxes ``(B, A, gh, gw, 4)`` as ``(x0, y0, x1, y1)`` from permuted head outputs."""
        _, _, gh, gw, _ = p.shape
        rows = torch.arange(gh, dtype=p.dtype).view(1, 1, gh, 1)
        cols = torch.arange(gw, dtype=p.dtype).view(1, 1, 1, gw)
        an = torch.as_tensor(anchors, dtype=p.dtype)
        cx = (torch.sigmoid(p[..., 0]) + cols) * stride
        cy = (torch.sigmoid(p[..., 1]) + rows) * stride
        w = an[:, 0].view(1, -1, 1, 1) * torch.exp(p[..., 2].clamp(max=10))
        h = an[:, 1].view(1, -1, 1, 1) * torch.exp(p[..., 3].clamp(max=10))
        return torch.stack([cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2], dim=-1)


def _box_iou(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """IoU matrix ``(n, m)`` of boxes ``(x0, y0, x1, y1)``."""
    lt = torch.maximum(a[:, None, :2], b[None, :, :2])
    rb = torch.minimum(a[:, None, 2:], b[None, :, 2:])
    inter = (rb - lt).clamp(min=0).prod(dim=-1)
    area_a = (a[:, 2:] - a[:, :2]).clamp(min=0).prod(dim=-1)
    area_b = (b[:, 2:] - b[:, :2]).clamp(min=0).prod(dim=-1)
    return inter / (area_a[:, None] + area_b[None, :] - inter).clamp(min=1e-9)
