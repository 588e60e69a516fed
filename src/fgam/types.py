"""The runtime's plain types and their geometry (NumPy only).

Every stage of the pipeline speaks in these: the model's configuration
(:class:`ModelConfig`, :class:`Safeguards`), the detector's :class:`ROI`, the
:func:`search_window` the matcher searches in, and the :class:`Result` of an image. They
hold no file format (that is :mod:`fgam.modeldir`) and import nothing of fgam's, so any
module may import them without pulling onnxruntime, OpenCV or the compiled matcher in.

Coordinates follow OpenCV: ``x`` = column, ``y`` = row, pixel centres at integers.
Boxes and windows are ``(x0, y0, x1, y1)``; a window's ``x1, y1`` are exclusive. A
template of shape ``(h, w)`` placed with its top-left pixel at ``(u, v)`` has its centre
at ``(u + (w - 1) / 2, v + (h - 1) / 2)`` (:func:`patch_origin` is the inverse).
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field, fields, is_dataclass
from typing import Any

import numpy as np

__all__ = [
    "FORMAT_VERSION",
    "camera_mismatch",
    "is_finite_number",
    "is_real_number",
    "MAX_SEARCH_MARGIN",
    "ONNX_NAME",
    "Window",
    "ModelConfig",
    "Safeguards",
    "ROI",
    "Point",
    "Rejection",
    "JudgedCandidate",
    "Result",
    "box_iou",
    "centre_range",
    "clip_window",
    "largest_shape",
    "patch_box",
    "patch_origin",
    "search_window",
]

#: The model-directory format that :class:`ModelConfig` describes.
FORMAT_VERSION = 8
#: The attention network's file name in a model directory.
ONNX_NAME = "model.onnx"

#: ``(x0, y0, x1, y1)`` in whole pixels, ``x1, y1`` exclusive.
Window = tuple[int, int, int, int]

#: Largest search margin (px) around a box centre: a window beyond it is most of an image.
MAX_SEARCH_MARGIN = 1000

#: Pixels a search window keeps beyond the template's reach, for pooling and the
#: sub-pixel fit around the peak.
WINDOW_SPARE = 2


def search_window(
    centre: tuple[float, float],
    radius: float,
    template_shape: tuple[int, int],
    box: tuple[float, float, float, float] | None = None,
) -> Window:
    """Where the matcher searches for a template centre at most `radius` px from `centre`.

    Parameters
    ----------
    centre : (x, y)
        Where the template centre is expected.
    radius : float
        How far (px, along each axis) the template centre may lie from `centre`.
    template_shape : (int, int)
        The largest ``(height, width)`` of the templates that will be tried.
    box : (x0, y0, x1, y1), optional
        A box the window must also hold (the union of the two is returned).

    Returns
    -------
    (x0, y0, x1, y1) : int
        The window, with :data:`WINDOW_SPARE` px to spare on every side; x1, y1
        exclusive. Not clipped to the image (see :func:`clip_window`).

    Examples
    --------
    >>> search_window((50.0, 40.0), 5, (11, 21))
    (33, 28, 68, 53)
    >>> search_window((50.0, 40.0), 5, (11, 21), box=(20.0, 30.0, 60.0, 50.0))
    (20, 28, 68, 53)
    """
    th, tw = template_shape
    cx, cy = centre
    rx = radius + (tw - 1) / 2 + WINDOW_SPARE
    ry = radius + (th - 1) / 2 + WINDOW_SPARE
    x0, y0, x1, y1 = cx - rx, cy - ry, cx + rx, cy + ry
    if box is not None:
        x0, y0 = min(box[0], x0), min(box[1], y0)
        x1, y1 = max(box[2], x1), max(box[3], y1)
    return (
        int(np.floor(x0)),
        int(np.floor(y0)),
        int(np.ceil(x1)) + 1,
        int(np.ceil(y1)) + 1,
    )


def largest_shape(templates: Sequence[np.ndarray]) -> tuple[int, int]:
    """The largest ``(height, width)`` over `templates`: what a search window must hold.

    Examples
    --------
    >>> largest_shape([np.zeros((40, 30)), np.zeros((30, 40))])
    (40, 40)
    """
    return (max(t.shape[0] for t in templates), max(t.shape[1] for t in templates))


def clip_window(window: Window, image_shape: tuple[int, ...]) -> Window:
    """`window` cut to an image of ``(height, width, ...)`` `image_shape`.

    Every corner is moved into the image, so a window wholly outside it becomes empty
    (``x0 == x1`` or ``y0 == y1``), never a slice that wraps around.

    Examples
    --------
    >>> clip_window((-3, 5, 40, 90), (64, 32))
    (0, 5, 32, 64)
    >>> clip_window((-30, 5, -10, 9), (64, 32))
    (0, 5, 0, 9)
    """
    h, w = int(image_shape[0]), int(image_shape[1])
    x0, y0, x1, y1 = window
    return (
        min(max(x0, 0), w),
        min(max(y0, 0), h),
        min(max(x1, 0), w),
        min(max(y1, 0), h),
    )


def centre_range(
    window: Window, template_shape: tuple[int, int], pool: int
) -> tuple[float, float, float, float]:
    """The template centres a window can report: ``(lo_x, lo_y, hi_x, hi_y)``, inclusive.

    A template of `template_shape` fits in `window` with its centre from ``lo`` to
    ``hi``; average pooling over ``pool x pool`` positions moves a reported peak by up to
    ``(pool - 1) / 2`` further in.

    Examples
    --------
    >>> centre_range((0, 0, 40, 30), (11, 21), 2)
    (10.5, 5.5, 28.5, 23.5)
    """
    th, tw = template_shape
    wx0, wy0, wx1, wy1 = window
    shift = (pool - 1) / 2
    return (
        wx0 + (tw - 1) / 2 + shift,
        wy0 + (th - 1) / 2 + shift,
        wx1 - 1 - (tw - 1) / 2 - shift,
        wy1 - 1 - (th - 1) / 2 - shift,
    )


def patch_origin(point: tuple[float, float], shape: tuple[int, int]) -> tuple[float, float]:
    """Top-left ``(x, y)`` of a `shape` ``(h, w)`` patch whose centre is `point`.

    Examples
    --------
    >>> patch_origin((20.0, 10.0), (5, 4))
    (18.5, 8.0)
    """
    h, w = shape
    return (point[0] - (w - 1) / 2, point[1] - (h - 1) / 2)


def patch_box(
    point: tuple[float, float],
    shape: tuple[int, int],
    *,
    bilinear: bool = False,
    image_shape: tuple[int, ...] | None = None,
) -> Window:
    """The pixels of a `shape` ``(h, w)`` patch centred on `point`, as a window.

    Parameters
    ----------
    point : (x, y)
        The patch centre.
    shape : (int, int)
        ``(h, w)`` of the patch.
    bilinear : bool
        False: the ``h x w`` pixels nearest to the patch (its origin rounded). True: every
        pixel a bilinear cut of the patch reads (its origin floored, one more row and
        column), as :func:`fgam.templates.cut_patch` samples it.
    image_shape : (int, int), optional
        Clip the window to an image of this ``(height, width)``.

    Examples
    --------
    >>> patch_box((20.0, 10.0), (5, 4)), patch_box((20.0, 10.0), (5, 4), bilinear=True)
    ((18, 8, 22, 13), (18, 8, 23, 14))
    >>> patch_box((0.0, 10.0), (5, 4), image_shape=(12, 40))
    (0, 8, 2, 12)
    """
    h, w = shape
    ox, oy = patch_origin(point, shape)
    if bilinear:
        x0, y0 = int(np.floor(ox)), int(np.floor(oy))
        window = (x0, y0, x0 + w + 1, y0 + h + 1)
    else:
        x0, y0 = int(round(ox)), int(round(oy))
        window = (x0, y0, x0 + w, y0 + h)
    return window if image_shape is None else clip_window(window, image_shape)


def box_iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Intersection over union of every box of `a` with every box of `b`.

    Parameters
    ----------
    a, b : ndarray, shape (n, 4) and (m, 4)
        Boxes ``(x0, y0, x1, y1)``; an inverted box has no area.

    Returns
    -------
    ndarray, shape (n, m)

    Examples
    --------
    >>> box_iou(np.array([[0.0, 0, 10, 10]]), np.array([[5.0, 0, 15, 10], [20, 20, 30, 30]]))
    array([[0.33333333, 0.        ]])
    """
    a = np.asarray(a, dtype=np.float64).reshape(-1, 4)
    b = np.asarray(b, dtype=np.float64).reshape(-1, 4)
    lt = np.maximum(a[:, None, :2], b[None, :, :2])
    rb = np.minimum(a[:, None, 2:], b[None, :, 2:])
    inter = np.clip(rb - lt, 0, None).prod(axis=-1)
    area_a = np.clip(a[:, 2:] - a[:, :2], 0, None).prod(axis=-1)
    area_b = np.clip(b[:, 2:] - b[:, :2], 0, None).prod(axis=-1)
    return inter / np.maximum(area_a[:, None] + area_b[None, :] - inter, 1e-12)


