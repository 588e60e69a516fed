"""Evaluation as in the paper's table I (section V-C): TP, FP, FN at a pixel tolerance.

Beyond the table, every labelled tip is put in an exposure class by the clipped share of
its patch (:data:`EXPOSURE_CLASSES`, :func:`fgam.safeguards.clipped_shares`), and recall
and mean error are given per class, for FGAM, for template matching alone and for FGAM's
detector (a label is found by the detector when one of its ROIs holds it,
:func:`match_rois`). FGAM's misses are counted by the stage that lost them
(:mod:`fgam.misses`).
"""

from __future__ import annotations

import argparse
import json
import math
import re
import sys
import time
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import cv2
import numpy as np

from fgam._atomic import atomic_write_text, check_writable
from fgam._progress import progress
from fgam.dataset import Dataset, check_not_review, load_coco
from fgam.draw import write_overlay
from fgam.errors import DatasetError, InvalidArgument
from fgam.localizer import Localizer, Result
from fgam.matcher import locate
from fgam.misses import count_causes, format_causes, miss_candidate, miss_causes
from fgam.safeguards import clipped_shares, overexposed_labels
from fgam.types import JudgedCandidate, camera_mismatch, search_window

__all__ = [
    "DETECTOR",
    "EXPOSURE_CLASSES",
    "ExposureScore",
    "ImageScore",
    "Row",
    "clipped_shares",
    "exposure_class",
    "match_points",
    "match_rois",
    "rows_json",
    "score_image",
    "score_rois",
    "score_rows",
    "template_peaks",
    "format_stopped",
    "stopped_candidates",
    "threshold_gap",
    "wrong_candidates",
    "wrong_candidate_logits",
    "check_report",
    "evaluate",
    "evaluate_command",
    "failure_overlay_names",
    "format_table",
]


#: The exposure classes of a labelled tip, by the clipped share ``s`` of its template
#: patch: ``(name, low, high)`` holds the tips with ``low < s <= high``.
EXPOSURE_CLASSES: tuple[tuple[str, float, float], ...] = (
    ("0 %", -1.0, 0.0),
    ("up to 50 %", 0.0, 0.5),
    ("50-80 %", 0.5, 0.8),
    ("over 80 %", 0.8, 1.0),
)

#: The name of the row of FGAM's detector alone: a label is found when an ROI holds it.
DETECTOR = "FGAM detector (an ROI holds the label)"


def exposure_class(share: float) -> int:
    """The index in :data:`EXPOSURE_CLASSES` of a clipped share in [0, 1]."""
    if not 0.0 <= share <= 1.0:
        raise InvalidArgument(f"a clipped share lies in [0, 1], got {share}")
    return next(i for i, (_, low, high) in enumerate(EXPOSURE_CLASSES) if low < share <= high)


@dataclass
class ExposureScore:
    """Recall and mean error over the labels of one exposure class.

    `mean_error_px` is over the class's true positives (NaN when there is none, or for
    the detector's row, which finds ROIs, not points).
    """

    share: str
    labels: int
    tp: int
    fn: int
    recall: float
    mean_error_px: float


@dataclass
class ImageScore:
    """The outcome of one model on one image.

    `found` and `label_errors` hold, per label, whether it was found and the distance of
    its prediction (NaN when missed, or when the model gives no point); `clipped` the
    clipped share of its patch (see :func:`clipped_shares`), empty when not measured;
    `wrong_logits` the accept rule's logits of the wrong candidates it judged (FGAM only,
    :func:`wrong_candidate_logits`) and `wrong_thresholds` the threshold each had to exceed
    (empty: the rule's, for all); `stopped` those the rule alone would accept, with what
    turned them down (FGAM only, :func:`stopped_candidates`); `miss_causes` the
    :data:`fgam.misses.MISS_CAUSES` key of each missed label (FGAM only).
    """

    tp: int
    fp: int
    fn: int
    errors: list[float]
    time_ms: float
    overexposed: int = 0
    fn_overexposed: int = 0
    found: list[bool] = field(default_factory=list)
    label_errors: list[float] = field(default_factory=list)
    clipped: list[float] = field(default_factory=list)
    wrong_logits: list[float] = field(default_factory=list)
    wrong_thresholds: list[float] = field(default_factory=list)
    miss_causes: list[str] = field(default_factory=list)
    stopped: list[dict] = field(default_factory=list)

    @property
    def all_correct(self) -> bool:
        """Every labelled point found and no false positive."""
        return self.fn == 0 and self.fp == 0


