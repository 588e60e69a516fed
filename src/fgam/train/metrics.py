"""Detection quality of a network on labelled samples, decoded as the runtime decodes."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

from fgam.attention import decode_heads, nms
from fgam.train.data import Sample, make_batch
from fgam.types import box_iou

__all__ = ["detection_scores"]


def detection_scores(
    model: torch.nn.Module,
    samples: Sequence[Sample],
    anchors: list[list[tuple[float, float]]],
    confidence: float = 0.85,
    nms_iou: float = 0.5,
    k: int = 2,
    match_iou: float = 0.5,
) -> dict[str, float]:
    """Recall and precision of the detector at the runtime's thresholds.

    A labelled box counts as found when a kept detection (confidence >= `confidence`,
    after NMS at `nms_iou`, at most `k` per image) overlaps it with IoU >= `match_iou`;
    a kept detection matching no label is a false positive.

    Returns
    -------
    dict
        ``recall``, ``precision``, ``n_boxes``, ``n_detections``, ``mean_iou`` (of the
        found boxes) and ``confidence``, ``nms_iou``, ``k`` used.
    """
    model.eval()
    cfg = model.config
    found = n_boxes = n_det = false_pos = 0
    ious = []
    with torch.no_grad():
        for s in samples:
            x, _, _ = make_batch([s])
            outs = [o.numpy() for o in model(x)]
            boxes, scores, _ = decode_heads(
                outs, cfg.strides, anchors, cfg.num_classes, confidence, cfg.keypoints
            )
            keep = nms(boxes, scores, nms_iou)[:k] if boxes.shape[0] else np.zeros(0, int)
            det = boxes[keep]
            n_boxes += s.boxes.shape[0]
            n_det += det.shape[0]
            if det.shape[0] == 0:
                continue
            if s.boxes.shape[0] == 0:
                false_pos += det.shape[0]
                continue
            m = box_iou(det, s.boxes)
            used = set()
            for d in np.argsort(-m.max(axis=1)):
                g = int(np.argmax(np.where([j in used for j in range(m.shape[1])], -1, m[d])))
                if m[d, g] >= match_iou and g not in used:
                    used.add(g)
                    ious.append(float(m[d, g]))
                else:
                    false_pos += 1
            found += len(used)
    return {
        "recall": found / n_boxes if n_boxes else 1.0,
        "precision": (n_det - false_pos) / n_det if n_det else 1.0,
        "n_boxes": n_boxes,
        "n_detections": n_det,
        "mean_iou": float(np.mean(ious)) if ious else 0.0,
        "confidence": confidence,
        "nms_iou": nms_iou,
        "k": k,
    }