@dataclass
class Safeguards:
    """Thresholds, fitted on the training data, that turn doubtful points into alarms.

    Attributes
    ----------
    ncc_floor : float
        A point whose pooled NCC score is below this is rejected.
    offset_mean : tuple of float
        Mean of ``((x - cx) / w, (y - cy) / h)`` over the training labels: where the
        point sits in its box, in box units.
    offset_radius : float
        Largest accepted distance, in box units, of a point's offset from
        `offset_mean` (the training spread with a margin).
    ambiguity_ratio : float
        A second NCC peak (farther than `exclusion_px` from the first) scoring at least
        this fraction of the first makes the point ambiguous.
    exclusion_px : float
        Radius around the peak that the second peak must lie outside of.
    saturation_level : int
        Grey level counted as overexposed (clipped).
    saturation_fraction : float
        Without `mask_clipped`: largest accepted fraction of clipped pixels under the
        matched template.
    mask_clipped : bool
        Match on the unclipped pixels only (masked NCC, :func:`fgam.matcher.locate`'s
        ``mask_level``); a point is then judged by what is left: `min_valid_share` of its
        template patch unclipped, carrying `min_structure_share` of the template's variance.
    min_valid_share, min_structure_share : float
        The exposure rule with `mask_clipped` (stated, not fitted).
    refine_max_step : float or None
        Longest sub-pixel refinement step in px that is trusted (None: no bound): 1.5
        times the longest step :func:`fgam.refine.fit_refiner` saw on held-out tips.
        Beyond it the step is not taken, and the NCC peak is the point judged.
    """

    ncc_floor: float = 0.5
    offset_mean: tuple[float, float] = (0.0, 0.0)
    offset_radius: float = 0.5
    ambiguity_ratio: float = 0.95
    exclusion_px: float = 10.0
    saturation_level: int = 250
    saturation_fraction: float = 0.5
    refine_max_step: float | None = None
    mask_clipped: bool = False
    min_valid_share: float = 0.2
    min_structure_share: float = 0.2

    @property
    def mask_level(self) -> int | None:
        """The matcher's ``mask_level``: the clip level when matching masks, else None."""
        return int(self.saturation_level) if self.mask_clipped else None


