"""The accept rule: a verifier fitted on right and wrong candidate points alike.

The matcher gives a few well-separated NCC peaks per ROI (its candidates). Each candidate
is described by a handful of features, and a logistic model of those features, fitted on
the training images, says how likely it is to be the labelled point:

``ncc``
    the candidate's pooled NCC score;
``rival``
    the best other candidate's score in the same search window over this one's (0: none);
``net_dist``
    its distance from the point the attention network predicts, over the fitted radius
    within which the two must agree;
``context``
    NCC of a patch twice the template's size around it with the mean of such patches
    around the training tips (what the surroundings of a tip look like): of any
    orientation, the best of them, in rules fitted now (``any_context``); of the matched
    template's orientation in rules fitted before;
``step``
    how far the sub-pixel refiner moves it (px; 0 without a refiner);
``glare_ncc``
    NCC of the template-sized patch at the point with the template whose brightest pixels
    are flattened as the patch is clipped (:func:`fgam.glare.flatten_brightest`): what a
    tip under glare looks like; plain NCC at the point where nothing is clipped;
``clipped``
    the share of that patch at the clip level or above.

The logit is held to the direction each feature must pull in (:data:`WEIGHT_SIGNS`): a higher
NCC, glare NCC or context score never lowers it; a stronger rival, a longer distance from the
network's point or a longer refiner step never raises it. A weight the data would give the
other sign (features that move together can do that) is held at zero instead, so that the
rule cannot learn to prefer worse matches from the quirks of a hundred training images. The
clipped share is evidence neither way: its weight is free, and says how much of what a
glare takes from the other scores the rule gives back, fitted on training images with
glare laid over them as well (:func:`fgam.train.acceptance.fit_acceptance`). Rules fitted
before the glare features score the first five alone (:data:`LEGACY_FEATURES`).

The fit (:func:`fit_verifier`) takes positives (candidates within the tolerance of a label)
and negatives (every other candidate: rival peaks in the windows, matches in detector
boxes that hold no label, peaks on distractors the detector fires on at low confidence),
cross-validates over whole images, and sets the threshold above every held-out negative
with a margin, so that the rule gives no false accept in cross-validation, and at logit 0
at least (:data:`MIN_THRESHOLD`). Its figures are
kept with the rule in the model's ``fgam.json``.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from fgam._atomic import atomic_write_with
from fgam.errors import InvalidArgument, InvalidModel
from fgam.glare import flatten_brightest
from fgam.refine import Refiner
from fgam.templates import cut_patch, ncc, ncc_with_unit, unit_dot, unit_vector
from fgam.types import patch_box

__all__ = [
    "FEATURES",
    "LEGACY_FEATURES",
    "FILL_MARGIN",
    "MIN_THRESHOLD",
    "fill_margin",
    "WEIGHT_SIGNS",
    "weight_signs",
    "Candidate",
    "describe_candidates",
    "describe_refined",
    "glare_features",
    "refine_candidates",
    "Verifier",
    "context_score",
    "best_context_score",
    "unit_context",
    "fit_verifier",
    "build_context_templates",
    "load_context",
    "save_context",
]

#: Feature names, in the order :func:`candidate_features` gives them.
FEATURES = ("ncc", "rival", "net_dist", "context", "step", "glare_ncc", "clipped")

#: The features of rules fitted before the glare features (fgam.json format 5 and older).
LEGACY_FEATURES = FEATURES[:5]

#: Margin, in logit units, between the highest held-out negative and the threshold.
LOGIT_MARGIN = 1.0

#: The lowest threshold a fit gives: a candidate the rule finds likelier wrong than right
#: (logit 0 or below) is never accepted, however few wrong candidates the training images
#: held to set the threshold.
MIN_THRESHOLD = 0.0

#: Logit units more that a candidate must clear in the least sure ROI the localizer
#: searches (a fill ROI at ``ModelConfig.fill_confidence``): such boxes lie on what looks
#: like a tip more often than the rule's fit saw (see :func:`fill_margin`).
FILL_MARGIN = 1.0

#: Sign each weight of the logistic rule must have: those of :data:`FEATURES`, then of
#: ``net_dist`` squared (+1: not negative, -1: not positive, 0: free).
WEIGHT_SIGNS = (1, -1, -1, 1, -1, 1, 0, -1)


def fill_margin(confidence: float, sure: float, floor: float | None) -> float:
    """What a candidate must clear beyond the rule's threshold in an ROI of `confidence`.

    Nothing in an ROI at or above `sure` (``ModelConfig.confidence``); below it, a margin
    that grows as the detector's confidence falls, to :data:`FILL_MARGIN` at `floor`
    (``ModelConfig.fill_confidence``) and below: a box the detector is nearly sure of is
    held nearly as any sure one, a box it barely kept (where a fill once gave a wrong
    point, at confidence 0.27) by the whole margin.
    """
    if confidence >= sure:
        return 0.0
    if floor is None or floor >= sure:
        return FILL_MARGIN
    return FILL_MARGIN * min(1.0, (sure - confidence) / (sure - floor))


def weight_signs(features: Sequence[str]) -> tuple[int, ...]:
    """:data:`WEIGHT_SIGNS` of a rule over `features` (a subset of :data:`FEATURES`)."""
    return tuple(WEIGHT_SIGNS[FEATURES.index(f)] for f in features) + (WEIGHT_SIGNS[-1],)


@dataclass(frozen=True)
class Candidate:
    """One candidate point of an ROI with what the verifier looks at.

    Attributes
    ----------
    ncc_point : (x, y)
        The matcher's sub-pixel peak, full-image coordinates.
    point : (x, y)
        The point reported: `ncc_point` after the refiner, when there is one.
    template : int
        Index of the template that matched.
    score : float
        Pooled NCC at the peak.
    step : float
        Length in px of the refiner's correction (0 without a refiner).
    refine_failed : bool
        The model has a refiner and it could not run here (a flat patch).
    features : numpy.ndarray or None
        ``(len(FEATURES),)`` float64 in the order of :data:`FEATURES`; None for a candidate
        not described (yet, or beyond the `reach` of :func:`describe_candidates`).
    in_reach : bool
        False for a candidate beyond that reach: it is never refined nor described.
    """

    ncc_point: tuple[float, float]
    point: tuple[float, float]
    template: int
    score: float
    step: float
    refine_failed: bool
    features: np.ndarray | None
    in_reach: bool = True


def _clipped(
    gray: np.ndarray, point: tuple[float, float], shape: tuple[int, int], level: int | None
) -> bool:
    """Whether the pixels a bilinear `shape` patch at `point` reads hold one at or above
    `level` (None: no)."""
    if level is None:
        return False
    x0, y0, x1, y1 = patch_box(point, shape, bilinear=True, image_shape=gray.shape)
    return bool((gray[y0:y1, x0:x1] >= level).any())


def describe_candidates(
    gray: np.ndarray,
    points: np.ndarray,
    scores: np.ndarray,
    templates: np.ndarray,
    net_point: tuple[float, float] | None,
    refiner: Refiner | None,
    contexts: Sequence[np.ndarray],
    point_radius: float,
    mask_level: int | None = None,
    reach: float | None = None,
    any_context: bool = False,
    *,
    template_images: Sequence[np.ndarray] | None = None,
    clip_level: int = 250,
) -> list[Candidate]:
    """Refine and describe the matcher's candidates of one ROI.

    :func:`refine_candidates`, then :func:`describe_refined`.

    Parameters
    ----------
    gray : numpy.ndarray
        The uint8 image.
    points, scores, templates : numpy.ndarray
        One ROI's row of ``LocateResult.candidate_points`` ``(m, 2)``,
        ``candidate_scores`` ``(m,)`` and ``candidate_templates`` ``(m,)``; padding
        (``-inf`` scores) is skipped.
    net_point : (x, y) or None
        The network's point for the ROI.
    refiner : Refiner or None
    contexts : sequence of numpy.ndarray
        :func:`unit_context` of each template's context template.
    point_radius : float
        Unit of the ``net_dist`` feature.
    mask_level : int, optional
        With masked matching, the clip level: the refiner, which reads every pixel of the
        patch, is not applied where the patch holds a clipped pixel (the NCC point stays).
    reach : float, optional
        A candidate whose NCC point lies farther than this from `net_point` is returned
        unrefined and with ``features`` None (it cannot be accepted: give the agreement
        radius plus the longest trusted refiner step). Default: describe every one.
    any_context : bool
        The ``context`` feature is the best over every orientation's context template,
        not the matched template's alone (:attr:`Verifier.any_context`).
    template_images : sequence of numpy.ndarray, optional
        The matcher's templates, for the ``glare_ncc`` and ``clipped`` features (NaN
        without them: rules over :data:`LEGACY_FEATURES` alone can score such candidates).
    clip_level : int
        Grey level from which a pixel counts as clipped
        (``Safeguards.saturation_level``).

    Returns
    -------
    list of Candidate
        In the matcher's order (decreasing NCC score).
    """
    refined = refine_candidates(
        gray, points, scores, templates, net_point, refiner, mask_level, reach
    )
    return describe_refined(
        gray,
        refined,
        net_point,
        contexts,
        point_radius,
        any_context,
        template_images=template_images,
        clip_level=clip_level,
    )


def refine_candidates(
    gray: np.ndarray,
    points: np.ndarray,
    scores: np.ndarray,
    templates: np.ndarray,
    net_point: tuple[float, float] | None,
    refiner: Refiner | None,
    mask_level: int | None = None,
    reach: float | None = None,
) -> list[Candidate]:
    """The matcher's candidates of one ROI with the refiner applied, not yet described.

    Parameters are those of :func:`describe_candidates`. Every returned candidate has
    ``features`` None; those beyond `reach` are left unrefined with ``in_reach`` False.
    """
    out = []
    for j in range(len(scores)):
        if not np.isfinite(scores[j]):
            continue
        ncc_point = (float(points[j, 0]), float(points[j, 1]))
        tidx, score = int(templates[j]), float(scores[j])
        if reach is not None and net_point is not None:
            dist = float(np.hypot(ncc_point[0] - net_point[0], ncc_point[1] - net_point[1]))
            if dist > reach:
                out.append(Candidate(ncc_point, ncc_point, tidx, score, 0.0, False, None, False))
                continue
        point, step, failed = ncc_point, 0.0, False
        if refiner is not None and not _clipped(gray, ncc_point, refiner.shapes[tidx], mask_level):
            refined = refiner.refine(gray, ncc_point, tidx)
            if refined is None:
                failed = True
            else:
                point, step = refined
        out.append(Candidate(ncc_point, point, tidx, score, step, failed, None))
    return out


def describe_refined(
    gray: np.ndarray,
    candidates: Sequence[Candidate],
    net_point: tuple[float, float] | None,
    contexts: Sequence[np.ndarray],
    point_radius: float,
    any_context: bool = False,
    *,
    template_images: Sequence[np.ndarray] | None = None,
    clip_level: int = 250,
) -> list[Candidate]:
    """:func:`refine_candidates`' candidates with the verifier's features (in reach only).

    A candidate's rival is the best score among the ROI's other candidates; its context is
    scored against every one of `contexts` with `any_context`, else against its template's;
    its glare features against its template in `template_images` (NaN without them).
    """
    out = []
    for j, c in enumerate(candidates):
        if not c.in_reach:
            out.append(c)
            continue
        rival = max((q.score for i, q in enumerate(candidates) if i != j), default=float("-inf"))
        units = contexts if any_context else [contexts[c.template]]
        features = candidate_features(
            gray,
            c.point,
            c.score,
            rival,
            net_point,
            c.step,
            units,
            point_radius,
            None if template_images is None else template_images[c.template],
            clip_level,
        )
        out.append(dataclasses.replace(c, features=features))
    return out


def context_shape(template_shape: tuple[int, int]) -> tuple[int, int]:
    """Shape of the context patch around a template of `template_shape`: twice its sides."""
    return (2 * int(template_shape[0]), 2 * int(template_shape[1]))


def unit_context(context: np.ndarray) -> np.ndarray:
    """`context` made zero-mean and unit-norm (float64, same shape), as scoring takes it."""
    return unit_vector(context).reshape(np.shape(context))


def context_score(gray: np.ndarray, point: tuple[float, float], unit: np.ndarray) -> float:
    """NCC of the patch of ``unit.shape`` centred on `point` with a :func:`unit_context`."""
    return ncc_with_unit(cut_patch(gray, point, unit.shape), unit)


def best_context_score(
    gray: np.ndarray, point: tuple[float, float], units: Sequence[np.ndarray]
) -> float:
    """The highest :func:`context_score` over `units`, each patch shape cut once."""
    best = float("-inf")
    for shape in dict.fromkeys(u.shape for u in units):
        patch = unit_vector(cut_patch(gray, point, shape))
        for u in units:
            if u.shape == shape:
                best = max(best, unit_dot(patch, u.ravel()))
    return best


def build_context_templates(
    images: Sequence[np.ndarray],
    points: Sequence[np.ndarray],
    members: Sequence[Sequence[tuple[int, int]]],
    template_shapes: Sequence[tuple[int, int]],
) -> list[np.ndarray]:
    """Mean context patch of each orientation's training tips.

    Parameters
    ----------
    images, points
        The training images and their ``(m_i, 2)`` labelled points.
    members : sequence of sequence of (image index, point index)
        The tips of each orientation (``OrientationTemplate.members``).
    template_shapes : sequence of (h, w)
        The template of each orientation.

    Returns
    -------
    list of numpy.ndarray
        float32, :func:`context_shape` of each template.
    """
    out = []
    for group, shape in zip(members, template_shapes, strict=True):
        size = context_shape(shape)
        patches = [cut_patch(images[i], points[i][j], size) for i, j in group]
        out.append(np.mean(patches, axis=0).astype(np.float32))
    return out


@dataclass
class Verifier:
    """A fitted logistic accept rule over :data:`FEATURES` (or :data:`LEGACY_FEATURES`).

    Attributes
    ----------
    mean, scale : tuple of float
        Standardisation of each feature.
    weights : tuple of float
        Logistic weights of the standardised features, then of ``net_dist`` squared.
    bias : float
    threshold : float
        A candidate is accepted when its logit is above this.
    point_radius : float
        Px within which the matched point must agree with the network's point (also the
        ``net_dist`` unit).
    contexts : list of numpy.ndarray
        Context templates, one per template (see :func:`build_context_templates`).
    cv : dict
        Cross-validated figures of the fit (positives, negatives, false accepts and
        rejects at the threshold, ...).
    any_context : bool
        The ``context`` feature is the best over every orientation's context template
        (False in rules fitted before it was: the matched template's alone).
    features : tuple of str
        The features it weighs, in the order of `mean`, `scale` and `weights`:
        :data:`FEATURES`, or :data:`LEGACY_FEATURES` in rules fitted before the glare
        features.
    """

    mean: tuple[float, ...]
    scale: tuple[float, ...]
    weights: tuple[float, ...]
    bias: float
    threshold: float
    point_radius: float
    contexts: list[np.ndarray] = field(default_factory=list, repr=False)
    cv: dict[str, Any] = field(default_factory=dict)
    any_context: bool = False
    features: tuple[str, ...] = FEATURES
    unit_contexts: list[np.ndarray] = field(init=False, repr=False)

    def __post_init__(self) -> None:
        self.unit_contexts = [unit_context(c) for c in self.contexts]
        self.features = tuple(self.features)
        if self.features not in (FEATURES, LEGACY_FEATURES):
            raise InvalidModel(_unknown_features(list(self.features)))
        self._columns = [FEATURES.index(f) for f in self.features]
        n = len(self.features)
        if len(self.mean) != n or len(self.scale) != n or len(self.weights) != n + 1:
            raise InvalidModel(
                f"the verifier needs {n} means and scales and {n + 1} weights, got "
                f"{len(self.mean)}, {len(self.scale)} and {len(self.weights)}"
            )
        values = [*self.mean, *self.scale, *self.weights, self.bias, self.threshold]
        if not all(np.isfinite(v) for v in values) or min(self.scale) <= 0:
            raise InvalidModel("the verifier's numbers must be finite, its scales positive")
        if not (np.isfinite(self.point_radius) and self.point_radius > 0):
            raise InvalidModel(f"point_radius must be positive, got {self.point_radius}")

    def logit(self, features: np.ndarray) -> np.ndarray:
        """Logits of ``(n, len(FEATURES))`` features (higher: more likely right).

        Raises
        ------
        ValueError
            A feature the rule weighs is NaN (described without the templates).
        """
        x = np.atleast_2d(features)[:, self._columns]
        if np.isnan(x).any():
            raise InvalidArgument("a candidate lacks a feature the rule weighs (NaN)")
        design = _design(x, self.mean, self.scale, self.features.index("net_dist"))
        return design @ np.asarray(self.weights) + float(self.bias)

    def accepts(self, features: np.ndarray) -> np.ndarray:
        """Boolean ``(n,)``: which candidates the rule accepts."""
        return self.logit(features) > self.threshold

    def to_dict(self) -> dict[str, Any]:
        """The rule as plain JSON types (the context templates are stored apart)."""
        return {
            "features": list(self.features),
            "mean": [float(v) for v in self.mean],
            "scale": [float(v) for v in self.scale],
            "weights": [float(v) for v in self.weights],
            "bias": float(self.bias),
            "threshold": float(self.threshold),
            "point_radius": float(self.point_radius),
            "any_context": bool(self.any_context),
            "cv": self.cv,
        }

    @classmethod
    def from_dict(cls, data: Any, contexts: list[np.ndarray]) -> Verifier:
        """Inverse of :meth:`to_dict`; raises :class:`InvalidModel` on bad fields."""
        if not isinstance(data, dict):
            raise InvalidModel("verifier must be a JSON object")
        names = data.get("features")
        if not isinstance(names, list) or tuple(names) not in (FEATURES, LEGACY_FEATURES):
            raise InvalidModel(_unknown_features(names))
        try:
            return cls(
                mean=tuple(_number(v) for v in data["mean"]),
                scale=tuple(_number(v) for v in data["scale"]),
                weights=tuple(_number(v) for v in data["weights"]),
                bias=_number(data["bias"]),
                threshold=_number(data["threshold"]),
                point_radius=_number(data["point_radius"]),
                contexts=contexts,
                cv=dict(data.get("cv", {})),
                any_context=_flag(data.get("any_context", False)),
                features=tuple(names),
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise InvalidModel(f"verifier is malformed: {exc}") from exc


def _unknown_features(names: Any) -> str:
    return (
        f"verifier features {names!r} are not this fgam's {list(FEATURES)} (or, in rules "
        f"fitted before the glare features, {list(LEGACY_FEATURES)})"
    )


def _flag(v: Any) -> bool:
    if not isinstance(v, bool):
        raise TypeError(f"any_context must be true or false, got {v!r}")
    return v


def _number(v: Any) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise TypeError(f"expected a number, got {v!r}")
    return float(v)


def candidate_features(
    gray: np.ndarray,
    point: tuple[float, float],
    score: float,
    rival: float,
    net_point: tuple[float, float] | None,
    step: float,
    contexts: Sequence[np.ndarray],
    point_radius: float,
    template: np.ndarray | None = None,
    clip_level: int = 250,
) -> np.ndarray:
    """Features of :data:`FEATURES` for one candidate.

    `contexts` are the :func:`unit_context` templates it is scored against (the best
    counts); `rival` is the best other candidate's score in the window (-inf: none);
    without a network point the distance counts as the full radius. `template` is the
    matched template, for :func:`glare_features` (both NaN without it).
    """
    ratio = rival / score if np.isfinite(rival) and score > 0 else 0.0
    if net_point is None:
        dist = 1.0
    else:
        dist = float(np.hypot(point[0] - net_point[0], point[1] - net_point[1])) / point_radius
    glare = (
        (float("nan"), float("nan"))
        if template is None
        else glare_features(gray, point, template, clip_level)
    )
    return np.array(
        [score, max(ratio, 0.0), dist, best_context_score(gray, point, contexts), step, *glare],
        np.float64,
    )


def glare_features(
    gray: np.ndarray, point: tuple[float, float], template: np.ndarray, clip_level: int
) -> tuple[float, float]:
    """``glare_ncc`` and ``clipped`` of a point: the template-sized patch (bilinear) at
    `point` against `template` with as large a share of its brightest pixels flattened as
    the patch holds at `clip_level` or above, and that share."""
    patch = cut_patch(gray, point, template.shape)
    share = float(np.count_nonzero(patch >= clip_level)) / patch.size
    reference = flatten_brightest(template, share) if share > 0 else template
    return ncc(patch, reference), share


def _design(
    x: np.ndarray, mean: Sequence[float], scale: Sequence[float], net_dist: int
) -> np.ndarray:
    """Standardised features, then ``net_dist`` (column `net_dist` of `x`) squared."""
    z = (x - np.asarray(mean)) / np.asarray(scale)
    dist = x[:, net_dist]
    return np.concatenate([z, dist[:, None] ** 2], axis=1)


def _sigmoid(logit: np.ndarray) -> np.ndarray:
    return 1.0 / (1.0 + np.exp(-np.clip(logit, -30, 30)))


def _newton_logistic(
    a: np.ndarray, y: np.ndarray, sw: np.ndarray, reg: np.ndarray, iters: int
) -> np.ndarray:
    """Penalised, weighted logistic regression on the columns of `a`, by Newton steps."""
    w = np.zeros(a.shape[1])
    for _ in range(iters):
        p = _sigmoid(a @ w)
        grad = a.T @ (sw * (p - y)) + reg * w
        hess = (a * (sw * p * (1 - p))[:, None]).T @ a + np.diag(reg)
        step = np.linalg.solve(hess, grad)
        w -= step
        if float(np.abs(step).max()) < 1e-8:
            break
    return w


def _fit_logistic(
    x: np.ndarray,
    y: np.ndarray,
    penalty: float,
    iters: int = 50,
    signs: Sequence[int] | None = None,
) -> np.ndarray:
    """Weights (last one the bias) of an L2-penalised logistic regression, by Newton steps.

    Positives and negatives are weighted to equal total weight, so the rarer class counts.
    With `signs` (one per column of `x`: +1, -1, or 0 for free) the weights keep them: a
    weight that would take the other sign is held at zero, the worst first, and one held
    is let go again where the loss would fall by moving it the allowed way (the optimum
    under the constraints).
    """
    a = np.concatenate([x, np.ones((len(x), 1))], axis=1)
    pos = max(int(y.sum()), 1)
    neg = max(int(len(y) - y.sum()), 1)
    sw = np.where(y > 0, 0.5 / pos, 0.5 / neg) * len(y)
    reg = np.full(a.shape[1], penalty)
    reg[-1] = 1e-6
    sign = np.zeros(a.shape[1]) if signs is None else np.append(np.asarray(signs, float), 0.0)
    held = np.zeros(a.shape[1], bool)
    for _ in range(4 * a.shape[1]):
        free = ~held
        w = np.zeros(a.shape[1])
        w[free] = _newton_logistic(a[:, free], y, sw, reg[free], iters)
        wrong = free & (sign * w < 0)
        if wrong.any():
            held[int(np.argmin(np.where(wrong, sign * w, np.inf)))] = True
            continue
        grad = a.T @ (sw * (_sigmoid(a @ w) - y))
        release = held & (sign * grad < 0)  # the loss falls by moving these the allowed way
        if not release.any():
            break
        held[int(np.argmin(np.where(release, sign * grad, np.inf)))] = False
    return w


@dataclass(frozen=True)
class VerifierFit:
    """Outcome of :func:`fit_verifier`: the rule, or None with the reason.

    Attributes
    ----------
    verifier : Verifier or None
    reason : str
    held_out : numpy.ndarray or None
        ``(n,)`` each candidate's cross-validated logit (from the rule fitted without its
        image's fold), in the order of the fit's input; the threshold lies `margin` above
        the highest negative's. None when no rule was fitted.
    """

    verifier: Verifier | None
    reason: str
    held_out: np.ndarray | None = None


def fit_verifier(
    features: np.ndarray,
    labels: np.ndarray,
    groups: np.ndarray,
    point_radius: float,
    contexts: list[np.ndarray],
    n_folds: int = 5,
    penalties: Sequence[float] = (0.1, 1.0, 10.0),
    margin: float = LOGIT_MARGIN,
    seed: int = 0,
    any_context: bool = False,
    names: Sequence[str] = FEATURES,
) -> VerifierFit:
    """Fit the accept rule on labelled candidates, cross-validated over whole images.

    Parameters
    ----------
    features : numpy.ndarray
        ``(n, len(FEATURES))`` candidate features.
    labels : numpy.ndarray
        ``(n,)`` 1 for a right candidate (within the tolerance of a label), 0 otherwise.
    groups : numpy.ndarray
        ``(n,)`` image of each candidate: a fold's images never help fit the rule that
        scores them.
    point_radius : float
        The radius that ``net_dist`` is measured in.
    contexts : list of numpy.ndarray
        Context templates, stored with the rule.
    n_folds : int
        Folds over images (fewer when there are fewer images).
    penalties : sequence of float
        L2 penalties tried; the one with the best held-out log-loss is kept.
    margin : float
        Logit units between the highest held-out negative and the threshold.
    any_context : bool
        How the ``context`` feature was computed (:attr:`Verifier.any_context`).
    names : sequence of str
        The features the rule weighs (:attr:`Verifier.features`), taken from the columns
        of `features`.

    Returns
    -------
    VerifierFit
        The rule fitted on every candidate with the threshold from cross-validation, and
        its figures in ``verifier.cv``; None when there are no positives.
    """
    names = tuple(names)
    x = np.asarray(features, np.float64)[:, [FEATURES.index(f) for f in names]]
    signs = weight_signs(names)
    y = np.asarray(labels, np.float64)
    g = np.asarray(groups)
    n_pos, n_neg = int(y.sum()), int(len(y) - y.sum())
    if n_pos == 0:
        return VerifierFit(None, "no candidate lies within the tolerance of a label")
    images = np.unique(g)
    folds = min(n_folds, len(images))
    order = np.random.default_rng(seed).permutation(images)
    fold_of_image = {img: i % folds for i, img in enumerate(order)}
    fold = np.array([fold_of_image[v] for v in g])
    mean = x.mean(axis=0)
    scale = np.maximum(x.std(axis=0), 1e-6)
    design = _design(x, mean, scale, names.index("net_dist"))
    best = None
    for penalty in penalties:
        held = np.empty(len(y))
        for f in range(folds):
            test = fold == f
            train = ~test
            if folds > 1 and y[train].sum() > 0:
                w = _fit_logistic(design[train], y[train], penalty, signs=signs)
            else:
                w = _fit_logistic(design, y, penalty, signs=signs)
            held[test] = design[test] @ w[:-1] + w[-1]
        p = _sigmoid(held)
        loss = -float(
            np.mean(y * np.log(np.maximum(p, 1e-12)) + (1 - y) * np.log(np.maximum(1 - p, 1e-12)))
        )
        if best is None or loss < best[0]:
            best = (loss, penalty, held)
    loss, penalty, held = best
    top_negative = float(held[y == 0].max()) if n_neg else float(held[y > 0].min()) - margin
    threshold = max(top_negative + margin, MIN_THRESHOLD)
    w = _fit_logistic(design, y, penalty, signs=signs)
    false_accepts = int(np.sum((held > threshold) & (y == 0)))
    false_rejects = int(np.sum((held <= threshold) & (y > 0)))
    cv = {
        "folds": int(folds),
        "images": int(len(images)),
        "positives": n_pos,
        "negatives": n_neg,
        "penalty": float(penalty),
        "log_loss": round(loss, 4),
        "threshold": round(threshold, 4),
        "margin": float(margin),
        "highest_negative_logit": round(top_negative, 4),
        "false_accepts": false_accepts,
        "false_rejects": false_rejects,
        "recall": round(1.0 - false_rejects / n_pos, 4),
    }
    verifier = Verifier(
        mean=tuple(float(v) for v in mean),
        scale=tuple(float(v) for v in scale),
        weights=tuple(float(v) for v in w[:-1]),
        bias=float(w[-1]),
        threshold=float(threshold),
        point_radius=float(point_radius),
        contexts=[np.asarray(c, np.float32) for c in contexts],
        cv=cv,
        any_context=any_context,
        features=names,
    )
    return VerifierFit(verifier, "fitted", held)


def save_context(path: str | os.PathLike, contexts: Sequence[np.ndarray]) -> Path:
    """Write the context templates to an ``.npz`` file, atomically."""
    arrays = {f"context_{i}": np.asarray(c, np.float32) for i, c in enumerate(contexts)}

    def write(tmp: Path) -> None:
        with open(tmp, "wb") as f:
            np.savez(f, **arrays)

    return atomic_write_with(Path(path), write)


def load_context(path: str | os.PathLike, template_shapes: Sequence[tuple[int, int]]) -> list:
    """Read the context templates of :func:`save_context`, checking them against the templates.

    Raises
    ------
    InvalidModel
        A missing, corrupt or mismatched file.
    """
    try:
        with np.load(path, allow_pickle=False) as data:
            contexts = [np.asarray(data[f"context_{i}"]) for i in range(len(template_shapes))]
    except Exception as exc:  # zipfile, OSError, KeyError, ValueError from a bad file
        raise InvalidModel(f"context templates {path} are unreadable: {exc}") from exc
    for i, (c, shape) in enumerate(zip(contexts, template_shapes, strict=True)):
        if c.shape != context_shape(shape) or c.dtype != np.float32 or not np.isfinite(c).all():
            raise InvalidModel(
                f"context template {i} in {path} has shape {c.shape} {c.dtype}, "
                f"expected {context_shape(shape)} float32 finite"
            )
    return contexts
