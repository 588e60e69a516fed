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
   Each training image is searched a second time with a glare laid over it
   (:func:`fgam.train.augment.add_glare`, as the detector trains with, clipped at the
   white level), so that the rule sees right and wrong candidates under glare too; its
   candidates share the image's fold. The network's points on those copies do not set
   ``point_radius``.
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
from fgam.errors import InvalidArgument
from fgam.refine import Refiner
from fgam.search import CANDIDATES, search_rois
from fgam.train.augment import AugmentParams, add_glare
from fgam.types import ModelConfig
from fgam.verify import Verifier, describe_candidates, fit_verifier, unit_context

__all__ = [
    "AcceptanceFit",
    "CandidateOrigin",
    "FILL_CONFIDENCE",
    "fit_acceptance",
    "glare_copies",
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


def glare_copies(glare_rate: float) -> int:
    """Copies of each training image under a laid-over glare that the fit searches: one
    where the run laid glare over its images (`glare_rate`, as applied: 0 without
    augmentation), else none."""
    return 1 if glare_rate > 0 else 0


def point_radius_from_errors(errors: np.ndarray, floor: float = 4.0) -> float:
    """Agreement radius from the network's point errors on the training tips.

    1.5 times the largest error plus 2 px, and at least `floor` px: the network has seen
    these images, so its errors on new ones are larger.
    """
    errors = np.asarray(errors, np.float64)
    if errors.size == 0:
        raise InvalidArgument("no network point matched a label")
    return float(max(floor, 1.5 * errors.max() + 2.0))


def _nearest_label(point: tuple[float, float], labels: np.ndarray) -> float:
    if labels.size == 0:
        return float("inf")
    return float(np.hypot(labels[:, 0] - point[0], labels[:, 1] - point[1]).min())


@dataclass(frozen=True)
class CandidateOrigin:
    """Where a candidate of the fit comes from: an image of the dataset, as labelled
    (`copy` 0) or the `copy`-th time with a glare laid over it."""

    image: int
    point: tuple[float, float]
    confidence: float
    label_distance: float
    copy: int = 0


def limiting_negatives(
    held_out: np.ndarray,
    right: np.ndarray,
    origins: list[CandidateOrigin],
    names: list[str],
    tolerance: float,
    n: int = LIMITING_NEGATIVES,
    label_counts: list[int] | None = None,
) -> list[dict[str, Any]]:
    """The `n` wrong candidates with the highest held-out logits, each place once.

    `right` marks the positives (1) among the candidates. A negative within `tolerance`
    of one already named in the same image (the same peak from another search) is
    skipped. Each is a dict of the image's name, which copy of it (0: as labelled, else
    the copy with a glare laid over it), the point, its held-out logit, its ROI's
    detector confidence, its distance to the nearest label (None in an image without
    labels) and, given `label_counts` (per image of `names`), how many labels its image
    holds (``image_labels``: fewer than the line's usual count hints at a joint left
    unlabelled, which the fit can only count as wrong).
    """
    out: list[dict[str, Any]] = []
    named: list[CandidateOrigin] = []
    for i in np.argsort(-held_out, kind="stable"):
        if right[i] > 0:
            continue
        o = origins[i]
        if any(
            (q.image, q.copy) == (o.image, o.copy)
            and np.hypot(q.point[0] - o.point[0], q.point[1] - o.point[1]) <= tolerance
            for q in named
        ):
            continue
        named.append(o)
        dist = o.label_distance
        entry: dict[str, Any] = {
            "image": names[o.image],
            "glare_copy": o.copy,
            "point": [round(o.point[0], 2), round(o.point[1], 2)],
            "logit": round(float(held_out[i]), 4),
            "detector_confidence": round(o.confidence, 4),
            "label_distance_px": round(dist, 1) if np.isfinite(dist) else None,
        }
        if label_counts is not None:
            entry["image_labels"] = int(label_counts[o.image])
        out.append(entry)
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
    glare_copies: int = 1,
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
    seed : int
        Seeds the folds and the glare of the copies.
    glare_copies : int
        Copies of each training image with a glare laid over it that are searched too
        (0: none).
    """
    originals = [dataset.read(rec) for rec in dataset.images]
    labels = [dataset.points(rec) for rec in dataset.images]
    names = [str(getattr(rec, "file_name", rec)) for rec in dataset.images]
    # 1. the network's points at the runtime's confidence, on the images as labelled
    errors = []
    for gray, lab in zip(originals, labels, strict=True):
        for roi in detector.detect(gray):
            if roi.point is not None and lab.size:
                errors.append(_nearest_label(roi.point, lab))
    errors_arr = np.asarray(errors)
    errors_arr = errors_arr[errors_arr <= tolerance * 3]  # ROIs on a tip, not elsewhere
    summary: dict[str, Any] = {
        "tolerance_px": float(tolerance),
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
    # Each image, then its copies under glare; a copy is judged in its image's fold.
    images: list[tuple[int, int, np.ndarray]] = []  # (image, copy, pixels)
    rng = np.random.default_rng(seed)
    params = AugmentParams()
    for idx, (gray, lab) in enumerate(zip(originals, labels, strict=True)):
        images.append((idx, 0, gray))
        for copy in range(1, glare_copies + 1):
            glared = add_glare(gray, lab, rng, params)
            images.append((idx, copy, np.clip(np.rint(glared), 0, 255).astype(np.uint8)))
    summary["glare_copies"] = int(glare_copies)
    # 2. candidates in every ROI down to a low confidence
    units = [unit_context(c) for c in contexts]
    # With a preselection the runtime matches the orientations it picks; on new images it
    # may pick any, so the candidates of the full search over every template are judged too.
    searches = [config] if config.preselect == 0 else [config, replace(config, preselect=0)]
    feats, ys, groups = [], [], []
    origins: list[CandidateOrigin] = []
    for idx, copy, gray in images:
        lab = labels[idx]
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
                    template_images=templates,
                    clip_level=config.safeguards.saturation_level,
                ):
                    dist = _nearest_label(c.point, lab)
                    feats.append(c.features)
                    ys.append(1.0 if dist <= tolerance else 0.0)
                    groups.append(idx)
                    origins.append(CandidateOrigin(idx, c.point, float(roi.confidence), dist, copy))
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
    copies = np.array([o.copy for o in origins])
    right = np.asarray(ys) > 0
    kept = fit.held_out > fit.verifier.threshold
    parts = {"as_labelled": copies == 0} | ({"under_glare": copies > 0} if glare_copies else {})
    for name, part in parts.items():
        n_right = int(np.sum(right & part))
        rejected = int(np.sum(right & part & ~kept))
        fit.verifier.cv[name] = {
            "positives": n_right,
            "false_rejects": rejected,
            "recall": round(1.0 - rejected / n_right, 4) if n_right else None,
        }
    summary["verifier"] = fit.verifier.cv
    summary["limiting_negatives"] = limiting_negatives(
        fit.held_out,
        np.asarray(ys),
        origins,
        names,
        tolerance,
        label_counts=[len(lab) for lab in labels],
    )
    return AcceptanceFit(fit.verifier, summary)