@dataclass
class ModelConfig:
    """Everything the runtime needs besides the ONNX file and the templates.

    Sizes are ``(height, width)``; anchors are ``(width, height)`` in network-input pixels,
    one list of anchors per head in the order of `strides`. :mod:`fgam.modeldir` reads,
    checks and writes it as ``fgam.json``.

    The detector's ROIs are those at or above `confidence` (the paper's 0.85), after NMS at
    `nms_iou`, at most `k`. When fewer than `k` reach it and `fill_confidence` is set, the
    next-best ROIs down to `fill_confidence` are searched too, up to `k` in all, in a scene
    with no ROI at `confidence` as well: a tip the detector is unsure of (a washed-out one)
    still gets its chance, and its point must pass the same safeguards and accept rule,
    which was fitted on the candidates of boxes down to a lower confidence still
    (:data:`fgam.train.acceptance.NEGATIVE_CONFIDENCE`), and clear the rule's threshold by
    up to :data:`fgam.verify.FILL_MARGIN` more, the whole of it at `fill_confidence` and
    less the closer to `confidence` (:func:`fgam.verify.fill_margin`). None (models
    written before it, models without an accept rule): no fill.

    A point whose template patch is at least `glare_check` clipped (pixels at
    ``safeguards.saturation_level`` or above) is matched again within `glare_radius` px
    against the template with as much of its brightest part flattened
    (:mod:`fgam.glare`): it is turned down unless it lies within `glare_agree` px of that
    peak and, where `glare_floor` is set, the peak's score reaches it. None (models
    written before it, models that mask clipped pixels): no such check. `glare_floor`
    None (models ``fgam train`` writes now): no floor, the accept rule weighing that
    template's NCC at the point (``glare_ncc``); models of formats 5 and 6 hold the NCC
    floor there.

    `bit_depth` is the camera depth of the training set's 16-bit images (10, 12, 14 or 16,
    the smallest that holds the most bits they use): 16-bit images are read at it, a value
    beyond it clipped (:func:`fgam.imageio.to_uint8`), so that the camera's grey levels
    keep the gain the model learned them at. None (8-bit training images, models written
    before it): each 16-bit image at its own.
    """

    arch: str
    input_size: tuple[int, int]
    strides: tuple[int, ...]
    anchors: list[list[tuple[float, float]]]
    templates: list[str]
    image_size: tuple[int, int] = (1024, 1280)
    num_classes: int = 1
    width: float = 1.0
    confidence: float = 0.85
    fill_confidence: float | None = None
    nms_iou: float = 0.5
    k: int = 2
    keypoints: int = 0
    template_size: tuple[int, int] = (40, 30)
    pool: int = 2
    search_margin: int = 20
    preselect: int = 0
    glare_check: float | None = None
    glare_radius: int = 8
    glare_agree: float = 3.5
    glare_floor: float | None = None
    bit_depth: int | None = None
    safeguards: Safeguards = field(default_factory=Safeguards)
    training: dict[str, Any] = field(default_factory=dict)
    scores: dict[str, Any] = field(default_factory=dict)
    format_version: int = FORMAT_VERSION
    model: str = ONNX_NAME
    refiner: str | None = None
    verifier: dict[str, Any] | None = None
    context: str | None = None

    @property
    def roi_confidence(self) -> float:
        """The lowest confidence of an ROI the localizer searches: `fill_confidence` or
        `confidence`."""
        return self.confidence if self.fill_confidence is None else self.fill_confidence

    def to_json(self) -> str:
        """The configuration as indented JSON."""
        return json.dumps(asdict(self), indent=2, sort_keys=False) + "\n"