@dataclass
class Row:
    """One row of table I.

    For FGAM, `wrong_candidates` counts the wrong candidates its accept rule judged,
    `top_wrong_logit` is the logit of the one that came nearest the threshold it had to
    exceed (None: none) and `threshold` that threshold (the rule's where none was judged;
    None for the other rows, and for a model without a rule); `stopped` lists the
    wrong candidates the rule alone would accept, each with its image and the other
    safeguards' checks that turned it down (:func:`stopped_candidates`); `misses` counts its
    misses by the stage that lost them (:func:`fgam.misses.count_causes`; empty for the
    other rows).
    """

    model: str
    tp: int
    fp: int
    fn: int
    precision: float
    recall: float
    mean_error_px: float
    max_error_px: float
    images_all_correct: float
    time_ms_median: float
    n_images: int
    failures: list[str] = field(default_factory=list)
    overexposed_labels: int = 0
    fn_overexposed: int = 0
    by_exposure: list[ExposureScore] = field(default_factory=list)
    wrong_candidates: int = 0
    top_wrong_logit: float | None = None
    threshold: float | None = None
    misses: dict[str, int] = field(default_factory=dict)
    stopped: list[dict] = field(default_factory=list)


def match_points(
    predictions: np.ndarray, labels: np.ndarray, tol: float
) -> tuple[list[tuple[int, int, float]], list[int], list[int]]:
    """Match predictions to labels one-to-one within `tol` px, nearest pairs first.

    Returns
    -------
    pairs : list of (i_prediction, j_label, distance)
        The true positives.
    false_positives : list of int
        Predictions with no label within `tol` (or whose label was taken by a nearer one).
    false_negatives : list of int
        Labels with no prediction.

    Notes
    -----
    A misplaced prediction counts as one FP and one FN; several wrong predictions for one
    label count several FPs and one FN, as in section V-C of the paper.
    """
    predictions = np.asarray(predictions, dtype=np.float64).reshape(-1, 2)
    labels = np.asarray(labels, dtype=np.float64).reshape(-1, 2)
    if len(predictions) and len(labels):
        d = np.hypot(*(predictions[:, None, :] - labels[None, :, :]).transpose(2, 0, 1))
        cand = [
            (float(d[i, j]), int(i), int(j)) for i, j in zip(*np.nonzero(d <= tol), strict=True)
        ]
    else:
        cand = []
    return _one_to_one(cand, len(predictions), len(labels))


def _one_to_one(
    cand: list[tuple[float, int, int]], n_found: int, n_labels: int
) -> tuple[list[tuple[int, int, float]], list[int], list[int]]:
    """Greedy one-to-one matching of ``(distance, found, label)`` pairs, nearest first."""
    used_f: set[int] = set()
    used_l: set[int] = set()
    pairs = []
    for dist, i, j in sorted(cand):
        if i in used_f or j in used_l:
            continue
        used_f.add(i)
        used_l.add(j)
        pairs.append((i, j, dist))
    fps = [i for i in range(n_found) if i not in used_f]
    fns = [j for j in range(n_labels) if j not in used_l]
    return pairs, fps, fns


def match_rois(
    boxes: np.ndarray, labels: np.ndarray
) -> tuple[list[tuple[int, int, float]], list[int], list[int]]:
    """Match ROIs to the labels they hold, one-to-one, labels nearest the box centre first.

    An ROI holds a label that lies inside its box ``(x0, y0, x1, y1)`` (edges included).
    Returns ``(pairs, false_positives, false_negatives)`` as :func:`match_points` does,
    the distance of a pair being that of the label from the box centre: an ROI holding
    no unclaimed label is a false positive (two ROIs on one tip give one), a label no ROI
    claims a false negative.
    """
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 4)
    labels = np.asarray(labels, dtype=np.float64).reshape(-1, 2)
    cand = []
    for i, (x0, y0, x1, y1) in enumerate(boxes):
        for j, (x, y) in enumerate(labels):
            if x0 <= x <= x1 and y0 <= y <= y1:
                cand.append((float(np.hypot(x - 0.5 * (x0 + x1), y - 0.5 * (y0 + y1))), i, j))
    return _one_to_one(cand, len(boxes), len(labels))


