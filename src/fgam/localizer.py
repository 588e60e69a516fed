"""The FGAM pipeline: image -> attention (ROIs) -> matcher (points) -> checked result."""

from __future__ import annotations

import functools
import os
import threading
import time
from dataclasses import dataclass

import numpy as np

from fgam.attention import AttentionModel, preprocess
from fgam.errors import FgamError, InvalidArgument, InvalidModel
from fgam.glare import GlareCheck, GlareMatch
from fgam.imageio import ImageLike, as_gray
from fgam.matcher import LocateResult, kernel_path
from fgam.modeldir import default_model_dir, load_model_dir
from fgam.refine import Refiner
from fgam.safeguards import REASONS, PointEvidence, assess
from fgam.search import CANDIDATES, search_rois
from fgam.types import (
    MAX_SEARCH_MARGIN,
    ROI,
    JudgedCandidate,
    ModelConfig,
    Point,
    Rejection,
    Result,
    Window,
    clip_window,
    largest_shape,
)
from fgam.verify import Candidate, Verifier, describe_refined, fill_margin, refine_candidates

__all__ = ["Point", "Rejection", "Result", "Localizer", "LocalizationAlarm", "localize"]


class LocalizationAlarm(FgamError):
    """Raised by :func:`localize` when an image does not yield exactly k trusted points.

    Attributes
    ----------
    result : Result
        The full result, with ``alarm`` saying why.
    """

    def __init__(self, result: Result):
        self.result = result
        super().__init__(result.alarm)

    def __reduce__(self) -> tuple[type, tuple[Result]]:
        # Rebuilt from the result, not from the message: a process pool unpickles it.
        return (type(self), (self.result,))


def _order(points: list[Point]) -> tuple[Point, ...]:
    if len(points) < 2:
        return tuple(points)
    xs = [p.x for p in points]
    ys = [p.y for p in points]
    if max(xs) - min(xs) >= max(ys) - min(ys):
        return tuple(sorted(points, key=lambda p: (p.x, p.y)))
    return tuple(sorted(points, key=lambda p: (p.y, p.x)))