@dataclass(frozen=True)
class ROI:
    """A region of interest found by the detector, in full-image pixels.

    Attributes
    ----------
    box : (x0, y0, x1, y1)
        Corners in full-image pixel coordinates (not clipped to the image).
    confidence : float
        Objectness times class probability, in [0, 1].
    point : (x, y) or None
        Where the network puts the box's point of interest (full-image pixels), when the
        model predicts one.
    """

    box: tuple[float, float, float, float]
    confidence: float
    point: tuple[float, float] | None = None

    @property
    def center(self) -> tuple[float, float]:
        """Box centre ``(x, y)``."""
        x0, y0, x1, y1 = self.box
        return (0.5 * (x0 + x1), 0.5 * (y0 + y1))

    def search_window(
        self, margin: float, template_shape: tuple[int, int], point_radius: float | None = None
    ) -> Window:
        """Where the matcher searches this ROI: around the network's point, or the widened box.

        Parameters
        ----------
        margin : float
            Search radius around the box centre, in px (when there is no network point).
        template_shape : (int, int)
            Largest ``(height, width)`` of the templates that will be tried.
        point_radius : float, optional
            With a network point: the template's centre may move this far from it, and
            the window is that neighbourhood alone.

        Returns
        -------
        (x0, y0, x1, y1) : int
            :func:`search_window` around the network's point with `point_radius`; without
            a network point (or `point_radius`), the union of the box and the centre's
            neighbourhood of `margin`.

        Examples
        --------
        >>> roi = ROI((40.0, 30.0, 60.0, 50.0), 0.9, point=(52.0, 41.0))
        >>> roi.search_window(20, (11, 21)), roi.search_window(20, (11, 21), point_radius=4)
        ((18, 13, 83, 68), (36, 30, 69, 53))
        """
        if self.point is not None and point_radius is not None:
            return search_window(self.point, point_radius, template_shape)
        return search_window(self.center, margin, template_shape, box=self.box)