def _image_score(
    pairs: list[tuple[int, int, float]],
    fps: list[int],
    fns: list[int],
    n_labels: int,
    time_ms: float,
    overexposed: np.ndarray | None,
    clipped: np.ndarray | None,
    point_errors: bool,
) -> ImageScore:
    over = np.zeros(n_labels, bool) if overexposed is None else np.asarray(overexposed, bool)
    found = [False] * n_labels
    label_errors = [float("nan")] * n_labels
    for _, j, d in pairs:
        found[j] = True
        if point_errors:
            label_errors[j] = d
    return ImageScore(
        len(pairs),
        len(fps),
        len(fns),
        [d for _, _, d in pairs] if point_errors else [],
        time_ms,
        overexposed=int(over.sum()),
        fn_overexposed=int(sum(over[j] for j in fns)),
        found=found,
        label_errors=label_errors,
        clipped=[] if clipped is None else [float(c) for c in clipped],
    )


def score_image(
    predictions: np.ndarray,
    labels: np.ndarray,
    tol: float,
    time_ms: float,
    overexposed: np.ndarray | None = None,
    clipped: np.ndarray | None = None,
) -> ImageScore:
    """TP, FP, FN and the TP errors of one image.

    `overexposed` marks the labels under an overexposed patch (see
    :func:`fgam.safeguards.overexposed_labels`), to count how many misses fall on them;
    `clipped` gives each label's clipped share (:func:`clipped_shares`), to split recall
    and error by exposure.
    """
    labels = np.asarray(labels, dtype=np.float64).reshape(-1, 2)
    pairs, fps, fns = match_points(predictions, labels, tol)
    return _image_score(pairs, fps, fns, len(labels), time_ms, overexposed, clipped, True)


def score_rois(
    boxes: np.ndarray,
    labels: np.ndarray,
    time_ms: float,
    overexposed: np.ndarray | None = None,
    clipped: np.ndarray | None = None,
) -> ImageScore:
    """The detector's TP, FP, FN on one image: a label is found when an ROI holds it.

    See :func:`match_rois`; the score holds no point errors.
    """
    labels = np.asarray(labels, dtype=np.float64).reshape(-1, 2)
    pairs, fps, fns = match_rois(boxes, labels)
    return _image_score(pairs, fps, fns, len(labels), time_ms, overexposed, clipped, False)


def _by_exposure(scores: Sequence[ImageScore]) -> list[ExposureScore]:
    found = [f for s in scores if s.clipped for f in s.found]
    if not found:
        return []
    errors = np.array([e for s in scores if s.clipped for e in s.label_errors])
    classes = np.array([exposure_class(c) for s in scores for c in s.clipped])
    found_arr = np.array(found, bool)
    out = []
    for i, (name, _, _) in enumerate(EXPOSURE_CLASSES):
        mask = classes == i
        tp = int(found_arr[mask].sum())
        errs = errors[mask & found_arr]
        errs = errs[np.isfinite(errs)]
        out.append(
            ExposureScore(
                share=name,
                labels=int(mask.sum()),
                tp=tp,
                fn=int(mask.sum()) - tp,
                recall=tp / int(mask.sum()) if mask.any() else float("nan"),
                mean_error_px=float(errs.mean()) if len(errs) else float("nan"),
            )
        )
    return out


def threshold_gap(logit: float, threshold: float, above: str = "above") -> str:
    """How far `logit` lies from `threshold`, in words: ``"1.20 below"`` or ``"0.30 above"``.

    >>> threshold_gap(1.2, 2.4), threshold_gap(2.7, 2.4, above="ABOVE")
    ('1.20 below', '0.30 ABOVE')
    """
    gap = threshold - logit
    return f"{gap:.2f} below" if gap >= 0 else f"{-gap:.2f} {above}"


def wrong_candidates(
    candidates: Sequence[JudgedCandidate], labels: np.ndarray, tol: float
) -> list[JudgedCandidate]:
    """The `candidates` (:meth:`Localizer.inspect`) the accept rule gave a logit that lie
    farther than `tol` px from every label."""
    labels = np.asarray(labels, np.float64).reshape(-1, 2)
    return [c for c in candidates if c.logit is not None and _label_distance(c, labels) > tol]


def _label_distance(c: JudgedCandidate, labels: np.ndarray) -> float:
    """Distance (px) from `c` to the nearest of `labels` (``(m, 2)``; inf where m is 0)."""
    return float(np.hypot(*(labels - (c.x, c.y)).T).min()) if len(labels) else math.inf


