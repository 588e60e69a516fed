"""Why a labelled point was missed: the stage of the pipeline that lost it.

For a line engineer whose model misses tips, what to do depends on where they are lost: a
detector that boxes nothing there wants more (or more varied) training images; an NCC
that finds no peak on the tip wants other templates; a rule that turns a right candidate
down is keeping the margin it was fitted with. :func:`miss_cause` names the stage from
what :meth:`fgam.Localizer.inspect` gives for the image.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Iterable, Sequence

import numpy as np

from fgam.errors import InvalidArgument
from fgam.types import JudgedCandidate, Result

__all__ = [
    "MISS_CAUSES",
    "miss_cause",
    "miss_causes",
    "miss_candidate",
    "count_causes",
    "format_causes",
]

#: The causes, in the pipeline's order, with how a report names them.
MISS_CAUSES: dict[str, str] = {
    "no_roi": "no ROI holds it",
    "no_candidate": "no candidate within the tolerance",
    "out_of_reach": "its candidate beyond the network's reach",
    "rule": "its candidate turned down by the accept rule",
    "safeguard": "its point turned down by another safeguard",
}


def _holds(box: Sequence[float], point: tuple[float, float]) -> bool:
    return box[0] <= point[0] <= box[2] and box[1] <= point[1] <= box[3]


def _rois_holding(result: Result, point: tuple[float, float]) -> list[int]:
    """Indices in ``result.rois`` of the ROIs whose box holds `point`."""
    return [i for i, roi in enumerate(result.rois) if _holds(roi.box, point)]


def miss_cause(
    result: Result,
    candidates: Sequence[JudgedCandidate],
    label: tuple[float, float],
    tol: float,
    threshold: float | None,
) -> str:
    """The key of :data:`MISS_CAUSES` for a labelled point that `result` does not give.

    Parameters
    ----------
    result, candidates
        What :meth:`fgam.Localizer.inspect` returned for the image.
    label : (x, y)
        The missed point.
    tol : float
        Distance in px within which a candidate is right.
    threshold : float or None
        The accept rule's threshold (None: a model without a rule, whose candidates are
        not judged; its one peak per ROI is then read from ``result.rejected``). A
        candidate's own ``threshold``, where it has one, counts instead (a fill ROI's
        candidates must clear more).

    Returns
    -------
    str
        ``no_roi`` when no ROI's box holds the label; ``no_candidate`` when no candidate of
        those ROIs lies within `tol` of it; ``out_of_reach`` when the right ones lie beyond
        the network's reach (no logit); ``rule`` when the rule gives none of them a logit
        above its threshold; ``safeguard`` when one passed the rule (or, without a rule,
        was the ROI's peak) and another check turned the point down.
    """
    held = _rois_holding(result, label)
    if not held:
        return "no_roi"

    def near(x: float, y: float) -> bool:
        return bool(np.hypot(x - label[0], y - label[1]) <= tol)

    if threshold is None:
        boxes = [result.rois[i].box for i in held]
        right = [r for r in result.rejected if r.box in boxes and near(r.x, r.y)]
        return "safeguard" if right else "no_candidate"
    right = [c for c in candidates if c.roi in held and near(c.x, c.y)]
    if not right:
        return "no_candidate"
    judged = [c for c in right if c.logit is not None]
    if not judged:
        return "out_of_reach"
    passed = any(c.logit > (threshold if c.threshold is None else c.threshold) for c in judged)
    return "safeguard" if passed else "rule"


def miss_causes(
    result: Result,
    candidates: Sequence[JudgedCandidate],
    labels: np.ndarray,
    missed: Iterable[int],
    tol: float,
    threshold: float | None,
) -> list[str]:
    """:func:`miss_cause` of each label of ``(m, 2)`` `labels` whose index is in `missed`."""
    return [
        miss_cause(result, candidates, (float(labels[j][0]), float(labels[j][1])), tol, threshold)
        for j in missed
    ]


def miss_candidate(
    result: Result,
    candidates: Sequence[JudgedCandidate],
    label: tuple[float, float],
    tol: float,
) -> JudgedCandidate | None:
    """The candidate that tells what happened to a missed label, or None (no ROI holds it,
    or its ROIs gave no candidate).

    Among the candidates of the ROIs whose box holds `label`: of those within `tol` px,
    the one the rule scores highest (one without a logit last, the nearest first among
    equals); with none within `tol`, the nearest.
    """
    held = set(_rois_holding(result, label))
    mine = [c for c in candidates if c.roi in held]
    if not mine:
        return None

    def dist(c: JudgedCandidate) -> float:
        return float(np.hypot(c.x - label[0], c.y - label[1]))

    right = [c for c in mine if dist(c) <= tol]
    if right:
        return max(right, key=lambda c: (c.logit is not None, c.logit or 0.0, -dist(c)))
    return min(mine, key=dist)


def count_causes(causes: Iterable[str]) -> dict[str, int]:
    """How many misses each cause has, every one of :data:`MISS_CAUSES` named (0 or more)."""
    counts = Counter(causes)
    unknown = set(counts) - set(MISS_CAUSES)
    if unknown:
        raise InvalidArgument(f"unknown miss cause(s) {sorted(unknown)}")
    return {key: counts.get(key, 0) for key in MISS_CAUSES}


def format_causes(counts: dict[str, int]) -> str:
    """``"3 no ROI holds it, 1 its candidate turned down by the accept rule"``: the causes
    that occur, in the pipeline's order ("none" when there is no miss)."""
    parts = [f"{n} {MISS_CAUSES[key]}" for key, n in counts.items() if n]
    return ", ".join(parts) if parts else "none"
