"""The attention stage: run the ONNX detector and turn its heads into ROIs."""

from __future__ import annotations

import math
import os
from pathlib import Path

import cv2
import numpy as np
import onnxruntime as ort

from fgam.errors import InvalidArgument, InvalidModel
from fgam.matcher import MAX_AREA_FACTOR, area_downscale
from fgam.types import ROI, ModelConfig, box_iou

__all__ = [
    "ROI",
    "AttentionModel",
    "cpu_cores",
    "decode_heads",
    "nms",
    "physical_cores",
    "preprocess",
]

#: Most onnxruntime threads a session may be given (more only slows it down).
MAX_THREADS = 256

_OPT_LEVELS = {
    "disable": ort.GraphOptimizationLevel.ORT_DISABLE_ALL,
    "basic": ort.GraphOptimizationLevel.ORT_ENABLE_BASIC,
    "extended": ort.GraphOptimizationLevel.ORT_ENABLE_EXTENDED,
    "all": ort.GraphOptimizationLevel.ORT_ENABLE_ALL,
}


def cpu_cores() -> dict[int, tuple[str, str]]:
    """The CPUs this process may run on, each with the physical core it belongs to.

    Returns ``{cpu: (package id, core id)}``; CPUs that share a core (SMT siblings) share a
    key. Where the topology cannot be read, every CPU is a core of its own.
    """
    try:
        allowed = sorted(os.sched_getaffinity(0))
    except AttributeError:
        allowed = list(range(os.cpu_count() or 1))
    cores = {}
    try:
        for cpu in allowed:
            base = Path(f"/sys/devices/system/cpu/cpu{cpu}/topology")
            cores[cpu] = (
                (base / "physical_package_id").read_text().strip(),
                (base / "core_id").read_text().strip(),
            )
    except OSError:
        return {cpu: ("", str(cpu)) for cpu in allowed}
    return cores


def physical_cores() -> int:
    """Number of physical CPU cores available to this process (logical count if unknown)."""
    return max(1, len(set(cpu_cores().values())))


def preprocess(gray: np.ndarray, input_size: tuple[int, int]) -> np.ndarray:
    """Resize a uint8 gray image to the network input and min-max normalise it.

    Returns a float32 ``(1, 1, H, W)`` tensor with the paper's eq. (14), ``I / 255``
    (fixed bounds 0 and 255), after an area-averaging resize (``cv2.INTER_AREA``). Where the
    image sides are integer multiples of the input's (not both twice), the kernel
    :func:`fgam.matcher.area_downscale` gives the same bits in one pass.
    """
    h, w = input_size
    fy, fx = divmod(gray.shape[0], h), divmod(gray.shape[1], w)
    if (
        gray.dtype == np.uint8
        and fy[1] == 0
        and fx[1] == 0
        and fy[0] * fx[0] > 1
        and (fy[0], fx[0]) != (2, 2)
        and fy[0] * fx[0] <= MAX_AREA_FACTOR
    ):
        return area_downscale(gray, fy[0], fx[0])[None, None]
    if gray.shape != (h, w):
        gray = cv2.resize(gray, (w, h), interpolation=cv2.INTER_AREA)
    x = gray.astype(np.float32)
    x *= 1.0 / 255.0
    return x[None, None]