def stopped_candidates(
    candidates: Sequence[JudgedCandidate], labels: np.ndarray, tol: float
) -> list[dict]:
    """The :func:`wrong_candidates` whose logit lies above the threshold of their own ROI:
    those the accept rule alone would accept, and that only the other safeguards stop.

    Each is a dict of its point (``x``, ``y``), its distance to the nearest label
    (``distance_px``; inf without labels), how far above the threshold it lies (``gap``)
    and the :data:`fgam.safeguards.REASONS` keys that turned it down (``checks``; empty:
    none did).
    """
    labels = np.asarray(labels, np.float64).reshape(-1, 2)
    out = []
    for c in candidates:
        if c.logit is None or c.threshold is None or c.logit <= c.threshold:
            continue
        dist = _label_distance(c, labels)  # only for the few above their threshold
        if dist > tol:
            out.append(
                {
                    "x": c.x,
                    "y": c.y,
                    "distance_px": dist,
                    "gap": c.logit - c.threshold,
                    "checks": list(c.checks or ()),
                }
            )
    return out


def format_stopped(stopped: Sequence[dict]) -> str:
    """The :func:`stopped_candidates` in words, each with its ``image`` or ``scene``."""

    def one(c: dict) -> str:
        where = c.get("image", f"scene {c.get('scene')}")
        why = ", ".join(c["checks"]) or "no other safeguard turned it down"
        return f"{where} ({c['distance_px']:.1f} px off, {c['gap']:.2f} above): {why}"

    return "; ".join(one(c) for c in stopped)


def wrong_candidate_logits(
    candidates: Sequence[JudgedCandidate], labels: np.ndarray, tol: float
) -> list[float]:
    """The accept rule's logits of :func:`wrong_candidates`: how close wrong matches come to
    being accepted."""
    return [c.logit for c in wrong_candidates(candidates, labels, tol)]


def score_rows(
    name: str,
    scores: Sequence[ImageScore],
    names: Sequence[str],
    threshold: float | None = None,
    causes: bool = False,
) -> Row:
    """Aggregate per-image scores into a table row (`threshold`: the accept rule's; with
    `causes`, the row counts the misses by cause)."""
    tp = sum(s.tp for s in scores)
    fp = sum(s.fp for s in scores)
    fn = sum(s.fn for s in scores)
    errors = [e for s in scores for e in s.errors]
    judged = [
        (logit, own)
        for s in scores
        for logit, own in zip(
            s.wrong_logits, s.wrong_thresholds or [threshold] * len(s.wrong_logits), strict=True
        )
    ]
    nearest = (None, None)  # a model without a rule
    if threshold is not None:
        nearest = max(judged, key=lambda lt: lt[0] - lt[1], default=(None, threshold))
    return Row(
        model=name,
        tp=tp,
        fp=fp,
        fn=fn,
        # Undefined (NaN, shown "-") where no point was given, or none was labelled.
        precision=tp / (tp + fp) if tp + fp else float("nan"),
        recall=tp / (tp + fn) if tp + fn else float("nan"),
        mean_error_px=float(np.mean(errors)) if errors else float("nan"),
        max_error_px=float(np.max(errors)) if errors else float("nan"),
        images_all_correct=float(np.mean([s.all_correct for s in scores])) if scores else 0.0,
        time_ms_median=float(np.median([s.time_ms for s in scores])) if scores else float("nan"),
        n_images=len(scores),
        failures=[n for n, s in zip(names, scores, strict=True) if not s.all_correct],
        overexposed_labels=sum(s.overexposed for s in scores),
        fn_overexposed=sum(s.fn_overexposed for s in scores),
        by_exposure=_by_exposure(scores),
        wrong_candidates=sum(len(s.wrong_logits) for s in scores),
        top_wrong_logit=nearest[0],
        threshold=nearest[1],
        misses=count_causes(c for s in scores for c in s.miss_causes) if causes else {},
        stopped=[c for s in scores for c in s.stopped],
    )