@dataclass
class Localizer:
    """A loaded FGAM model: detector, templates, sub-pixel refiner, accept rule, safeguards.

    Build one with :meth:`load`. Safe to share between threads: the onnxruntime session
    is thread-safe and nothing else changes after loading.

    Examples
    --------
    >>> import numpy as np
    >>> loc = Localizer.load()                       # the bundled model
    >>> loc.k, len(loc.templates)
    (2, 8)
    >>> result = loc.localize(np.full((1024, 1280), 90, np.uint8))   # nothing to find
    >>> result.ok, result.alarm
    (False, '0 of 2 points found, the detector found 0 ROI(s) with confidence >= 0.85')
    """

    config: ModelConfig
    attention: AttentionModel
    templates: list[np.ndarray]
    search_margin: float | None = None
    refiner: Refiner | None = None
    verifier: Verifier | None = None

    def __post_init__(self) -> None:
        if self.search_margin is None:
            self.search_margin = float(self.config.search_margin)
        margin = self.search_margin
        if (
            isinstance(margin, bool)
            or not isinstance(margin, (int, float, np.integer, np.floating))
            or not 0 <= margin <= MAX_SEARCH_MARGIN
        ):
            raise InvalidArgument(
                f"search_margin must be a number of px from 0 to {MAX_SEARCH_MARGIN}, "
                f"got {margin!r}"
            )
        kernel_path()  # a $FGAM_KERNEL_PATH this CPU lacks: said now, not at some image
        shapes = tuple(t.shape for t in self.templates)
        if self.refiner is not None and self.refiner.shapes != shapes:
            raise InvalidModel("the refiner does not fit the templates' shapes")
        # The largest template extent: search windows hold it, images must too.
        self._big = largest_shape(self.templates)
        # Two points closer than half the smallest template side are one tip: of two ROIs
        # whose network points are, the weaker is dropped before the k are taken, and of
        # two accepted points, the worse match.
        self._one_tip = 0.5 * min(min(t.shape) for t in self.templates)
        self._glare = GlareCheck.for_model(self.config, self.templates)

    def __repr__(self) -> str:
        # The model in a line, not its arrays.
        shapes = sorted({f"{t.shape[0]}x{t.shape[1]}" for t in self.templates})
        return (
            f"Localizer(k={self.k}, templates={len(self.templates)} of "
            f"{', '.join(shapes)} px (HxW), search_margin={self.search_margin:g}, "
            f"refiner={self.refiner is not None}, verifier={self.verifier is not None})"
        )

    @classmethod
    def load(
        cls,
        model_dir: str | os.PathLike | None = None,
        threads: int | None = None,
        optimization: str = "all",
        search_margin: float | None = None,
    ) -> Localizer:
        """Load a model directory (None: the bundled model).

        Parameters
        ----------
        model_dir : path, optional
            A directory written by ``fgam train`` or ``fgam export``.
        threads : int, optional
            onnxruntime intra-op threads (default: the physical cores).
        optimization : str
            onnxruntime graph optimisation level (see :class:`~fgam.attention.AttentionModel`).
        search_margin : float, optional
            How far (px) the template may move around a box centre; default from the model.

        Raises
        ------
        InvalidModel
            A missing, corrupt or unknown model directory.
        InvalidArgument
            Bad `threads`, `optimization` or `search_margin`, or a ``$FGAM_KERNEL_PATH``
            that names a kernel path this CPU lacks (also a :class:`ValueError`).
        """
        if model_dir is not None and not str(model_dir).strip():
            raise InvalidModel(
                "the model directory is an empty path (None selects the bundled one)"
            )
        files = load_model_dir(default_model_dir() if model_dir is None else model_dir)
        attention = AttentionModel(
            files.onnx_path, files.config, threads=threads, optimization=optimization
        )
        return cls(
            config=files.config,
            attention=attention,
            templates=files.templates,
            search_margin=search_margin,
            refiner=files.refiner,
            verifier=files.verifier,
        )

    @property
    def k(self) -> int:
        """Number of points expected per image."""
        return self.config.k

    @property
    def min_image_shape(self) -> tuple[int, int]:
        """The smallest ``(height, width)`` of an image it localizes in: its largest
        template's."""
        return self._big

    def detect(self, image: ImageLike) -> list[ROI]:
        """The attention stage alone: the ROIs of an image at the model's `confidence`
        (without the fill of :meth:`localize`), highest confidence first."""
        return self.attention.detect(as_gray(image, self._big, self.config.bit_depth))

    def localize(self, image: ImageLike) -> Result:
        """Localize the points of interest in one image.

        Parameters
        ----------
        image : path or ndarray
            A file path (BMP, PNG, TIFF, JPEG; 8 or 16 bit), a 2-D or ``(H, W, 1)`` gray
            array, or an ``(H, W, 3)`` BGR or ``(H, W, 4)`` BGRA array, of uint8 or
            uint16. 16-bit pixels are read at the model's ``bit_depth``
            (:func:`fgam.imageio.to_uint8`). Any size; ROIs are mapped back to it.

        Returns
        -------
        Result
            ``ok`` only when exactly k points pass every safeguard; otherwise ``alarm`` says why.

        Raises
        ------
        InvalidImage
            If `image` is not an accepted image.
        """
        return self._run(image, None)

    def inspect(self, image: ImageLike) -> tuple[Result, tuple[JudgedCandidate, ...]]:
        """:meth:`localize`, with every candidate the accept rule judged and its logit.

        For diagnosis and for measuring how close wrong candidates come to the threshold
        (``fgam evaluate``, ``benchmarks/stress_fp.py``), in the same pass: the points of
        the result are among the candidates.

        Parameters
        ----------
        image : path or ndarray
            As for :meth:`localize`.

        Returns
        -------
        Result
            What :meth:`localize` gives.
        tuple of JudgedCandidate
            By ROI (in ``Result.rois`` order), then in the matcher's order.

        Raises
        ------
        InvalidImage
            If `image` is not an accepted image.
        """
        judged: list[JudgedCandidate] = []
        return self._run(image, judged), tuple(judged)

    def candidates(self, image: ImageLike) -> tuple[JudgedCandidate, ...]:
        """The candidates of :meth:`inspect` alone."""
        return self.inspect(image)[1]

    def _run(self, image: ImageLike, judged: list[JudgedCandidate] | None) -> Result:
        """The pipeline; the candidates the rule judges go into `judged` unless None."""
        t0 = time.perf_counter()
        gray = as_gray(image, self._big, self.config.bit_depth)
        t1 = time.perf_counter()
        cfg = self.config
        outputs = self.attention.forward(preprocess(gray, cfg.input_size))
        t2 = time.perf_counter()
        rois = self.attention.rois_from_outputs(
            outputs, gray.shape, cfg.roi_confidence, cfg.k, cfg.nms_iou, self._one_tip
        )
        t3 = time.perf_counter()
        windows, res = self._search(gray, rois)
        t4 = time.perf_counter()
        refined = self._refine(gray, rois, res)
        t5 = time.perf_counter()
        points, rejected = self._judge(gray, rois, windows, res, refined, judged)
        t6 = time.perf_counter()
        points = _order(points)
        alarm = None
        if len(points) != cfg.k:
            parts = [f"{len(points)} of {cfg.k} points found"]
            exposure = exposure_hint(gray, cfg.safeguards.saturation_level)
            if exposure is not None:
                parts[0] += f" ({exposure})"
            if len(rois) < cfg.k:
                sure = sum(r.confidence >= cfg.confidence for r in rois)
                found = f"the detector found {sure} ROI(s) with confidence >= {cfg.confidence:g}"
                if len(rois) > sure:
                    found += f" and {len(rois) - sure} down to {cfg.roi_confidence:g}"
                parts.append(found)
            for rej in rejected:
                x0, y0, x1, y1 = rej.box
                parts.append(
                    f"ROI around ({(x0 + x1) / 2:.0f}, {(y0 + y1) / 2:.0f}) rejected: "
                    + "; ".join(REASONS.get(r, r) for r in rej.reasons)
                )
            alarm = ", ".join(parts[:2]) + ("; " + "; ".join(parts[2:]) if len(parts) > 2 else "")
        ms = 1000.0
        timings = {
            "read": (t1 - t0) * ms,
            "attention": (t2 - t1) * ms,
            "decode": (t3 - t2) * ms,
            "match": (t4 - t3) * ms,
            "refine": (t5 - t4) * ms,
            "verify": (t6 - t5) * ms,
            "total": (t6 - t0) * ms,
        }
        return Result(
            points=points,
            ok=alarm is None,
            alarm=alarm,
            rejected=tuple(rejected),
            rois=tuple(rois),
            timings_ms=timings,
            image_size=(int(gray.shape[0]), int(gray.shape[1])),
            k=cfg.k,
        )

    def _search(
        self, gray: np.ndarray, rois: list[ROI]
    ) -> tuple[list[Window], LocateResult | None]:
        """The NCC search: each ROI's window and the matcher's peaks in it."""
        return search_rois(
            gray,
            rois,
            self.templates,
            self.config,
            margin=self.search_margin,
            point_radius=None if self.verifier is None else self.verifier.point_radius,
            candidates=1 if self.verifier is None else CANDIDATES,
        )

    def _refine(
        self, gray: np.ndarray, rois: list[ROI], res: LocateResult | None
    ) -> list[list[Candidate]]:
        """The refiner on each ROI's peaks: its candidates (accept rule) or its one peak."""
        if res is None:
            return []
        sg = self.config.safeguards
        out = []
        for i, roi in enumerate(rois):
            if res.status[i] != 0:
                out.append([])
            elif self.verifier is not None and roi.point is not None:
                # No refiner step brings a candidate farther than this within the radius.
                longest = 0.0 if self.refiner is None else sg.refine_max_step
                reach = None if longest is None else self.verifier.point_radius + longest
                out.append(
                    refine_candidates(
                        gray,
                        res.candidate_points[i],
                        res.candidate_scores[i],
                        res.candidate_templates[i],
                        roi.point,
                        self.refiner,
                        sg.mask_level,
                        reach,
                    )
                )
            else:
                out.append(
                    refine_candidates(
                        gray,
                        res.points[i : i + 1],
                        res.scores[i : i + 1],
                        res.template_index[i : i + 1],
                        None,
                        self.refiner,
                        sg.mask_level,
                    )
                )
        return out

    def _judge(
        self,
        gray: np.ndarray,
        rois: list[ROI],
        windows: list[Window],
        res: LocateResult | None,
        refined: list[list[Candidate]],
        judged: list[JudgedCandidate] | None = None,
    ) -> tuple[list[Point], list[Rejection]]:
        """Verify and check the refined peaks of every ROI; one point per ROI at most.

        Each candidate judged goes into `judged` (unless None) with its logit.
        """
        if res is None:
            return [], []
        sg = self.config.safeguards
        accepted: list[tuple[Point, Rejection]] = []
        rejected: list[Rejection] = []
        for i, roi in enumerate(rois):
            if res.status[i] != 0:
                reason = "no_fit"
                rejected.append(
                    Rejection(
                        roi.box,
                        roi.confidence,
                        float("nan"),
                        float("nan"),
                        float("-inf"),
                        (reason,),
                    )
                )
                continue
            window = clip_window(windows[i], gray.shape)
            if self.verifier is not None and roi.point is not None:
                point, rej = self._judge_candidates(gray, roi, refined[i], window, i, judged)
                if point is None:
                    rejected.append(rej)
                else:
                    accepted.append((point, rej))
                continue
            (c,) = refined[i]
            tidx = c.template
            ev = PointEvidence(
                point=c.ncc_point,
                score=c.score,
                second_score=float(res.second_scores[i]),
                template=self.templates[tidx],
                window=window,
                refined=None if self.refiner is None or c.refine_failed else c.point,
                step=c.step,
                refine_failed=c.refine_failed,
                max_step=sg.refine_max_step,
                glare=self._glare_match(gray, c),
            )
            reasons = assess(ev, roi, gray, sg, self.config.pool)
            x, y = ev.final
            if judged is not None:
                judged.append(JudgedCandidate(i, x, y, c.score, tidx, None))
            rej = Rejection(roi.box, roi.confidence, x, y, ev.score, tuple(reasons))
            if reasons:
                rejected.append(rej)
            else:
                accepted.append((Point(x, y, ev.score, roi.box, roi.confidence, tidx), rej))
        # Two ROIs on one tip: keep the better match, reject the other.
        accepted.sort(key=lambda pr: -pr[0].score)
        points: list[Point] = []
        for point, rej in accepted:
            if any(np.hypot(point.x - q.x, point.y - q.y) < self._one_tip for q in points):
                rejected.append(
                    Rejection(rej.box, rej.confidence, rej.x, rej.y, rej.score, ("duplicate",))
                )
            else:
                points.append(point)
        return points, rejected

    def _glare_match(self, gray: np.ndarray, c: Candidate) -> GlareMatch | None:
        """The glare check's peak for a candidate (None: the model has no check, or the
        candidate's patch is not clipped enough for it)."""
        return None if self._glare is None else self._glare(gray, c.ncc_point, c.template)

    def _judge_candidates(
        self,
        gray: np.ndarray,
        roi: ROI,
        refined: list[Candidate],
        window: Window,
        index: int = 0,
        judged: list[JudgedCandidate] | None = None,
    ) -> tuple[Point | None, Rejection]:
        """Judge an ROI's refined candidates: exactly one must pass every check and the rule.

        Each goes into `judged` (unless None) with its logit, as from ROI `index`.
        """
        v = self.verifier
        cfg = self.config
        sg = cfg.safeguards
        threshold = v.threshold + fill_margin(roi.confidence, cfg.confidence, cfg.fill_confidence)
        cands = describe_refined(
            gray,
            refined,
            roi.point,
            v.unit_contexts,
            v.point_radius,
            v.any_context,
            template_images=self.templates,
            clip_level=sg.saturation_level,
        )
        described = [c.features for c in cands if c.features is not None]
        logits = iter(v.logit(np.stack(described)) if described else ())
        # (candidate, the point it reports, logit (-inf: none), reasons)
        verdicts: list[tuple[Candidate, tuple[float, float], float, list[str]]] = []
        for c in cands:
            logit = None if c.features is None else float(next(logits))
            checks: tuple[str, ...] | None = None
            final = c.point
            if logit is None:
                reasons = ["far_from_network"]
            else:
                ev = PointEvidence(
                    point=c.ncc_point,
                    score=c.score,
                    second_score=float("-inf"),
                    template=self.templates[c.template],
                    window=window,
                    refined=None if self.refiner is None or c.refine_failed else c.point,
                    step=c.step,
                    refine_failed=c.refine_failed,
                    max_step=sg.refine_max_step,
                    net_point=roi.point,
                    point_radius=v.point_radius,
                    glare=self._glare_match(gray, c),
                )
                reasons = assess(ev, roi, gray, sg, self.config.pool)
                checks = tuple(reasons)
                final = ev.final
                if not logit > threshold:
                    reasons.append("verifier")
            if judged is not None:
                judged.append(
                    JudgedCandidate(
                        index, final[0], final[1], c.score, c.template, logit, threshold, checks
                    )
                )
            verdicts.append((c, final, float("-inf") if logit is None else logit, reasons))
        passing = [verdict for verdict in verdicts if not verdict[3]]
        # Without a passing candidate the alarm names the rule's favourite, the likeliest
        # tip, and why it failed (the first in the matcher's order on ties).
        if passing:
            best, (x, y), _, reasons = passing[0]
        else:
            favourite = max(range(len(verdicts)), key=lambda j: (verdicts[j][2], -j))
            best, (x, y), _, reasons = verdicts[favourite]
        if len(passing) > 1:
            reasons = ["candidates_disagree"]
        rej = Rejection(roi.box, roi.confidence, x, y, best.score, tuple(reasons))
        if reasons:
            return None, rej
        return Point(x, y, best.score, roi.box, roi.confidence, best.template), rej


