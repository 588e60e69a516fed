"""Fit what judges the trained detector's points: the agreement radius and the accept rule.

Runs after the network is trained, on the training images, as the runtime will see them:

1. The detector's ROIs at the runtime's confidence give the network's points for the
   labelled tips; their distances to the labels fix ``point_radius``, the distance within
   which NCC's point must agree with the network's (and the search window's radius).
2. The detector's ROIs down to a low confidence (it fires there on distractors and empty
   corners) are searched as the runtime searches (with a preselection of templates, also
   with every template: on new images it may keep any): each yields the matcher's
   candidates.
   A candidate within the tolerance of a label is a positive; every other one (rival
   peaks, matches in boxes that hold no label, peaks on distractors) a negative.
3. :func:`fgam.verify.fit_verifier` fits the accept rule on them, cross-validated over
   whole images, with the threshold above every held-out negative. The negatives that set
   it are named in the summary (``limiting_negatives``), so that a line engineer whose
   rule keeps few right points can look at what it must not accept.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from fgam.attention import AttentionModel
from fgam.refine import Refiner
from fgam.search import CANDIDATES, search_rois
from fgam.types import ModelConfig
from fgam.verify import Verifier, describe_candidates, fit_verifier, unit_context

__all__ = [
    "AcceptanceFit",
    "CandidateOrigin",
    "FILL_CONFIDENCE",
    "fit_acceptance",
    "limiting_negatives",
    "point_radius_from_errors",
]

#: Detections down to this confidence give the verifier its negatives.
NEGATIVE_CONFIDENCE = 0.05
#: A model with an accept rule searches ROIs down to this confidence when fewer than k
#: reach the detector's own (``ModelConfig.fill_confidence``): five times
#: :data:`NEGATIVE_CONFIDENCE`, so that the rule has seen wrong candidates of boxes well
#: below any it judges at run time.
FILL_CONFIDENCE = 0.25
#: At most this many ROIs per image (after NMS) are searched for candidates.
ROIS_PER_IMAGE = 12
#: The summary names this many of the highest held-out negatives.
LIMITING_NEGATIVES = 5


@dataclass
class AcceptanceFit:
    """Outcome of :func:`fit_acceptance`.

    Attributes
    ----------
    verifier : Verifier or None
        The accept rule (None when it could not be fitted; `summary` says why).
    summary : dict
        The network's point errors, the radius and the verifier's cross-validated figures.
    """

    verifier: Verifier | None
    summary: dict[str, Any]


def point_radius_from_errors(errors: np.ndarray, floor: float = 4.0) -> float:
    """Agreement radius from the network's point errors on the training tips.

    1.5 times the largest error plus 2 px, and at least `floor` px: the network has seen
    these images, so its errors on new ones are larger.
    """
    errors = np.asarray(errors, np.float64)
    if errors.size == 0:
        raise ValueError("no network point matched a label")
    return float(max(floor, 1.5 * errors.max() + 2.0))


def _nearest_label(point: tuple[float, float], labels: np.ndarray) -> float:
    if labels.size == 0:
        return float("inf")
    return float(np.hypot(labels[:, 0] - point[0], labels[:, 1] - point[1]).min())


@dataclass(frozen=True)
class CandidateOrigin:
    """Where a candidate of the fit comes from."""

    image: int
    point: tuple[float, float]
    confidence: float
    label_distance: float


def limiting_negatives(
    held_out: np.ndarray,
    right: np.ndarray,
    origins: list[CandidateOrigin],
    names: list[str],
    tolerance: float,
    n: int = LIMITING_NEGATIVES,
) -> list[dict[str, Any]]:
    """The `n` wrong candidates with the highest held-out logits, each place once.

    `right` marks the positives (1) among the candidates. A negative within `tolerance`
    of one already named in the same image (the same peak from another search) is
    skipped. Each is a dict of the image's name, the point, its
    held-out logit, its ROI's detector confidence and its distance to the nearest label
    (None in an image without labels).
    """
    out: list[dict[str, Any]] = []
    named: list[CandidateOrigin] = []
    for i in np.argsort(-held_out, kind="stable"):
        if right[i] > 0:
            continue
        o = origins[i]
        if any(
            q.image == o.image
            and np.hypot(q.point[0] - o.point[0], q.point[1] - o.point[1]) <= tolerance
            for q in named
        ):
            continue
        named.append(o)
        dist = o.label_distance
        out.append(
            {
                "image": names[o.image],
                "point": [round(o.point[0], 2), round(o.point[1], 2)],
                "logit": round(float(held_out[i]), 4),
                "detector_confidence": round(o.confidence, 4),
                "label_distance_px": round(dist, 1) if np.isfinite(dist) else None,
            }
        )
        if len(out) == n:
            break
    return out


def fit_acceptance(
    detector: AttentionModel,
    dataset,
    config: ModelConfig,
    templates: list[np.ndarray],
    refiner: Refiner | None,
    contexts: list[np.ndarray],
    tolerance: float = 7.0,
    seed: int = 0,
) -> AcceptanceFit:
    """Fit the agreement radius and the accept rule on the training images.

    Parameters
    ----------
    detector : AttentionModel
        The trained network (with keypoints).
    dataset : fgam.dataset.Dataset
        The training images and labels.
    config : ModelConfig
        Confidence, NMS, k, pooling and safeguards of the model.
    templates, refiner, contexts
        What the runtime matches and refines with.
    tolerance : float
        A candidate within this many px of a label is right.
    """
    images = [dataset.read(rec) for rec in dataset.images]
    labels = [dataset.points(rec) for rec in dataset.images]
    # 1. the network's points at the runtime's confidence
    errors = []
    for gray, lab in zip(images, labels, strict=True):
        for roi in detector.detect(gray):
            if roi.point is not None and lab.size:
                errors.append(_nearest_label(roi.point, lab))
    errors_arr = np.asarray(errors)
    errors_arr = errors_arr[errors_arr <= tolerance * 3]  # ROIs on a tip, not elsewhere
    summary: dict[str, Any] = {
        "network_points": int(errors_arr.size),
        "network_error_mean_px": round(float(errors_arr.mean()), 3) if errors_arr.size else None,
        "network_error_max_px": round(float(errors_arr.max()), 3) if errors_arr.size else None,
    }
    try:
        radius = point_radius_from_errors(errors_arr)
    except ValueError as exc:
        summary["verifier"] = f"not fitted: {exc}"
        return AcceptanceFit(None, summary)
    summary["point_radius_px"] = round(radius, 3)
    # 2. candidates in every ROI down to a low confidence
    units = [unit_context(c) for c in contexts]
    # With a preselection the runtime matches the orientations it picks; on new images it
    # may pick any, so the candidates of the full search over every template are judged too.
    searches = [config] if config.preselect == 0 else [config, replace(config, preselect=0)]
    feats, ys, groups = [], [], []
    origins: list[CandidateOrigin] = []
    for idx, (gray, lab) in enumerate(zip(images, labels, strict=True)):
        rois = [
            r
            for r in detector.detect(gray, confidence=NEGATIVE_CONFIDENCE, k=ROIS_PER_IMAGE)
            if r.point is not None
        ]
        if not rois:
            continue
        for search_config in searches:
            _, res = search_rois(
                gray, rois, templates, search_config, point_radius=radius, candidates=CANDIDATES
            )
            for i, roi in enumerate(rois):
                if res.status[i] != 0:
                    continue
                for c in describe_candidates(
                    gray,
                    res.candidate_points[i],
                    res.candidate_scores[i],
                    res.candidate_templates[i],
                    roi.point,
                    refiner,
                    units,
                    radius,
                    config.safeguards.mask_level,
                    any_context=True,
                ):
                    dist = _nearest_label(c.point, lab)
                    feats.append(c.features)
                    ys.append(1.0 if dist <= tolerance else 0.0)
                    groups.append(idx)
                    origins.append(CandidateOrigin(idx, c.point, float(roi.confidence), dist))
    if not feats:
        summary["verifier"] = "not fitted: the detector found no ROI"
        return AcceptanceFit(None, summary)
    fit = fit_verifier(
        np.asarray(feats),
        np.asarray(ys),
        np.asarray(groups),
        radius,
        contexts,
        seed=seed,
        any_context=True,
    )
    if fit.verifier is None:
        summary["verifier"] = f"not fitted: {fit.reason}"
        return AcceptanceFit(None, summary)
    summary["verifier"] = fit.verifier.cv
    names = [str(getattr(rec, "file_name", rec)) for rec in dataset.images]
    summary["limiting_negatives"] = limiting_negatives(
        fit.held_out, np.asarray(ys), origins, names, tolerance
    )
    return AcceptanceFit(fit.verifier, summary)