@dataclass(frozen=True)
class Point:
    """One localized point of interest.

    Attributes
    ----------
    x, y : float
        Full-image pixel coordinates (x = column, y = row, pixel centres at integers),
        after the model's sub-pixel refiner when it has one.
    score : float
        Pooled NCC score of the template at its peak.
    box : (x0, y0, x1, y1)
        The detector's ROI in full-image pixels.
    confidence : float
        The detector's confidence for the ROI.
    template : int
        Index of the template (tip orientation) that matched.
    """

    x: float
    y: float
    score: float
    box: tuple[float, float, float, float]
    confidence: float
    template: int


@dataclass(frozen=True)
class Rejection:
    """A candidate point that a safeguard turned down, kept for diagnosis and drawing.

    One per ROI that gives no point. With an accept rule, where none of the ROI's
    candidates passes, it is the one the rule scores highest (the likeliest tip), with the
    reasons it was turned down for; where two pass, the first, with
    ``("candidates_disagree",)``.

    Attributes
    ----------
    box : (x0, y0, x1, y1)
        The ROI's box.
    confidence : float
        The detector's confidence in it.
    x, y : float
        The candidate point (full-image pixels; NaN where the ROI could not be searched).
    score : float
        Its pooled NCC score.
    reasons : tuple of str
        Keys of :data:`fgam.safeguards.REASONS`.
    """

    box: tuple[float, float, float, float]
    confidence: float
    x: float
    y: float
    score: float
    reasons: tuple[str, ...]


@dataclass(frozen=True)
class JudgedCandidate:
    """One of the matcher's candidates in an ROI, with the accept rule's logit (a diagnosis).

    :meth:`fgam.Localizer.inspect` gives every one the rule judges, with what the
    safeguards' other checks say of it (`checks`).

    Attributes
    ----------
    roi : int
        Index of its ROI in ``Result.rois`` of the same image.
    x, y : float
        Full-image pixel coordinates of the point it would give: after the sub-pixel
        refiner, or the NCC peak where the refiner's step is longer than it trusts
        (``Safeguards.refine_max_step``).
    score : float
        Pooled NCC score at the matcher's peak.
    template : int
        Index of the template that matched.
    logit : float or None
        The accept rule's logit; the rule accepts above `threshold`. None where the model
        has no accept rule or the peak lies beyond the reach of the network's point (never
        accepted).
    threshold : float or None
        The logit it had to exceed: ``Localizer.verifier.threshold``, and in an ROI below
        ``ModelConfig.confidence`` the margin :func:`fgam.verify.fill_margin` more (None
        without an accept rule).
    checks : tuple of str or None
        The keys of :data:`fgam.safeguards.REASONS` for which the safeguards besides the
        rule turn it down (empty: they let it past); None where they did not judge it
        (no accept rule, or beyond the network's reach).
    """

    roi: int
    x: float
    y: float
    score: float
    template: int
    logit: float | None
    threshold: float | None = None
    checks: tuple[str, ...] | None = None