def template_peaks(
    gray: np.ndarray, templates: Sequence[np.ndarray], k: int, pool: int = 2
) -> np.ndarray:
    """The template-matching-only reference: the k best NCC peaks over the whole image.

    For each template, the whole-image NCC map (OpenCV) is average-pooled over
    ``pool x pool``; peaks are taken best first across templates, each suppressing the
    others within the smaller template side; each is then refined to sub-pixel precision
    with :func:`fgam.matcher.locate` in a window around it.

    Returns
    -------
    ndarray, shape (k', 2)
        ``(x, y)`` of up to `k` peaks, best first.
    """
    candidates = []
    radius = min(min(t.shape) for t in templates)
    for t in templates:
        th, tw = t.shape
        if th > gray.shape[0] or tw > gray.shape[1]:
            continue
        ncc = cv2.matchTemplate(gray, t, cv2.TM_CCOEFF_NORMED)
        if pool > 1:
            ncc = cv2.boxFilter(
                ncc,
                -1,
                (pool, pool),
                anchor=(0, 0),
                normalize=True,
                borderType=cv2.BORDER_REPLICATE,
            )[: 1 - pool, : 1 - pool]
        shift = (pool - 1) / 2
        work = ncc.copy()
        for _ in range(k):
            _, best, _, (j, i) = cv2.minMaxLoc(work)
            if not np.isfinite(best) or best <= -1.0:
                break
            candidates.append((float(best), j + shift + (tw - 1) / 2, i + shift + (th - 1) / 2))
            work[max(i - radius, 0) : i + radius + 1, max(j - radius, 0) : j + radius + 1] = -2.0
    candidates.sort(reverse=True)
    chosen: list[tuple[float, float]] = []
    for _, x, y in candidates:
        if all(np.hypot(x - cx, y - cy) >= radius for cx, cy in chosen):
            chosen.append((x, y))
        if len(chosen) == k:
            break
    if not chosen:
        return np.zeros((0, 2))
    big = max(max(t.shape) for t in templates)
    # The pixel peak, 1.5 px around it: where the pooled, sub-pixel peak lies.
    windows = np.array([search_window((x, y), 1.5, (big, big)) for x, y in chosen], np.float64)
    res = locate(gray, list(templates), windows, pool=pool, subpixel=True)
    pts = np.where(np.isfinite(res.points), res.points, np.asarray(chosen))
    return pts


def _timed(fn: Callable[..., np.ndarray], *args: object) -> tuple[np.ndarray, float]:
    t0 = time.perf_counter()
    out = fn(*args)
    return out, (time.perf_counter() - t0) * 1000.0


def _box_centres(model: Localizer, gray: np.ndarray) -> np.ndarray:
    return np.array([r.center for r in model.detect(gray)]).reshape(-1, 2)


