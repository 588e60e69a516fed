"""The checks that turn a doubtful point into an alarm, and their fit on training data.

The paper keeps false positives away by keeping at most k ROIs, dropping ROIs under 0.85
confidence and taking one point per ROI (section V-C). A wider search window, needed because
people draw boxes loosely, lets NCC jump to a wrong peak, so here the two stages also check
each other: a point must sit where the training labels put points in their boxes, must beat
an NCC floor, must not have a rival peak nearly as high, must not lie on the edge of its
search window, must not be overexposed, and the learned sub-pixel refiner must not move it
farther than 1.5 times its longest step on held-out training tips.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from fgam.errors import InvalidArgument
from fgam.search import search_rois
from fgam.templates import cut_patch, ncc
from fgam.types import ROI, ModelConfig, Safeguards, centre_range, patch_box

if TYPE_CHECKING:
    from fgam.glare import GlareMatch

__all__ = [
    "REASONS",
    "PointEvidence",
    "assess",
    "assign_boxes",
    "calibrate",
    "clipped_shares",
    "overexposed_labels",
    "saturated_fraction",
    "under_ncc_floor",
    "visible_structure",
]

#: Why a point was rejected, by code.
REASONS = {
    "no_fit": "the search window cannot hold the template (ROI at the image border)",
    "peak_at_edge": "the NCC peak lies on the edge of the search window",
    "low_ncc": "the NCC score is under the floor fitted on the training data",
    "ambiguous": "a second NCC peak is nearly as high as the first",
    "off_box": "the point is not where the training labels put points in their boxes",
    "overexposed": "too much of the matched patch is overexposed",
    "duplicate": "another ROI found the same point",
    "refine_failed": "the patch at the point is flat, so the sub-pixel refiner cannot run",
    "far_from_network": "the matched point is farther from the network's point than fitted",
    "verifier": "the accept rule fitted on right and wrong training matches turns it down",
    "candidates_disagree": "two candidate points in the ROI pass every check",
    "glare_low_ncc": "under glare, the template clipped alike matches under its floor",
    "glare_shift": "under glare, the template clipped alike puts the point elsewhere",
}


@dataclass(frozen=True)
class PointEvidence:
    """What the matcher found inside one search window.

    `point` is the NCC peak; `refined` is where the sub-pixel refiner moved it (None when
    there is no refiner, or it could not run) and `step` how far, in px. A step longer
    than `max_step` (``Safeguards.refine_max_step``) lies beyond what the refiner learned
    to trust, and the NCC peak is reported instead (:attr:`final`). With the
    network's point `net_point` and the fitted `point_radius`, the reported point must lie
    within that radius of it; a candidate judged so is checked by the verifier, which
    weighs its score and rival peaks against wrong training candidates as well as right
    ones, so the box prior and the rival-ratio rule (fitted on right matches alone) are
    left out. The NCC floor stays where the patch is unclipped (:func:`under_ncc_floor`):
    the verifier may weigh NCC at zero, and a score below the right training matches' lies
    where it was never fitted. A point whose patch is clipped carries, in models with the
    check (:mod:`fgam.glare`), the peak of the template clipped alike near it (`glare`):
    the point must agree with it, and its score must reach the model's floor where it
    sets one (``ModelConfig.glare_floor``).
    """

    point: tuple[float, float]
    score: float
    second_score: float
    template: np.ndarray
    window: tuple[int, int, int, int]
    refined: tuple[float, float] | None = None
    step: float = 0.0
    refine_failed: bool = False
    max_step: float | None = None
    net_point: tuple[float, float] | None = None
    point_radius: float | None = None
    glare: GlareMatch | None = None

    @property
    def final(self) -> tuple[float, float]:
        """The point reported: the refined one when there is one and its step is trusted,
        else the NCC peak."""
        if self.refined is None or (self.max_step is not None and self.step > self.max_step):
            return self.point
        return self.refined


def saturated_fraction(
    gray: np.ndarray, point: tuple[float, float], shape: tuple[int, int], level: int
) -> float:
    """Fraction of pixels at or above `level` in the `shape` patch centred on `point`.

    The patch is cut to the image; one wholly outside it counts as clipped (1.0).
    """
    x0, y0, x1, y1 = patch_box(point, shape, image_shape=gray.shape)
    patch = gray[y0:y1, x0:x1]
    if patch.size == 0:
        return 1.0
    return float(np.count_nonzero(patch >= level)) / patch.size


def visible_structure(
    gray: np.ndarray, point: tuple[float, float], template: np.ndarray, level: int
) -> tuple[float, float]:
    """What is left of a tip under a glare: the unclipped share of its patch and of its shape.

    Returns
    -------
    valid : float
        Share of the pixels of the template-sized patch centred on `point` below `level`.
    structure : float
        Share of the template's variance (its squared deviations from its mean) on
        those pixels: how much of the tip's edges and shading the camera still sees.
        Both are 0 when the patch leaves the image.
    """
    box = patch_box(point, template.shape)
    if patch_box(point, template.shape, image_shape=gray.shape) != box:
        return 0.0, 0.0
    x0, y0, x1, y1 = box
    valid = gray[y0:y1, x0:x1] < level
    t = template.astype(np.float64)
    var = (t - t.mean()) ** 2
    total = float(var.sum())
    return float(valid.mean()), float(var[valid].sum() / total) if total > 0 else 0.0


def clipped_shares(
    gray: np.ndarray, labels: np.ndarray, templates: Sequence[np.ndarray], level: int
) -> np.ndarray:
    """The clipped share of each label's patch: how much of the tip the camera lost.

    The patch has the shape of the template that correlates best with the image at the
    label and is centred on the label; its clipped share is the fraction of its pixels
    at or above `level` (:func:`saturated_fraction`).

    Parameters
    ----------
    gray : ndarray, uint8 (H, W)
    labels : ndarray, shape (n, 2)
        ``(x, y)`` of the labelled points.
    templates : sequence of ndarray
        The model's templates.
    level : int
        The clip level, the model's ``safeguards.saturation_level``.

    Returns
    -------
    ndarray, float64 (n,)
        Shares in [0, 1].
    """
    labels = np.asarray(labels, dtype=np.float64).reshape(-1, 2)
    out = np.zeros(len(labels))
    for i, (x, y) in enumerate(labels):
        best = max(templates, key=lambda t: ncc(cut_patch(gray, (x, y), t.shape), t))
        out[i] = saturated_fraction(gray, (float(x), float(y)), best.shape, level)
    return out


def overexposed_labels(
    gray: np.ndarray,
    labels: np.ndarray,
    templates: Sequence[np.ndarray],
    safeguards: Safeguards,
) -> np.ndarray:
    """Which labelled points the overexposure check would reject if matched exactly.

    A label counts as overexposed when its :func:`clipped_shares` at
    ``safeguards.saturation_level`` is above ``safeguards.saturation_fraction``. An
    evaluation uses it to tell the alarms the safeguards must raise from real misses.

    Returns
    -------
    numpy.ndarray of bool, shape (n,)
    """
    shares = clipped_shares(gray, labels, templates, safeguards.saturation_level)
    return shares > safeguards.saturation_fraction


def _normalized_offset(point: tuple[float, float], box: tuple[float, ...]) -> np.ndarray:
    x0, y0, x1, y1 = box
    w = max(x1 - x0, 1e-6)
    h = max(y1 - y0, 1e-6)
    return np.array([(point[0] - 0.5 * (x0 + x1)) / w, (point[1] - 0.5 * (y0 + y1)) / h])


def _overexposed(
    gray: np.ndarray, point: tuple[float, float], template: np.ndarray, safeguards: Safeguards
) -> bool:
    if safeguards.mask_clipped:
        valid, structure = visible_structure(gray, point, template, safeguards.saturation_level)
        return valid < safeguards.min_valid_share or structure < safeguards.min_structure_share
    frac = saturated_fraction(gray, point, template.shape, safeguards.saturation_level)
    return frac > safeguards.saturation_fraction


def under_ncc_floor(
    gray: np.ndarray,
    point: tuple[float, float],
    score: float,
    shape: tuple[int, int],
    safeguards: Safeguards,
) -> bool:
    """Whether the NCC floor turns down a candidate judged with the network's point.

    It does where the candidate's score is under ``safeguards.ncc_floor`` and no pixel of
    its `shape` patch centred on `point` is clipped: there the score is of the kind the
    floor was fitted on, while a glare lowers a right tip's plain NCC by itself (the
    accept rule and the overexposure check judge those).
    """
    if score >= safeguards.ncc_floor:
        return False
    return saturated_fraction(gray, point, shape, safeguards.saturation_level) == 0.0


def assess(
    evidence: PointEvidence,
    roi: ROI,
    gray: np.ndarray,
    safeguards: Safeguards,
    pool: int,
) -> list[str]:
    """Reasons (keys of :data:`REASONS`) to reject one matched point; empty if it passes."""
    reasons = []
    x, y = evidence.point
    lo_x, lo_y, hi_x, hi_y = centre_range(evidence.window, evidence.template.shape, pool)
    if min(x - lo_x, hi_x - x, y - lo_y, hi_y - y) < 1.0:
        reasons.append("peak_at_edge")
    if evidence.net_point is not None and evidence.point_radius is not None:
        fx, fy = evidence.final
        nx, ny = evidence.net_point
        if float(np.hypot(fx - nx, fy - ny)) > evidence.point_radius:
            reasons.append("far_from_network")
        shape = evidence.template.shape
        if under_ncc_floor(gray, evidence.final, evidence.score, shape, safeguards):
            reasons.append("low_ncc")
    else:
        if evidence.score < safeguards.ncc_floor:
            reasons.append("low_ncc")
        if evidence.second_score >= safeguards.ambiguity_ratio * evidence.score:
            reasons.append("ambiguous")
        off = _normalized_offset(evidence.final, roi.box) - np.asarray(safeguards.offset_mean)
        if float(np.hypot(*off)) > safeguards.offset_radius:
            reasons.append("off_box")
    if _overexposed(gray, evidence.final, evidence.template, safeguards):
        reasons.append("overexposed")
    if evidence.glare is not None:
        g = evidence.glare
        if g.floor is not None and g.score < g.floor:
            reasons.append("glare_low_ncc")
        fx, fy = evidence.final
        if float(np.hypot(fx - g.point[0], fy - g.point[1])) > g.agree:
            reasons.append("glare_shift")
    if evidence.refine_failed:
        reasons.append("refine_failed")
    return reasons


def assign_boxes(
    labels: Sequence[tuple[float, float]], boxes: Sequence[tuple[float, float, float, float]]
) -> list[tuple[float, float, float, float] | None]:
    """For each label, the detected box whose centre is nearest, if the box holds the label."""
    out: list[tuple[float, float, float, float] | None] = []
    for x, y in labels:
        best, best_d = None, np.inf
        for b in boxes:
            if b[0] <= x <= b[2] and b[1] <= y <= b[3]:
                d = np.hypot(x - 0.5 * (b[0] + b[2]), y - 0.5 * (b[1] + b[3]))
                if d < best_d:
                    best, best_d = b, d
        out.append(best)
    return out


def calibrate(
    dataset,
    templates: Sequence[np.ndarray],
    config: ModelConfig,
    tolerance: float = 7.0,
    boxes: dict[int, Sequence[tuple[float, float, float, float]]] | None = None,
) -> Safeguards:
    """Fit the safeguard thresholds on a labelled training set.

    Every labelled point is searched as the runtime searches a detected box (widened by
    ``config.search_margin``, the same templates, pooling and sub-pixel fit), in the box
    the detector found for it when `boxes` is given, else in its labelled box. From the
    matches that land within `tolerance` px of their label:

    - ``ncc_floor``: the 1st percentile of their scores less 0.1, at least 0.3;
    - ``ambiguity_ratio``: the largest rival-to-peak ratio plus 0.03, within [0.8, 0.99];
    - ``offset_mean`` / ``offset_radius``: the mean normalised offset of the labels in
      their boxes, and 1.5 times the largest distance from it plus 0.05 box units;
    - ``exclusion_px``: half the smaller template side.

    Every field it does not fit (overexposure, the refiner's step bound, masking) is kept
    from ``config.safeguards``, and matching masks clipped pixels as they say.

    Parameters
    ----------
    dataset : fgam.dataset.Dataset
        The training set (images, boxes, points).
    templates : sequence of ndarray
        The uint8 templates the model will use.
    config : ModelConfig
        Supplies ``search_margin``, ``pool`` and the thresholds not fitted here.
    tolerance : float
        Largest distance in px of a match from its label to count as a correct one.
    boxes : dict, optional
        Detected boxes ``(x0, y0, x1, y1)`` per image id, from the trained detector. A
        label that no detected box holds is left out.

    Raises
    ------
    ValueError
        If the dataset holds no point, or no point's match lands within `tolerance`.
    """
    templates = [np.asarray(t) for t in templates]
    exclusion = 0.5 * min(min(t.shape) for t in templates)
    base = config.safeguards
    # The runtime's search, with the exclusion radius fitted here.
    search = dataclasses.replace(
        config, safeguards=dataclasses.replace(base, exclusion_px=exclusion)
    )
    scores, ratios, offsets = [], [], []
    n_points = 0
    for rec in dataset.images:
        if not rec.annotations:
            continue
        labels = dataset.points(rec)
        n_points += len(labels)
        if boxes is None:
            rois = [(x, y, x + w, y + h) for x, y, w, h in (ann.bbox for ann in rec.annotations)]
        else:
            rois = assign_boxes(labels, boxes.get(rec.id, ()))
        pairs = [(lab, box) for lab, box in zip(labels, rois, strict=True) if box is not None]
        if not pairs:
            continue
        searched = [ROI(box=tuple(float(v) for v in box), confidence=1.0) for _, box in pairs]
        offsets.extend(
            _normalized_offset(label, roi.box)
            for (label, _), roi in zip(pairs, searched, strict=True)
        )
        _, res = search_rois(dataset.read(rec), searched, templates, search)
        for i, (label, _) in enumerate(pairs):
            if res.status[i] != 0:
                continue
            err = float(np.hypot(*(res.points[i] - np.asarray(label))))
            if err <= tolerance:
                scores.append(float(res.scores[i]))
                second = float(res.second_scores[i])
                ratios.append(second / res.scores[i] if np.isfinite(second) else 0.0)
    if n_points == 0:
        raise InvalidArgument("cannot fit safeguards: the dataset holds no labelled point")
    if not scores:
        raise InvalidArgument(
            f"cannot fit safeguards: none of the {n_points} labelled points is matched within "
            f"{tolerance} px by the templates (are the templates from this dataset?)"
        )
    offsets_arr = np.asarray(offsets)
    mean = offsets_arr.mean(axis=0)
    radius = float(np.hypot(*(offsets_arr - mean).T).max())
    return dataclasses.replace(  # the stated fields stay as `base` has them
        base,
        ncc_floor=float(max(0.3, np.quantile(scores, 0.01) - 0.1)),
        offset_mean=(float(mean[0]), float(mean[1])),
        offset_radius=1.5 * radius + 0.05,
        ambiguity_ratio=float(np.clip(max(ratios) + 0.03, 0.8, 0.99)),
        exclusion_px=float(exclusion),
    )
