"""Training samples: images resized once to the network input, and mini-batches of them.

The resize is the runtime's (:func:`fgam.attention.preprocess`: area averaging, then
``I / 255``), so the network trains on what it will see. Images are cached in memory as
uint8 at the network input size (100 images of 256 x 320 are 8 MB).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np
import torch

from fgam.train.augment import AugmentParams, augment

__all__ = ["Sample", "make_sample", "samples_from_dataset", "make_batch"]


@dataclass
class Sample:
    """One image at network-input size with its labels in network-input pixels.

    Attributes
    ----------
    image : ndarray, uint8 (H, W)
    boxes : ndarray, float64 (n, 4)
        ``(x0, y0, x1, y1)``.
    points : ndarray, float64 (n, 2)
        ``(x, y)``.
    image_id : int
    """

    image: np.ndarray
    boxes: np.ndarray
    points: np.ndarray
    image_id: int = -1


def make_sample(
    gray: np.ndarray,
    boxes_xywh: np.ndarray,
    points: np.ndarray,
    input_size: tuple[int, int],
    image_id: int = -1,
) -> Sample:
    """Resize a full-resolution image and scale its COCO boxes ``[x, y, w, h]`` and points."""
    h, w = input_size
    ih, iw = gray.shape
    small = gray if gray.shape == (h, w) else cv2.resize(gray, (w, h), interpolation=cv2.INTER_AREA)
    sx, sy = w / iw, h / ih
    b = np.asarray(boxes_xywh, np.float64).reshape(-1, 4)
    boxes = np.stack([b[:, 0], b[:, 1], b[:, 0] + b[:, 2], b[:, 1] + b[:, 3]], axis=1)
    boxes *= np.array([sx, sy, sx, sy])
    pts = np.asarray(points, np.float64).reshape(-1, 2)
    # pixel centres: full-res x maps to (x + 0.5) * s - 0.5
    pts = (pts + 0.5) * np.array([sx, sy]) - 0.5
    return Sample(np.ascontiguousarray(small, np.uint8), boxes, pts, image_id)


def samples_from_dataset(dataset, input_size: tuple[int, int], records=None) -> list[Sample]:
    """Samples of `records` (default all images) of a :class:`fgam.dataset.Dataset`."""
    out = []
    for rec in dataset.images if records is None else records:
        gray = dataset.read(rec)
        boxes = np.array([a.bbox for a in rec.annotations], np.float64).reshape(-1, 4)
        points = dataset.points(rec)
        out.append(make_sample(gray, boxes, points, input_size, rec.id))
    return out


def make_batch(
    samples: Sequence[Sample],
    rng: np.random.Generator | None = None,
    params: AugmentParams | None = None,
    crop: tuple[int, int] | None = None,
) -> tuple[torch.Tensor, list[np.ndarray], list[np.ndarray]]:
    """Stack samples into a ``(B, 1, H, W)`` float tensor in [0, 1], their boxes and points.

    With `rng`, each image is augmented (and cropped when `crop` is given); without it
    the images go in as they are. Points move with their boxes (one per box).
    """
    images, boxes, points = [], [], []
    for s in samples:
        img, b, p = s.image.astype(np.float32), s.boxes, s.points
        if rng is not None:
            img, b, p = augment(img, b, p, rng, params, crop=crop)
        images.append(img * (1.0 / 255.0))
        boxes.append(b)
        points.append(p)
    x = torch.from_numpy(np.ascontiguousarray(np.stack(images)[:, None], np.float32))
    return x, boxes, points