def decode_heads(
    outputs: list[np.ndarray],
    strides: tuple[int, ...],
    anchors: list[list[tuple[float, float]]],
    num_classes: int,
    min_confidence: float,
    keypoints: int = 0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Decode raw head outputs into boxes, confidences and points in network-input pixels.

    Parameters
    ----------
    outputs : list of ndarray
        One ``(1, A * (5 + C + 2 K), gh, gw)`` array per head (layout in
        :mod:`fgam.modeldir`).
    strides, anchors, num_classes, keypoints
        As in :class:`~fgam.modeldir.ModelConfig`.
    min_confidence : float
        Boxes below this confidence are dropped.

    Returns
    -------
    boxes : ndarray, shape (n, 4)
        ``(x0, y0, x1, y1)`` float64.
    scores : ndarray, shape (n,)
        Best class confidence of each box.
    points : ndarray, shape (n, 2)
        Each box's point ``(x, y)``; NaN when the model predicts none.
    """
    nv = 5 + num_classes + 2 * keypoints
    # sigmoid(t_obj) >= conf is necessary for sigmoid(t_obj) * sigmoid(t_cls) >= conf.
    c = min(max(min_confidence, 1e-6), 1 - 1e-6)
    obj_logit_min = np.log(c / (1 - c))
    # The cells past the objectness test of every head, then one pass of arithmetic over all.
    values, cells, scale = [], [], []
    for out, stride, head_anchors in zip(outputs, strides, anchors, strict=True):
        n_anchor = len(head_anchors)
        if out.ndim != 4 or out.shape[1] != n_anchor * nv:
            raise InvalidModel(
                f"head output of shape {out.shape} does not match {n_anchor} anchors x {nv} values"
            )
        t = out[0].reshape(n_anchor, nv, out.shape[2], out.shape[3])
        passed = t[:, 4] >= obj_logit_min
        # (np.nonzero on the 3-D mask takes ten times as long.)
        a_idx, rows, cols = np.unravel_index(np.flatnonzero(passed), passed.shape)
        if a_idx.size == 0:
            continue
        values.append(t[a_idx, :, rows, cols])
        anc = np.asarray(head_anchors, dtype=np.float64)[a_idx]
        cells.append(np.stack([cols, rows], axis=1))
        scale.append(np.column_stack([np.full(a_idx.size, float(stride)), anc]))
    if not values:
        return np.zeros((0, 4)), np.zeros(0), np.zeros((0, 2))
    v = np.concatenate(values).astype(np.float64)  # (n, nv)
    sig = 1.0 / (1.0 + np.exp(-v))
    score = sig[:, 4] * sig[:, 5 : 5 + num_classes].max(axis=1)
    keep = score >= min_confidence
    if not keep.all():
        v, sig, score = v[keep], sig[keep], score[keep]
    cr = np.concatenate(cells)[keep]  # (col, row)
    sa = np.concatenate(scale)[keep]  # (stride, anchor w, anchor h)
    cols, rows, stride = cr[:, 0], cr[:, 1], sa[:, 0]
    cx = (sig[:, 0] + cols) * stride
    cy = (sig[:, 1] + rows) * stride
    bw = sa[:, 1] * np.exp(np.minimum(v[:, 2], 10.0))
    bh = sa[:, 2] * np.exp(np.minimum(v[:, 3], 10.0))
    boxes = np.stack([cx - bw / 2, cy - bh / 2, cx + bw / 2, cy + bh / 2], axis=1)
    if keypoints:
        k0 = 5 + num_classes
        points = np.stack([(cols + v[:, k0]) * stride, (rows + v[:, k0 + 1]) * stride], axis=1)
    else:
        points = np.full((len(score), 2), np.nan)
    return boxes, score, points


def nms(
    boxes: np.ndarray,
    scores: np.ndarray,
    iou_threshold: float,
    limit: int | None = None,
    points: np.ndarray | None = None,
    point_distance: float = 0.0,
) -> np.ndarray:
    """Greedy non-maximum suppression (section IV-A of the paper).

    Returns the indices of the kept boxes, highest score first. A box is discarded when
    its IoU with an already kept box is above `iou_threshold`. With `points` (one
    ``(x, y)`` per box, NaN for a box without one) it is also discarded when its point
    lies closer than `point_distance` to a kept box's point: two loose boxes on one tip
    overlap less than the IoU threshold, and would take two of the `limit` places. With
    `limit`, the search stops after that many: the first `limit` of the full result.
    """
    order = np.argsort(-scores, kind="stable")
    pts = None
    if points is not None and point_distance > 0:
        pts = np.asarray(points, dtype=np.float64)
    if limit is not None and len(order) <= _SCAN_NMS_BOXES:
        return _nms_scan(
            np.asarray(boxes, dtype=np.float64), order, iou_threshold, limit, pts, point_distance
        )
    keep = []
    while order.size and (limit is None or len(keep) < limit):
        i = order[0]
        keep.append(i)
        rest = order[1:]
        drop = box_iou(boxes[i : i + 1], boxes[rest])[0] > iou_threshold
        if pts is not None:
            # NaN points compare False: a box without a point is kept by its IoU alone.
            drop |= np.hypot(*(pts[rest] - pts[i]).T) < point_distance
        order = rest[~drop]
    return np.asarray(keep, dtype=np.int64)


#: Most boxes :func:`nms` with a limit scans one by one (beyond, whole arrays at a time).
_SCAN_NMS_BOXES = 64


def _nms_scan(
    boxes: np.ndarray,
    order: np.ndarray,
    iou_threshold: float,
    limit: int,
    points: np.ndarray | None = None,
    point_distance: float = 0.0,
) -> np.ndarray:
    """:func:`nms` with a limit, box by box in score order in Python floats: a box is kept if
    its IoU with every box kept before is at most the threshold (and its point, given
    `points`, at least `point_distance` from theirs), until `limit` are kept. The IoU is
    :func:`fgam.types.box_iou`'s arithmetic, so the same boxes are kept."""
    rows = boxes.tolist()
    where = points.tolist() if points is not None else None
    kept: list[tuple[float, float, float, float, float]] = []
    kept_points: list[tuple[float, float]] = []
    keep = []
    for i in order.tolist():
        if len(keep) >= limit:
            break
        x0, y0, x1, y1 = rows[i]
        area = max(x1 - x0, 0.0) * max(y1 - y0, 0.0)
        for kx0, ky0, kx1, ky1, karea in kept:
            inter = max(min(kx1, x1) - max(kx0, x0), 0.0) * max(min(ky1, y1) - max(ky0, y0), 0.0)
            if inter / max(karea + area - inter, 1e-12) > iou_threshold:
                break
        else:
            if where is not None:
                px, py = where[i]
                if any(math.hypot(px - qx, py - qy) < point_distance for qx, qy in kept_points):
                    continue
                kept_points.append((px, py))
            keep.append(i)
            kept.append((x0, y0, x1, y1, area))
    return np.asarray(keep, dtype=np.int64)


class AttentionModel:
    """The ONNX detector of a model directory, with one onnxruntime session.

    Parameters
    ----------
    onnx_path : path
        The ``model.onnx`` file.
    config : ModelConfig
        Input size, strides, anchors and thresholds.
    threads : int, optional
        Intra-op threads of the session, 1 to :data:`MAX_THREADS` (default: the
        physical cores).
    optimization : {"all", "extended", "basic", "disable"}
        onnxruntime graph optimisation level.

    Notes
    -----
    ``InferenceSession.run`` is thread-safe, so one model may serve several threads.
    """

    def __init__(
        self,
        onnx_path: str | os.PathLike,
        config: ModelConfig,
        threads: int | None = None,
        optimization: str = "all",
    ):
        if optimization not in _OPT_LEVELS:
            raise InvalidArgument(
                f"optimization must be one of {sorted(_OPT_LEVELS)}, got {optimization!r}"
            )
        if threads is not None and (
            isinstance(threads, bool)
            or not isinstance(threads, (int, np.integer))
            or not 1 <= threads <= MAX_THREADS
        ):
            raise InvalidArgument(
                f"threads must be an integer from 1 to {MAX_THREADS}, got {threads!r}"
            )
        self.config = config
        opts = ort.SessionOptions()
        opts.graph_optimization_level = _OPT_LEVELS[optimization]
        opts.intra_op_num_threads = threads or physical_cores()
        opts.inter_op_num_threads = 1
        opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        opts.log_severity_level = 3
        try:
            # The file's bytes, not its name: onnxruntime cannot take every name the file
            # system allows (one that is not valid UTF-8, say).
            self.session = ort.InferenceSession(
                Path(onnx_path).read_bytes(), sess_options=opts, providers=["CPUExecutionProvider"]
            )
        except OSError as exc:
            raise InvalidModel(f"{onnx_path} cannot be read: {exc.strerror or exc}") from exc
        except Exception as exc:  # onnxruntime raises its own untyped errors
            raise InvalidModel(f"{onnx_path} could not be loaded by onnxruntime: {exc}") from exc
        inputs = self.session.get_inputs()
        h, w = config.input_size
        if len(inputs) != 1 or list(inputs[0].shape) != [1, 1, h, w]:
            raise InvalidModel(
                f"{onnx_path} takes {[i.shape for i in inputs]}, "
                f"expected one input [1, 1, {h}, {w}]"
            )
        if len(self.session.get_outputs()) != len(config.strides):
            raise InvalidModel(
                f"{onnx_path} has {len(self.session.get_outputs())} outputs, "
                f"expected one per stride {config.strides}"
            )
        # Where the file states its outputs' shapes, they must fit the configuration now,
        # not at the first image.
        nv = 5 + config.num_classes + 2 * config.keypoints
        heads = zip(self.session.get_outputs(), config.strides, config.anchors, strict=True)
        for out, stride, head_anchors in heads:
            expected = [1, len(head_anchors) * nv, h // stride, w // stride]
            shape = list(out.shape)
            if len(shape) != 4 or any(
                isinstance(d, int) and d != e for d, e in zip(shape, expected, strict=True)
            ):
                raise InvalidModel(
                    f"{onnx_path}: output {out.name} has shape {shape}, the configuration asks "
                    f"{expected} ({len(head_anchors)} anchors x {nv} values at stride {stride})"
                )
        self._input_name = inputs[0].name

    def forward(self, tensor: np.ndarray) -> list[np.ndarray]:
        """Run the network on a preprocessed ``(1, 1, H, W)`` tensor; raw head outputs."""
        return self.session.run(None, {self._input_name: tensor})

    def detect(
        self,
        gray: np.ndarray,
        confidence: float | None = None,
        k: int | None = None,
        nms_iou: float | None = None,
    ) -> list[ROI]:
        """Find ROIs in a full-resolution uint8 gray image.

        Boxes with confidence below `confidence` are dropped, the rest go through NMS at
        `nms_iou`, and at most `k` are kept, highest confidence first (defaults from the
        model configuration: 0.85, 0.5 and 2 in the paper).
        """
        cfg = self.config
        conf = cfg.confidence if confidence is None else confidence
        k = cfg.k if k is None else k
        iou = cfg.nms_iou if nms_iou is None else nms_iou
        outputs = self.forward(preprocess(gray, cfg.input_size))
        return self.rois_from_outputs(outputs, gray.shape, conf, k, iou)

    def rois_from_outputs(
        self,
        outputs: list[np.ndarray],
        image_shape: tuple[int, ...],
        confidence: float,
        k: int | None,
        nms_iou: float,
        point_distance: float = 0.0,
    ) -> list[ROI]:
        """Decode, threshold, NMS and scale head outputs to full-image ROIs.

        A box whose network point lies closer than `point_distance` (full-image px) to
        that of a box kept before is discarded with the boxes NMS discards (see
        :func:`nms`).
        """
        cfg = self.config
        boxes, scores, points = decode_heads(
            outputs, cfg.strides, cfg.anchors, cfg.num_classes, confidence, cfg.keypoints
        )
        if boxes.shape[0] == 0:
            return []
        sy = image_shape[0] / cfg.input_size[0]
        sx = image_shape[1] / cfg.input_size[1]
        scale = np.array([sx, sy, sx, sy])
        # pixel centres: network-input x maps to (x + 0.5) / s_in - 0.5 at full resolution
        full_points = (points + 0.5) * np.array([sx, sy]) - 0.5
        keep = nms(
            boxes, scores, nms_iou, limit=k, points=full_points, point_distance=point_distance
        )
        full = full_points[keep].tolist()
        return [
            ROI(
                box=tuple(box),
                confidence=conf,
                point=None if math.isnan(pt[0]) else (pt[0], pt[1]),
            )
            for box, conf, pt in zip(
                (boxes[keep] * scale).tolist(), scores[keep].tolist(), full, strict=True
            )
        ]