@dataclass(frozen=True)
class Result:
    """The outcome of localizing one image.

    Attributes
    ----------
    points : tuple of Point
        Accepted points, ordered along the axis on which they spread most: left to right
        when their x-range is at least their y-range, else top to bottom.
    ok : bool
        True when exactly ``k`` points were accepted.
    alarm : str or None
        Why not, when not ok (one line for a person); None when ok.
    rejected : tuple of Rejection
        Candidates turned down by a safeguard.
    rois : tuple of ROI
        The detector's ROIs searched: after NMS, at most k, down to
        ``ModelConfig.roi_confidence``, highest confidence first.
    timings_ms : dict
        Milliseconds per stage: ``read``, ``attention`` (resize, normalise, network),
        ``decode`` (heads, NMS), ``match`` (the NCC search), ``refine`` (the sub-pixel
        refiner on the candidates within reach), ``verify`` (the accept rule and the
        safeguards) and ``total``.
    image_size : (int, int)
        ``(height, width)`` of the image.
    k : int
        Number of points expected.
    """

    points: tuple[Point, ...]
    ok: bool
    alarm: str | None
    rejected: tuple[Rejection, ...]
    rois: tuple[ROI, ...]
    timings_ms: dict[str, float]
    image_size: tuple[int, int]
    k: int

    def to_dict(self) -> dict[str, Any]:
        """The result as plain JSON-compatible types (NaN and infinities become None).

        The keys are the fields', in their order, as :func:`dataclasses.asdict` gives them
        (read field by field: ``asdict`` deep-copies every value first).
        """
        return _strict(self)

    def to_json(self, **kwargs: Any) -> str:
        """The result as a JSON string (keyword arguments go to :func:`json.dumps`)."""
        return json.dumps(self.to_dict(), allow_nan=False, **kwargs)


def is_real_number(value: Any) -> bool:
    """True for an int or float (NumPy's too, NaN and infinities included) that is not a
    bool."""
    return isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(
        value, (bool, np.bool_)
    )


def is_finite_number(value: Any) -> bool:
    """True for a finite :func:`is_real_number`: a number as a JSON file or a caller must
    give it."""
    return is_real_number(value) and math.isfinite(value)


def _strict(value: Any) -> Any:
    """`value` as plain JSON types (dataclasses as dicts of their fields, tuples as lists),
    with every non-finite float replaced by None, for strict JSON."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: _strict(v) for k, v in value.items()}
    if is_dataclass(value) and not isinstance(value, type):
        return {f.name: _strict(getattr(value, f.name)) for f in fields(value)}
    if isinstance(value, (list, tuple)):
        return [_strict(v) for v in value]
    return value


def camera_mismatch(shape: tuple[int, ...], image_size: tuple[int, int]) -> str | None:
    """A warning when an image is not of the size the model was trained on, else None.

    The network sees every image resized to its input and the templates match at the
    image's own scale, so another camera, or this one set to another resolution, gives
    squeezed or rescaled tips: alarms, at best.
    """
    h, w = int(shape[0]), int(shape[1])
    if (h, w) == tuple(image_size):
        return None
    return (
        f"the image is {h}x{w}, the model was trained on {image_size[0]}x{image_size[1]} "
        "images: expect alarms (train a model on this camera's images)"
    )