#: Share of an image's pixels at the clip level or above from which an alarm says the
#: image is overexposed.
OVEREXPOSED_IMAGE = 0.5
#: Brightest grey level below which an alarm says the image is dark.
DARK_IMAGE = 64


def exposure_hint(gray: np.ndarray, clip_level: int) -> str | None:
    """What an alarm says of the whole image, from its grey levels alone: most of it
    clipped (:data:`OVEREXPOSED_IMAGE`), or all of it dark (:data:`DARK_IMAGE`); None
    where neither. Both are what a 16-bit image read at the wrong bit depth looks like."""
    clipped = np.count_nonzero(gray >= clip_level) / gray.size
    if clipped >= OVEREXPOSED_IMAGE:
        return (
            f"{clipped:.0%} of the image is at the clip level {clip_level} or above: "
            "overexposed, or 16-bit pixels read at fewer bits than they use"
        )
    brightest = int(gray.max())
    if brightest < DARK_IMAGE:
        return (
            f"the image's brightest grey level is {brightest}: underexposed, or 16-bit "
            "pixels scaled down too far"
        )
    return None


_DEFAULT_LOCK = threading.Lock()


@functools.lru_cache(maxsize=1)
def _load_default() -> Localizer:
    return Localizer.load()


def _default_localizer() -> Localizer:
    # lru_cache alone lets concurrent first calls load the model once each.
    with _DEFAULT_LOCK:
        return _load_default()


def localize(image: ImageLike) -> tuple[Point, ...]:
    """Localize the points of interest in `image` with the bundled model.

    The model is loaded on first use and kept for later calls.

    Parameters
    ----------
    image : path or ndarray
        See :meth:`Localizer.localize`.

    Returns
    -------
    tuple of Point
        Exactly k points (k = 2 for the bundled model), in the order of :class:`Result`.

    Raises
    ------
    LocalizationAlarm
        When the image does not yield exactly k trusted points; ``.result`` has the details.
    InvalidImage
        If `image` is not an accepted image.
    """
    result = _default_localizer().localize(image)
    if not result.ok:
        raise LocalizationAlarm(result)
    return result.points