def evaluate(
    dataset,
    localizer: Localizer,
    tol: float = 7.0,
    baseline: Localizer | None = None,
    references: bool = True,
    report: str | Path | None = None,
    show_progress: bool = True,
) -> list[Row]:
    """Score FGAM and the reference models of table I on a labelled test set.

    Parameters
    ----------
    dataset : fgam.dataset.Dataset
        Test images with their labelled points.
    localizer : Localizer
        The FGAM model; its detector alone gives the "modified Tiny-YOLOv3" row (box
        centres) and its templates the "template matching" row.
    tol : float
        Largest distance in px of a correct point (7 px = 1 mm in the paper).
    baseline : Localizer, optional
        A model trained with ``--arch yolov3-tiny``: its box centres give the
        "original Tiny-YOLOv3" row.
    references : bool
        Also score the reference rows (else FGAM alone).
    report : path, optional
        Directory for ``table.md``, ``table.json``, an overlay PNG of every FGAM failure
        and ``misses.json``: every label FGAM missed, with the clipped share of its patch,
        the stage that lost it and the candidate that tells how (:func:`miss_records`).

    Returns
    -------
    list of Row
        Reference rows first, then FGAM's detector alone (:data:`DETECTOR`: its ROIs,
        scored by :func:`match_rois`), FGAM last. Every row holds its recall and mean
        error per exposure class (``by_exposure``), the labels' clipped shares measured
        at the model's ``safeguards.saturation_level``.

    Raises
    ------
    DatasetError
        The dataset has no images.
    InvalidOutput
        `report` or a file in it cannot be written (checked before the evaluation).
    """
    _check_images(dataset)
    if report is not None:
        check_report(report)  # before the evaluation, not after it
    # 16-bit images read as the localizer reads a file: at its model's bit depth
    dataset = replace(dataset, bit_depth=localizer.config.bit_depth)
    models: dict[str, list[ImageScore]] = {}
    names: list[str] = []
    fgam_results: list[Result] = []
    misses: list[dict] = []
    k = localizer.k
    threshold = None if localizer.verifier is None else float(localizer.verifier.threshold)
    for rec in progress(dataset.images, desc="evaluate", enabled=show_progress):
        gray = dataset.read(rec)
        labels = dataset.points(rec)
        names.append(rec.file_name)
        guards = localizer.config.safeguards
        over = overexposed_labels(gray, labels, localizer.templates, guards)
        clipped = clipped_shares(gray, labels, localizer.templates, guards.saturation_level)
        result, judged = localizer.inspect(gray)
        fgam_results.append(result)
        preds = np.array([(p.x, p.y) for p in result.points]).reshape(-1, 2)
        score = score_image(preds, labels, tol, result.timings_ms["total"], over, clipped)
        wrong = wrong_candidates(judged, labels, tol)
        score.wrong_logits = [c.logit for c in wrong]
        score.wrong_thresholds = [c.threshold for c in wrong]
        stopped = stopped_candidates(judged, labels, tol)
        score.stopped = [{"image": rec.file_name, **c} for c in stopped]
        missed = [j for j, found in enumerate(score.found) if not found]
        score.miss_causes = miss_causes(result, judged, labels, missed, tol, threshold)
        records = miss_records(result, judged, labels, missed, clipped, score.miss_causes, tol)
        misses += [{"image": rec.file_name, **m} for m in records]
        models.setdefault("FGAM", []).append(score)
        boxes = np.array([r.box for r in result.rois]).reshape(-1, 4)
        detect_ms = sum(result.timings_ms[s] for s in ("read", "attention", "decode"))
        models.setdefault(DETECTOR, []).append(score_rois(boxes, labels, detect_ms, over, clipped))
        if not references:
            continue
        pts, ms = _timed(template_peaks, gray, localizer.templates, k, localizer.config.pool)
        models.setdefault("Template matching (ITMM) alone", []).append(
            score_image(pts, labels, tol, ms, over, clipped)
        )
        if baseline is not None:
            if baseline.config.bit_depth != localizer.config.bit_depth:  # as it reads files
                gray_b = replace(dataset, bit_depth=baseline.config.bit_depth).read(rec)
            else:
                gray_b = gray
            pts, ms = _timed(_box_centres, baseline, gray_b)
            models.setdefault("Original Tiny-YOLOv3 (box centre)", []).append(
                score_image(pts, labels, tol, ms, over, clipped)
            )
        pts, ms = _timed(_box_centres, localizer, gray)
        models.setdefault("Modified Tiny-YOLOv3 (box centre)", []).append(
            score_image(pts, labels, tol, ms, over, clipped)
        )
    order = [
        "Template matching (ITMM) alone",
        "Original Tiny-YOLOv3 (box centre)",
        "Modified Tiny-YOLOv3 (box centre)",
        DETECTOR,
        "FGAM",
    ]
    rows = [
        score_rows(m, models[m], names, threshold if m == "FGAM" else None, m == "FGAM")
        for m in order
        if m in models
    ]
    if report is not None:
        _write_report(Path(report), rows, dataset, fgam_results, misses, tol)
    return rows


def miss_records(
    result: Result,
    candidates: Sequence[JudgedCandidate],
    labels: np.ndarray,
    missed: Sequence[int],
    clipped: Sequence[float],
    causes: Sequence[str],
    tol: float,
) -> list[dict]:
    """One JSON-ready record per missed label of an image (the caller adds which image):
    where it is, the clipped share of its patch, the stage that lost it (`causes`,
    :func:`fgam.misses.miss_causes`) and the candidate :func:`fgam.misses.miss_candidate`
    picks (its distance to the label, NCC score, logit, the threshold it had to exceed and
    the checks that turned it down; None where no ROI's candidate is near it)."""
    out = []
    for j, cause in zip(missed, causes, strict=True):
        label = (float(labels[j][0]), float(labels[j][1]))
        c = miss_candidate(result, candidates, label, tol)
        nearest = None
        if c is not None:
            nearest = {
                "x": c.x,
                "y": c.y,
                "distance_px": float(np.hypot(c.x - label[0], c.y - label[1])),
                "score": c.score,
                "logit": c.logit,
                "threshold": c.threshold,
                "checks": None if c.checks is None else list(c.checks),
                "confidence": result.rois[c.roi].confidence,
            }
        out.append(
            {
                "label": list(label),
                "clipped": float(clipped[j]),
                "cause": cause,
                "candidate": nearest,
            }
        )
    return out


#: The rows :func:`format_table` splits by exposure (the issue's: FGAM, template matching
#: alone, and FGAM's detector).
EXPOSURE_ROWS = ("Template matching (ITMM) alone", DETECTOR, "FGAM")


def _num(value: float, fmt: str) -> str:
    return "-" if not np.isfinite(value) else format(value, fmt)


