"""Anchor boxes by k-means on the training boxes with the distance ``1 - IoU``.

Boxes are compared by shape only (as if they shared a centre), as in YOLOv2/v3.
"""

from __future__ import annotations

import numpy as np

from fgam.errors import InvalidArgument

__all__ = ["iou_wh", "kmeans_anchors", "split_anchors"]


def iou_wh(wh: np.ndarray, anchors: np.ndarray) -> np.ndarray:
    """IoU of every box with every anchor when centred together.

    Parameters
    ----------
    wh : ndarray, shape (n, 2)
        Box widths and heights.
    anchors : ndarray, shape (k, 2)

    Returns
    -------
    ndarray, shape (n, k)
    """
    wh = np.asarray(wh, np.float64)[:, None, :]
    an = np.asarray(anchors, np.float64)[None, :, :]
    inter = np.minimum(wh[..., 0], an[..., 0]) * np.minimum(wh[..., 1], an[..., 1])
    union = wh[..., 0] * wh[..., 1] + an[..., 0] * an[..., 1] - inter
    return inter / np.maximum(union, 1e-12)


def kmeans_anchors(wh: np.ndarray, k: int, seed: int = 0, iterations: int = 300) -> np.ndarray:
    """Cluster box shapes into `k` anchors with the distance ``1 - IoU``.

    Centres start at `k` distinct boxes drawn with k-means++ weighting; each cluster's
    centre is the median of its members. With fewer distinct shapes than `k`, the
    missing anchors are copies scaled by small factors so the list is always `k` long.

    Parameters
    ----------
    wh : ndarray, shape (n, 2)
        Positive box widths and heights (any unit; the anchors come out in it).
    k : int
        Number of anchors.
    seed : int
        Seeds the initial centres.

    Returns
    -------
    ndarray, shape (k, 2)
        Anchors ``(w, h)`` sorted by area, smallest first.

    Raises
    ------
    ValueError
        No boxes, a non-positive size, or ``k < 1``.
    """
    wh = np.asarray(wh, np.float64).reshape(-1, 2)
    if k < 1:
        raise InvalidArgument(f"k must be >= 1, got {k}")
    if wh.shape[0] == 0:
        raise InvalidArgument("k-means anchors need at least one box")
    if not np.all(np.isfinite(wh)) or np.any(wh <= 0):
        raise InvalidArgument("box widths and heights must be positive and finite")
    rng = np.random.default_rng(seed)
    distinct = np.unique(wh, axis=0)
    kk = min(k, distinct.shape[0])
    centres = [distinct[rng.integers(distinct.shape[0])]]
    while len(centres) < kk:
        d = 1.0 - iou_wh(distinct, np.array(centres)).max(axis=1)
        p = d**2
        if p.sum() <= 0:
            break
        centres.append(distinct[rng.choice(distinct.shape[0], p=p / p.sum())])
    centres = np.array(centres)
    assign = np.full(wh.shape[0], -1)
    for _ in range(iterations):
        new = np.argmax(iou_wh(wh, centres), axis=1)
        if np.array_equal(new, assign):
            break
        assign = new
        for j in range(centres.shape[0]):
            members = wh[assign == j]
            if members.size:
                centres[j] = np.median(members, axis=0)
    out = list(centres)
    scale = 0.8
    while len(out) < k:
        out.append(centres[len(out) % centres.shape[0]] * scale)
        scale *= 0.8
    anchors = np.array(out)
    return anchors[np.argsort(anchors[:, 0] * anchors[:, 1], kind="stable")]


def split_anchors(
    anchors: np.ndarray, strides: tuple[int, ...], per_head: int
) -> list[list[tuple[float, float]]]:
    """Give the largest anchors to the coarsest head, as :class:`fgam.modeldir.ModelConfig` wants.

    Parameters
    ----------
    anchors : ndarray, shape (len(strides) * per_head, 2)
        Sorted by area, smallest first.
    strides : tuple of int
        Head strides in output order.
    """
    anchors = np.asarray(anchors, np.float64)
    if anchors.shape != (len(strides) * per_head, 2):
        raise InvalidArgument(f"need {len(strides) * per_head} anchors, got {anchors.shape[0]}")
    order = np.argsort(-np.asarray(strides))  # coarsest head first
    groups = [anchors[i * per_head : (i + 1) * per_head] for i in range(len(strides))][::-1]
    heads: list[list[tuple[float, float]]] = [[] for _ in strides]
    for rank, head in enumerate(order):
        heads[head] = [(float(w), float(h)) for w, h in groups[rank]]
    return heads
