"""The tips' scale: network input, template, search and refiner sizes that follow the camera.

The paper's sizes (a 40 x 30 px template, a search 20 px around the box, refiner stages
trained on offsets of 1.5 and 0.5 px) suit tips about 32 px across in ROIs of about
100 px. A camera of another resolution, or at another distance, shows the same tips
larger or smaller: fixed sizes in pixels then see too little of a tip, or too much
around it, and the refiner's offsets no longer span NCC's errors.

The labelled boxes tell the scale: the median of their sides (the geometric mean of
width and height) over the paper's 100 px (:data:`REFERENCE_BOX`). Within a factor
:data:`SNAP` of 1 the paper's sizes are kept. Beyond it, the sizes scaled by the boxes'
scale (the template up to :data:`MAX_TEMPLATE_SCALE`) are fitted beside the paper's,
and the pair (templates, refiner) that places the training tips closer to their labels
in cross-validation over whole images is kept (:func:`choose_scale`); so boxes drawn
much tighter or looser than the tips' size suggests cannot make the matching worse
than the paper's sizes would. The comparison leaves out tips washed out beyond what the
runtime matches (:data:`fgam.train.options.PLAIN_CLIPPED_LIMIT` of the tip's patch at
the clip level): a larger template may still place them by what surrounds them, but
their points are turned down anyway.

The network input follows the camera too (:func:`network_input`): the default input
(256 x 320) sees the paper's 1024 x 1280 image at a quarter of its resolution, its
100 px ROIs 25 px across. An image of another size or aspect ratio, or with larger or
smaller boxes, is seen at the resolution that shows its ROIs at that size, in both
directions alike, so that the detector's cells, anchors and receptive field meet tips as
they were designed to.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from fgam.errors import InvalidArgument
from fgam.refine import RefinerFit, fit_refiner
from fgam.templates import OrientationTemplate, cut_patch, find_orientations
from fgam.train.options import DEFAULT_INPUT, PLAIN_CLIPPED_LIMIT
from fgam.types import Safeguards

__all__ = [
    "BASE_MARGIN",
    "BASE_STEPS",
    "BASE_TEMPLATE",
    "MAX_TEMPLATE_SCALE",
    "REFERENCE_BOX",
    "INPUT_MULTIPLE",
    "MAX_INPUT_PIXELS",
    "REFERENCE_IMAGE",
    "SNAP",
    "ScaleChoice",
    "ScaleTrial",
    "box_scale",
    "candidate_scales",
    "choose_scale",
    "network_input",
    "scaled_sizes",
]

#: The paper's template ``(height, width)`` for tips about 32 px across.
BASE_TEMPLATE = (40, 30)
#: The paper's search margin around a box, px.
BASE_MARGIN = 20
#: The refiner's training offsets per stage at the paper's scale, px.
BASE_STEPS = (1.5, 0.5)
#: The side in px of the paper's ROIs, which the base sizes suit.
REFERENCE_BOX = 100.0
#: Box scales within this factor of 1 keep the paper's sizes.
SNAP = 1.25
#: The template grows with the scale up to this factor (64 x 48 px): the refiner's ridge
#: fit costs the cube of the template's area, and so a 2x scale (80 x 60) would take about
#: 4 times as long to fit as 64 x 48 and 30 times as long as 40 x 30. The search
#: margin and refiner steps follow the scale beyond it.
MAX_TEMPLATE_SCALE = 1.6
#: Template sides are kept within these bounds (those ``fgam train`` accepts).
_SIDES = (8, 256)
#: The paper's camera image ``(height, width)``, which the default network input sees.
REFERENCE_IMAGE = (1024, 1280)
#: Sides of an automatic network input are multiples of this (so is every side the
#: ``fgam`` architecture's pooling needs).
INPUT_MULTIPLE = 32
#: An automatic network input holds about this many pixels at most (4 times the default
#: 256 x 320: 512 x 640); the attention net's time grows with its area.
MAX_INPUT_PIXELS = 4 * DEFAULT_INPUT["fgam"][0] * DEFAULT_INPUT["fgam"][1]


def box_scale(boxes: Sequence[Sequence[float]]) -> float:
    """The median side of the labelled boxes over :data:`REFERENCE_BOX`.

    Parameters
    ----------
    boxes : sequence of ``[x, y, w, h]``
        The labelled boxes (COCO ``bbox``).

    Returns
    -------
    float
        ``median(sqrt(w * h)) / REFERENCE_BOX``.

    Raises
    ------
    ValueError
        If there is no box.

    Examples
    --------
    >>> box_scale([[0, 0, 160, 160], [5, 5, 200, 128], [9, 9, 90, 110]])
    1.6
    """
    sides = [math.sqrt(float(b[2]) * float(b[3])) for b in boxes]
    if not sides:
        raise InvalidArgument("no labelled box to take the scale from")
    return float(np.median(sides)) / REFERENCE_BOX


def network_input(
    image_size: Sequence[int], scale: float, default: Sequence[int] = DEFAULT_INPUT["fgam"]
) -> tuple[int, int]:
    """The network input that shows an image's ROIs as `default` shows the paper's.

    `default` sees the :data:`REFERENCE_IMAGE` at ``default / REFERENCE_IMAGE`` of its
    resolution (a quarter). An image whose boxes are `scale` times :data:`REFERENCE_BOX`
    is seen at that resolution over `scale`, in both directions: the same ROI size at the
    input, and the image's own aspect ratio. Each side is rounded to a multiple of
    :data:`INPUT_MULTIPLE` (at least one); an input beyond :data:`MAX_INPUT_PIXELS` is
    first shrunk to it, so that a wide field of view with small tips stays affordable
    (its ROIs then smaller at the input than the default's).

    Parameters
    ----------
    image_size : (int, int)
        ``(height, width)`` of the camera's images.
    scale : float
        :func:`box_scale` of the labelled boxes.
    default : (int, int)
        The architecture's input for the paper's camera.

    Returns
    -------
    (int, int)
        ``(height, width)`` of the network input.

    Examples
    --------
    >>> network_input((1024, 1280), 1.03)
    (256, 320)
    >>> network_input((1080, 1920), 1.0)
    (256, 480)
    >>> network_input((1638, 2048), 1.65)
    (256, 320)
    >>> network_input((2048, 2448), 0.8)
    (512, 640)
    """
    if scale <= 0 or not math.isfinite(scale):
        raise InvalidArgument(f"the boxes' scale must be a positive number, got {scale}")
    resolution = default[1] / REFERENCE_IMAGE[1] / scale
    h, w = image_size[0] * resolution, image_size[1] * resolution
    if h * w > MAX_INPUT_PIXELS:
        shrink = math.sqrt(MAX_INPUT_PIXELS / (h * w))
        h, w = h * shrink, w * shrink
    m = INPUT_MULTIPLE
    return (max(m, int(round(h / m)) * m), max(m, int(round(w / m)) * m))


def scaled_sizes(scale: float) -> tuple[tuple[int, int], int, tuple[float, float]]:
    """The template ``(height, width)``, search margin and refiner steps at `scale`.

    Examples
    --------
    >>> scaled_sizes(1.0)
    ((40, 30), 20, (1.5, 0.5))
    >>> scaled_sizes(1.6)
    ((64, 48), 32, (2.4, 0.8))
    >>> scaled_sizes(2.0)
    ((64, 48), 40, (3.0, 1.0))
    """
    lo, hi = _SIDES
    grow = min(scale, MAX_TEMPLATE_SCALE)
    size = tuple(int(min(hi, max(lo, round(v * grow)))) for v in BASE_TEMPLATE)
    margin = max(1, int(round(BASE_MARGIN * scale)))
    steps = (round(BASE_STEPS[0] * scale, 4), round(BASE_STEPS[1] * scale, 4))
    return (size[0], size[1]), margin, steps


def candidate_scales(scale: float) -> tuple[float, ...]:
    """The scales to fit: the paper's, and the boxes' own where it lies beyond :data:`SNAP`.

    Examples
    --------
    >>> candidate_scales(1.04), candidate_scales(1.66), candidate_scales(0.6)
    ((1.0,), (1.0, 1.66), (1.0, 0.6))
    """
    if 1.0 / SNAP <= scale <= SNAP:
        return (1.0,)
    return (1.0, float(scale))


@dataclass(frozen=True)
class ScaleTrial:
    """One scale fitted on the training images.

    Attributes
    ----------
    scale : float
        Relative to the paper's sizes.
    template_size : (int, int)
        ``(height, width)`` of the templates.
    search_margin : int
        Search margin around a box, px.
    error_px : float
        Mean cross-validated distance of the training tips from their labels, refined
        where the refiner is kept; tips NCC does not find within the tolerance count as
        the tolerance, and tips clipped beyond what the runtime matches are left out.
    refined : bool
        Whether the refiner passed its test at this scale.
    """

    scale: float
    template_size: tuple[int, int]
    search_margin: int
    error_px: float
    refined: bool

    def to_dict(self) -> dict[str, object]:
        """JSON-ready fields."""
        return {
            "scale": round(self.scale, 4),
            "template_size": list(self.template_size),
            "search_margin": self.search_margin,
            "error_px": round(self.error_px, 4),
            "refined": self.refined,
        }


@dataclass(frozen=True)
class ScaleChoice:
    """The kept scale, with what was fitted there and every trial.

    Attributes
    ----------
    box_scale : float
        :func:`box_scale` of the training boxes.
    chosen : ScaleTrial
        The trial kept (lowest `error_px`; the paper's on a tie).
    orientations : list of OrientationTemplate
        Its templates.
    refine : RefinerFit
        Its refiner fit.
    steps : (float, float)
        Its refiner steps.
    trials : tuple of ScaleTrial
        Every scale fitted, the paper's first.
    """

    box_scale: float
    chosen: ScaleTrial
    orientations: list[OrientationTemplate]
    refine: RefinerFit
    steps: tuple[float, float]
    trials: tuple[ScaleTrial, ...]

    def summary(self) -> dict[str, object]:
        """JSON-ready figures for ``fgam.json``."""
        return {
            "box_scale": round(self.box_scale, 4),
            "chosen": round(self.chosen.scale, 4),
            "trials": [t.to_dict() for t in self.trials],
        }


def _visible_tips(
    images: Sequence[np.ndarray], points: Sequence[np.ndarray], size: tuple[int, int]
) -> list[tuple[int, int]]:
    """``(image, point)`` indices of the tips whose `size` patch the runtime would match."""
    level = Safeguards().saturation_level
    keep = []
    for i, (image, pts) in enumerate(zip(images, points, strict=True)):
        for j, p in enumerate(np.asarray(pts, np.float64).reshape(-1, 2)):
            clipped = float((cut_patch(image, p, size) >= level).mean())
            if clipped <= PLAIN_CLIPPED_LIMIT:
                keep.append((i, j))
    return keep


def _error(fit: RefinerFit, tips: Sequence[tuple[int, int]], tolerance: float) -> float:
    """Mean distance of `tips` from their labels, a tip not found counting as `tolerance`."""
    if not tips:
        return float(tolerance)
    pick = 1 if fit.refiner is not None else 0
    return float(np.mean([fit.tip_errors.get(t, (tolerance, tolerance))[pick] for t in tips]))


def choose_scale(
    images: Sequence[np.ndarray],
    points: Sequence[np.ndarray],
    boxes: Sequence[Sequence[float]],
    *,
    template_size: tuple[int, int] | None = None,
    pool: int = 2,
    seed: int = 0,
    mask_level: int | None = None,
    tolerance: float = 7.0,
) -> ScaleChoice:
    """Fit templates and refiner at the paper's scale and the boxes', and keep the better.

    Parameters
    ----------
    images : sequence of numpy.ndarray
        uint8 2-D training images.
    points : sequence of array_like
        ``(m_i, 2)`` labelled points per image.
    boxes : sequence of ``[x, y, w, h]``
        The labelled boxes.
    template_size : (int, int), optional
        Fit this template size alone (``fgam train --template-size``), with the search
        margin and refiner steps of its own scale (its area over the paper's).
    pool, seed, mask_level, tolerance
        As :func:`fgam.refine.fit_refiner` takes them.

    Returns
    -------
    ScaleChoice
    """
    scale = box_scale(boxes)
    if template_size is None:
        plans = [(s, *scaled_sizes(s)) for s in candidate_scales(scale)]
    else:
        th, tw = (int(v) for v in template_size)
        s = math.sqrt(th * tw / (BASE_TEMPLATE[0] * BASE_TEMPLATE[1]))
        plans = [(s, (th, tw), *scaled_sizes(s)[1:])]
    tips = _visible_tips(images, points, scaled_sizes(scale)[0])
    best = None
    trials = []
    for s, size, margin, steps in plans:
        orientations = find_orientations(images, points, size)
        fit = fit_refiner(
            images,
            points,
            orientations,
            steps=steps,
            search_margin=margin,
            pool=pool,
            seed=seed,
            mask_level=mask_level,
            tolerance=tolerance,
        )
        trial = ScaleTrial(
            float(s), size, margin, _error(fit, tips, tolerance), fit.refiner is not None
        )
        trials.append(trial)
        if best is None or trial.error_px < best[0].error_px:
            best = (trial, orientations, fit, steps)
    assert best is not None
    trial, orientations, fit, steps = best
    return ScaleChoice(scale, trial, orientations, fit, steps, tuple(trials))