def format_table(rows: Sequence[Row], tol: float = 7.0) -> str:
    """The rows as Markdown: table I, the detector's ROIs, and recall by exposure.

    Table I holds the rows that give points; the detector's row (:data:`DETECTOR`) has a
    table of its own, as it is scored on ROIs; the last table splits recall and mean
    error by the clipped share of each label's patch for the rows in
    :data:`EXPOSURE_ROWS`, with each model's false positives over all images.
    """
    points = [r for r in rows if r.model != DETECTOR]
    head = (
        "| Model | TP | FP | FN | Precision | Recall | Mean error (px) | Max error (px) "
        "| Images all correct | Time (ms, median) |\n"
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|\n"
    )
    body = "".join(
        f"| {r.model} | {r.tp} | {r.fp} | {r.fn} | {_num(r.precision, '.3f')} "
        f"| {_num(r.recall, '.3f')} | {_num(r.mean_error_px, '.2f')} "
        f"| {_num(r.max_error_px, '.2f')} | {r.images_all_correct:.3f} "
        f"| {_num(r.time_ms_median, '.1f')} |\n"
        for r in points
    )
    n = rows[0].n_images if rows else 0
    foot = f"\n{n} images, a point is correct within {tol:g} px.\n"
    fgam = next((r for r in rows if r.model == "FGAM"), None)
    if fgam is not None and fgam.overexposed_labels:
        foot += (
            f"{fgam.overexposed_labels} of {fgam.tp + fgam.fn} labelled points lie under an "
            "overexposed patch, where the safeguards must give an alarm; "
            f"{fgam.fn_overexposed} of FGAM's {fgam.fn} misses are among them.\n"
        )
    if fgam is not None and fgam.threshold is not None:
        foot += f"The accept rule judged {fgam.wrong_candidates} wrong candidates (none within "
        if fgam.top_wrong_logit is None:
            foot += f"{tol:g} px of a label).\n"
        else:
            side = threshold_gap(fgam.top_wrong_logit, fgam.threshold)
            foot += (
                f"{tol:g} px of a label); the one closest to being accepted, at logit "
                f"{fgam.top_wrong_logit:.2f}, lies {side} its threshold {fgam.threshold:.2f}.\n"
            )
        if fgam.stopped:
            n = len(fgam.stopped)
            lie, its, them = ("lies", "its", "it") if n == 1 else ("lie", "their", "them")
            foot += (
                f"{n} of them {lie} above the threshold of {its} ROI, so that only the other "
                f"safeguards stop {them}: {format_stopped(fgam.stopped)}.\n"
            )
    if fgam is not None and fgam.fn:
        foot += f"FGAM's {fgam.fn} misses, by the stage that lost them: "
        foot += format_causes(fgam.misses) + ".\n"
    text = head + body + foot
    detector = next((r for r in rows if r.model == DETECTOR), None)
    if detector is not None:
        text += (
            "\n| Detector | ROIs holding a label (TP) | FP | FN | Precision | Recall "
            "| Images all correct | Time (ms, median) |\n"
            "|---|---:|---:|---:|---:|---:|---:|---:|\n"
            f"| {detector.model} | {detector.tp} | {detector.fp} | {detector.fn} "
            f"| {_num(detector.precision, '.3f')} | {_num(detector.recall, '.3f')} "
            f"| {detector.images_all_correct:.3f} | {_num(detector.time_ms_median, '.1f')} |\n"
            "\nAn ROI is right when it holds a labelled point no other ROI claims.\n"
        )
    split = [r for m in EXPOSURE_ROWS for r in rows if r.model == m and r.by_exposure]
    if split:
        text += (
            "\n| Model | Clipped share of the tip's patch | Labels | TP | FN | Recall "
            "| Mean error (px) |\n"
            "|---|---|---:|---:|---:|---:|---:|\n"
        )
        for r in split:
            for e in r.by_exposure:
                text += (
                    f"| {r.model} | {e.share} | {e.labels} | {e.tp} | {e.fn} "
                    f"| {_num(e.recall, '.3f')} | {_num(e.mean_error_px, '.2f')} |\n"
                )
            text += (
                f"| {r.model} | all (FP: {r.fp}) | {r.tp + r.fn} | {r.tp} | {r.fn} "
                f"| {_num(r.recall, '.3f')} | {_num(r.mean_error_px, '.2f')} |\n"
            )
        text += (
            "\nThe clipped share of a label is the fraction of pixels at or above the model's "
            "saturation level in the patch of its best-matching template centred on it.\n"
        )
    return text


def _finite_or_none(value: object) -> object:
    if isinstance(value, float) and not np.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: _finite_or_none(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_finite_or_none(v) for v in value]
    return value


def rows_json(rows: Sequence[Row]) -> str:
    """The rows as a JSON list, a figure that does not exist (NaN) written as null."""
    return json.dumps([_finite_or_none(asdict(r)) for r in rows], indent=2, allow_nan=False)


#: Files of a report, beside its ``failures/`` folder of overlays.
REPORT_FILES = ("table.md", "table.json", "misses.json")


def check_report(report: str | Path) -> Path:
    """Check, before an evaluation, that its report can be written to the folder `report`.

    Raises
    ------
    InvalidOutput
        `report` is a file, or one of its :data:`REPORT_FILES` or its ``failures/`` is in
        the way (a folder for a file, or a file for the folder), or it is not writable.
    """
    root = check_writable(report, directory=True)
    for name in REPORT_FILES:
        check_writable(root / name)
    check_writable(root / "failures", directory=True)
    return root


def _check_images(dataset: Dataset, source: str | Path | None = None) -> None:
    """Refuse a dataset with no images: there is nothing to evaluate."""
    if not dataset.images:
        what = "the dataset" if source is None else str(source)
        raise DatasetError([f"{what} lists no images: there is nothing to evaluate"])


def failure_overlay_names(file_names: Sequence[str]) -> dict[str, str]:
    """The overlay name in ``failures/`` of each failing image: readable, and one per image.

    A name is the image's path in the dataset with its folders joined by ``__`` and
    ``.png`` added (``a/x.png`` gives ``a__x.png``, ``b/x.bmp`` gives ``b__x.bmp.png``),
    ``.`` and ``..`` left out. A name already given (on a case-blind file system too) gets
    ``~2``, ``~3``, ... before its ``.png``.

    Examples
    --------
    >>> failure_overlay_names(["a/x.png", "b/x.png", "a__x.png", "x.bmp"])
    {'a/x.png': 'a__x.png', 'b/x.png': 'b__x.png', 'a__x.png': 'a__x~2.png', 'x.bmp': 'x.bmp.png'}
    """
    names: dict[str, str] = {}
    taken: set[str] = set()
    for file_name in file_names:
        parts = [p for p in re.split(r"[\\/]+", file_name) if p not in ("", ".", "..")]
        parts = parts or ["image"]
        if parts[-1].lower().endswith(".png"):
            parts[-1] = parts[-1][: -len(".png")] or "image"
        base = "__".join(parts)
        name, n = base + ".png", 1
        while name.lower() in taken:
            n += 1
            name = f"{base}~{n}.png"
        taken.add(name.lower())
        names[file_name] = name
    return names


def _write_report(
    root: Path, rows, dataset, results: list[Result], misses: list[dict], tol: float
) -> None:
    root.mkdir(parents=True, exist_ok=True)
    atomic_write_text(root / "table.md", format_table(rows, tol))
    atomic_write_text(root / "table.json", rows_json(rows) + "\n")
    text = json.dumps(_finite_or_none(misses), indent=2, allow_nan=False)
    atomic_write_text(root / "misses.json", text + "\n")
    fgam_row = next((r for r in rows if r.model == "FGAM"), None)
    failed = set(fgam_row.failures) if fgam_row is not None else set()
    names = failure_overlay_names([r.file_name for r in dataset.images if r.file_name in failed])
    for rec, result in zip(dataset.images, results, strict=True):
        if rec.file_name in failed:
            labels = dataset.points(rec)
            path = root / "failures" / names[rec.file_name]
            write_overlay(path, dataset.read(rec), result, labels)


def evaluate_command(args: argparse.Namespace) -> int:
    """``fgam evaluate``: print table I for a test set."""
    dataset = load_coco(args.data)
    check_not_review(dataset, args.data)
    _check_images(dataset, args.data)
    localizer = Localizer.load(args.model)
    sizes = Counter((r.height, r.width) for r in dataset.images)
    for size, n in sorted(sizes.items()):
        warning = camera_mismatch(size, localizer.config.image_size)
        if warning is not None:
            what = warning.replace("the image is", f"{n} of the {len(dataset.images)} images are")
            print(f"fgam evaluate: warning: {what}", file=sys.stderr)
    baseline = Localizer.load(args.baseline) if args.baseline else None
    rows = evaluate(
        dataset,
        localizer,
        tol=args.tol,
        baseline=baseline,
        references=not args.no_references,
        report=args.report,
    )
    if args.json:
        print(rows_json(rows))
    else:
        print(format_table(rows, args.tol), end="")
        if args.report:
            print(f"report written to {args.report}")
    return 0
