"""Learned sub-pixel refinement of a matched point.

NCC against an averaged template finds a tip to within about a pixel, but what is left is
not noise: light from one side shifts a rod's shading, a slightly turned rod moves its
edges, and the averaged template cannot follow either. The labels say where the point
really is, so the refiner learns the correction from them: a linear predictor (ridge
regression) from the patch around a matched point to the offset of the label, as in the
linear predictors of template tracking (Jurie and Dhome, 2002) and the supervised descent
method (Xiong and De la Torre, 2013).

Training (:func:`fit_refiner`) cuts, for every labelled tip, patches of the template's
shape at the label moved by random offsets and regresses the offset back from the patch,
each patch normalised to zero mean and unit variance so that the predictor sees what NCC
sees. The patches of all orientations are mapped into one reference frame (the transforms
of :func:`fgam.templates.find_orientations`), so every tip teaches every orientation. Two
stages run in cascade: the first trained on offsets up to ``steps[0]`` px, the second on
smaller ones. The ridge penalty of each stage is chosen by cross-validation over whole
images. The refiner is kept only if, on the same folds, it brings the points NCC finds
on the training images closer to their labels than NCC alone, by a paired t test on the
squared errors (robust to label noise, which adds equally to both sides).

At run time (:meth:`Refiner.refine`) each stage costs one bilinear patch cut and one dot
product per point (tens of microseconds).
"""

from __future__ import annotations

import io
import math
import os
import zipfile
import zlib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from fgam._atomic import atomic_write_with
from fgam.errors import InvalidArgument, InvalidModel
from fgam.matcher import locate
from fgam.templates import OrientationTemplate, _dihedral, _inverse, cut_patch
from fgam.types import largest_shape, search_window

__all__ = ["Refiner", "RefinerFit", "fit_refiner", "load_refiner", "save_refiner"]

_FILE_VERSION = 1


@dataclass(frozen=True)
class Refiner:
    """A cascade of linear predictors of the offset from a matched point to the true point.

    Attributes
    ----------
    weights : tuple of tuple of numpy.ndarray
        ``weights[s][t]``: float32 ``(2, h_t, w_t)`` weights of stage ``s`` for template
        ``t`` (the template's own shape and frame); the predicted ``(dx, dy)`` is the dot
        product of the normalised patch with ``weights[s][t][0]`` and ``[1]``, plus
        ``biases[s][t]``.
    biases : tuple of numpy.ndarray
        ``biases[s]``: float32 ``(n_templates, 2)``.

    The longest correction that is trusted is not the refiner's to judge: it is
    ``Safeguards.refine_max_step`` (from :attr:`RefinerFit.max_step`).
    """

    weights: tuple[tuple[np.ndarray, ...], ...]
    biases: tuple[np.ndarray, ...]

    def __post_init__(self) -> None:
        if not self.weights or len(self.weights) != len(self.biases):
            raise InvalidArgument(
                "a refiner needs at least one stage, with one bias array per stage"
            )
        shapes = self.shapes
        for s, (ws, b) in enumerate(zip(self.weights, self.biases, strict=True)):
            if tuple(w.shape[1:] for w in ws) != shapes or any(w.shape[0] != 2 for w in ws):
                raise InvalidArgument(
                    f"stage {s}: weights must be (2, h_t, w_t) for every template"
                )
            if b.shape != (len(shapes), 2):
                raise InvalidArgument(
                    f"stage {s}: biases must be ({len(shapes)}, 2), got {b.shape}"
                )
        arrays = [a for ws in self.weights for a in ws] + list(self.biases)
        if not all(np.all(np.isfinite(a)) for a in arrays):
            raise InvalidArgument("refiner weights and biases must be finite")
        # What refine computes with, made once: the shapes, and every stage's weights as the
        # float64 (2, h w) matrices and biases the float32 ones are promoted to.
        object.__setattr__(self, "_shapes", shapes)
        object.__setattr__(
            self,
            "_stages",
            tuple(
                (
                    tuple(w.reshape(2, -1).astype(np.float64) for w in ws),
                    tuple(np.asarray(b[t], np.float64) for t in range(len(shapes))),
                )
                for ws, b in zip(self.weights, self.biases, strict=True)
            ),
        )

    def to_arrays(self) -> dict[str, np.ndarray]:
        """The refiner as named arrays (the ``.npz`` layout; also kept in checkpoints)."""
        arrays: dict[str, np.ndarray] = {
            "version": np.array(_FILE_VERSION),
            "stages": np.array(len(self.weights)),
            "templates": np.array(len(self.shapes)),
        }
        for s, (ws, b) in enumerate(zip(self.weights, self.biases, strict=True)):
            arrays[f"bias_{s}"] = np.asarray(b, np.float32)
            for t, w in enumerate(ws):
                arrays[f"weight_{s}_{t}"] = np.asarray(w, np.float32)
        return arrays

    @classmethod
    def from_arrays(
        cls, arrays: Mapping[str, np.ndarray], shapes: Sequence[tuple[int, int]] | None = None
    ) -> Refiner:
        """Rebuild a refiner from :meth:`to_arrays`, checked against template `shapes`.

        A ``max_step`` array (files written before the bound moved to the safeguards) is
        ignored.

        Raises
        ------
        InvalidModel
            A missing or malformed array, another version, or shapes that do not match.
        """
        try:
            version = int(arrays["version"])
            if version != _FILE_VERSION:
                raise InvalidModel(f"unknown refiner version {version}")
            n_stages, n_templates = int(arrays["stages"]), int(arrays["templates"])
            weights = tuple(
                tuple(
                    np.ascontiguousarray(arrays[f"weight_{s}_{t}"], np.float32)
                    for t in range(n_templates)
                )
                for s in range(n_stages)
            )
            biases = tuple(
                np.ascontiguousarray(arrays[f"bias_{s}"], np.float32) for s in range(n_stages)
            )
            refiner = cls(weights, biases)
        except InvalidModel:
            raise
        except (KeyError, TypeError, ValueError) as exc:
            raise InvalidModel(f"malformed refiner: {exc}") from exc
        if shapes is not None and refiner.shapes != tuple(tuple(map(int, s)) for s in shapes):
            raise InvalidModel(
                f"the refiner is for templates of shapes {refiner.shapes}, "
                f"not {tuple(tuple(map(int, s)) for s in shapes)}"
            )
        return refiner

    @property
    def shapes(self) -> tuple[tuple[int, int], ...]:
        """``(h, w)`` of each template the refiner serves."""
        cached = self.__dict__.get("_shapes")
        if cached is not None:
            return cached
        return tuple((int(w.shape[1]), int(w.shape[2])) for w in self.weights[0])

    def refine(
        self, image: np.ndarray, point: tuple[float, float], template: int
    ) -> tuple[tuple[float, float], float] | None:
        """Refine one matched point.

        Parameters
        ----------
        image : numpy.ndarray
            The uint8 2-D image the point was matched in.
        point : (x, y)
            The matched point (the template centre), full-image pixels.
        template : int
            Index of the template that matched.

        Returns
        -------
        ((x, y), step) or None
            The refined point and the length in px of the total correction; None when a
            patch is flat (nothing to learn from).
        """
        if not 0 <= template < len(self._shapes):
            raise InvalidArgument(
                f"template must be an index from 0 to {len(self._shapes) - 1}, got {template}"
            )
        size = self._shapes[template]
        x, y = float(point[0]), float(point[1])
        for ws, bs in self._stages:
            f = _features(cut_patch(image, (x, y), size))
            if f is None:
                return None
            dx, dy = (ws[template] @ f.ravel() + bs[template]).tolist()
            x += dx
            y += dy
        return (x, y), math.hypot(x - float(point[0]), y - float(point[1]))


@dataclass(frozen=True)
class RefinerFit:
    """What :func:`fit_refiner` found.

    Attributes
    ----------
    refiner : Refiner or None
        None when refining did not beat NCC alone on the training folds.
    ncc_error_px, refined_error_px : float
        Mean distance to the label of the training points NCC finds within the tolerance,
        before and after refinement by predictors fitted without their image (NaN where
        there was nothing to measure).
    n_points : int
        Training points that entered the comparison.
    penalties : tuple of float
        Ridge penalty chosen for each stage.
    t_statistic : float
        Paired t statistic of the held-out squared errors, NCC's less the refined ones
        (NaN where there was nothing to measure).
    max_step : float or None
        Longest correction in px to trust (``Safeguards.refine_max_step``): 1.5 times the
        longest held-out step, at least 1 px; None without a refiner.
    tip_errors : dict
        ``(image index, point index) -> (before, after)``: each compared point's held-out
        distances to its label, NCC's and refined.
    """

    refiner: Refiner | None
    ncc_error_px: float
    refined_error_px: float
    n_points: int
    penalties: tuple[float, ...]
    t_statistic: float = math.nan
    max_step: float | None = None
    tip_errors: dict[tuple[int, int], tuple[float, float]] = field(
        default_factory=dict, repr=False, compare=False
    )

    def summary(self) -> dict[str, object]:
        """The figures as plain JSON types."""
        return {
            "used": self.refiner is not None,
            "ncc_error_px": _rounded(self.ncc_error_px),
            "refined_error_px": _rounded(self.refined_error_px),
            "n_points": self.n_points,
            "penalties": list(self.penalties),
            "t_statistic": _rounded(self.t_statistic),
            "max_step_px": _rounded(self.max_step) if self.max_step is not None else None,
        }


def _rounded(v: float) -> float | None:
    return None if not math.isfinite(v) else round(float(v), 4)


def _features(patch: np.ndarray) -> np.ndarray | None:
    """The patch with zero mean and unit variance (float64), or None if it is flat."""
    p = patch.astype(np.float64)
    p -= p.mean()
    sd = float(np.sqrt(np.mean(p * p)))
    if sd < 1e-3:
        return None
    return p / sd


def _offset_map(t: int) -> np.ndarray:
    """The 2x2 matrix taking an (x, y) offset in the reference frame to orientation `t`'s frame."""
    cols = []
    for vx, vy in ((1, 0), (0, 1)):
        probe = np.zeros((5, 5))
        probe[2 + vy, 2 + vx] = 1.0
        i, j = np.argwhere(_dihedral(probe, t) == 1.0)[0]
        cols.append((j - 2, i - 2))
    return np.array(cols, dtype=np.float64).T


@dataclass(frozen=True)
class _Tip:
    image: int
    point: np.ndarray
    template: int
    transform: int


def _samples(
    images: Sequence[np.ndarray],
    tips: Sequence[_Tip],
    shapes: Sequence[tuple[int, int]],
    amplitude: float,
    per_tip: int,
    rng: np.random.Generator,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Reference-frame features and offsets of patches cut around the labels."""
    feats, targets, owners = [], [], []
    for n, tip in enumerate(tips):
        back = np.linalg.inv(_offset_map(tip.transform))
        inv = _inverse(tip.transform)
        for delta in rng.uniform(-amplitude, amplitude, (per_tip, 2)):
            p = tip.point + delta
            f = _features(
                cut_patch(images[tip.image], (float(p[0]), float(p[1])), shapes[tip.template])
            )
            if f is None:
                continue
            feats.append(_dihedral(f, inv).ravel())
            targets.append(back @ -delta)
            owners.append(n)
    return np.asarray(feats), np.asarray(targets), np.asarray(owners)


def _ridge(gram: np.ndarray, cross: np.ndarray, sums: tuple, count: int, penalty: float):
    """Ridge solution with an unpenalised intercept from accumulated moments."""
    sx, sy = sums
    mx, my = sx / count, sy / count
    c = gram - count * np.outer(mx, mx)
    xy = cross - count * np.outer(mx, my)
    w = np.linalg.solve(c + penalty * np.eye(len(c)), xy)
    return w, my - mx @ w


class _Moments:
    """Sufficient statistics of a ridge fit, per fold, so that folds can be left out."""

    def __init__(self, x: np.ndarray, y: np.ndarray, fold: np.ndarray, n_folds: int):
        self.parts = []
        for f in range(n_folds):
            m = fold == f
            xf, yf = x[m], y[m]
            self.parts.append((xf.T @ xf, xf.T @ yf, xf.sum(0), yf.sum(0), int(m.sum())))

    def without(self, f: int | None):
        keep = [p for i, p in enumerate(self.parts) if i != f]
        return (
            sum(p[0] for p in keep),
            sum(p[1] for p in keep),
            (sum(p[2] for p in keep), sum(p[3] for p in keep)),
            sum(p[4] for p in keep),
        )


def _to_template_frames(
    w: np.ndarray, b: np.ndarray, ref_shape: tuple[int, int], transforms: Sequence[int]
) -> tuple[tuple[np.ndarray, ...], np.ndarray]:
    """Reference-frame weights ``(d, 2)`` and bias as per-template weights and biases."""
    ws, bs = [], []
    for t in transforms:
        m = _offset_map(t)
        planes = np.stack([_dihedral(w[:, c].reshape(ref_shape), t) for c in range(2)])
        ws.append(np.ascontiguousarray(np.tensordot(m, planes, axes=1), dtype=np.float32))
        bs.append(m @ b)
    return tuple(ws), np.asarray(bs, dtype=np.float32)


def fit_refiner(
    images: Sequence[np.ndarray],
    points: Sequence[np.ndarray],
    orientations: Sequence[OrientationTemplate],
    *,
    steps: Sequence[float] = (1.5, 0.5),
    samples_per_tip: int = 40,
    max_samples: int = 8000,
    penalties: Sequence[float] = (10.0, 30.0, 100.0, 300.0, 1000.0, 3000.0),
    folds: int = 5,
    search_margin: int = 20,
    pool: int = 2,
    tolerance: float = 7.0,
    min_t: float = 2.0,
    seed: int = 0,
    mask_level: int | None = None,
) -> RefinerFit:
    """Learn the sub-pixel refiner from labelled tips, and keep it only if it helps.

    Parameters
    ----------
    images : sequence of numpy.ndarray
        uint8 2-D training images.
    points : sequence of array_like
        ``(m_i, 2)`` labelled ``(x, y)`` points per image.
    orientations : sequence of OrientationTemplate
        From :func:`fgam.templates.find_orientations` on the same images and points; their
        templates, in this order, are the ones the refiner will serve.
    steps : sequence of float
        Half-width in px of the square of training offsets of each stage.
    samples_per_tip : int
        Training patches per labelled tip and stage, fewer (at least 4) where that would
        exceed `max_samples` per stage.
    max_samples : int
        Bound on the training patches of a stage (memory and time).
    penalties : sequence of float
        Ridge penalties tried; the one with the lowest cross-validated error is kept.
    folds : int
        Cross-validation folds, over whole images.
    search_margin, pool, tolerance : int, int, float
        How NCC searches each training point for the comparison: a window around the label
        moved by `search_margin` px at most, `pool` as at run time, and matches farther
        than `tolerance` px from their label left out.
    min_t : float
        The refiner is kept when the paired t statistic of the held-out squared errors,
        NCC's less the refined ones, reaches this. Squared errors are compared because
        independent label noise adds the same to both on average, so noisy labels widen
        the test but do not hide a real gain as a ratio of mean errors would.
    seed : int
        Seed of the training offsets and of the folds.
    mask_level : int, optional
        Clip level of the runtime's masked matching (None: plain NCC), for NCC's own
        matches that the gate compares on.

    Returns
    -------
    RefinerFit

    Raises
    ------
    ValueError
        If the orientations hold no member or the templates disagree with each other.
    """
    if folds < 2:
        raise InvalidArgument(f"folds must be at least 2, got {folds}")
    if not steps or min(steps) <= 0:
        raise InvalidArgument(f"steps must be positive, got {steps!r}")
    templates = [np.ascontiguousarray(o.template) for o in orientations]
    shapes = [t.shape for t in templates]
    transforms = [o.transform for o in orientations]
    ref_shapes = {
        _dihedral(np.empty(s), _inverse(t)).shape for s, t in zip(shapes, transforms, strict=True)
    }
    if len(ref_shapes) != 1:
        raise InvalidArgument("the templates do not share one reference frame")
    ref_shape = ref_shapes.pop()
    imgs = [np.ascontiguousarray(im) for im in images]
    pts = [np.asarray(p, dtype=np.float64).reshape(-1, 2) for p in points]
    tips = [
        _Tip(i, pts[i][j], ti, o.transform)
        for ti, o in enumerate(orientations)
        for i, j in o.members
    ]
    if not tips:
        raise InvalidArgument("the orientations hold no member tip to learn from")
    per_tip = max(4, min(int(samples_per_tip), int(max_samples) // len(tips)))
    rng = np.random.default_rng(seed)
    image_ids = sorted({tip.image for tip in tips})
    fold_of_image = dict(zip(image_ids, rng.permutation(len(image_ids)) % folds, strict=True))
    n_folds = min(folds, len(image_ids))
    if n_folds < 2:
        return RefinerFit(None, math.nan, math.nan, 0, ())

    # Stage data and the penalty of each stage by leave-one-fold-out error.
    stages = []
    chosen = []
    for amplitude in steps:
        x, y, owner = _samples(imgs, tips, shapes, float(amplitude), per_tip, rng)
        fold = np.array([fold_of_image[tips[n].image] for n in owner])
        moments = _Moments(x, y, fold, n_folds)
        best = (math.inf, penalties[0])
        for lam in penalties:
            err = 0.0
            for f in range(n_folds):
                m = fold == f
                if not m.any():
                    continue
                w, b = _ridge(*moments.without(f), lam)
                err += float(np.linalg.norm(x[m] @ w + b - y[m], axis=1).sum())
            best = min(best, (err, lam))
        stages.append(moments)
        chosen.append(float(best[1]))

    def predictor(f: int | None) -> Refiner:
        ws, bs = [], []
        for moments, lam in zip(stages, chosen, strict=True):
            w, b = _ridge(*moments.without(f), lam)
            tw, tb = _to_template_frames(w, b, ref_shape, transforms)
            ws.append(tw)
            bs.append(tb)
        return Refiner(tuple(ws), tuple(bs))

    # NCC's own matches on the training images, as the runtime would search them.
    big = largest_shape(templates)
    found: list[tuple[int, int, np.ndarray, np.ndarray, int]] = []
    for i in image_ids:
        if len(pts[i]) == 0:
            continue
        windows = [search_window((x, y), search_margin, big) for x, y in pts[i]]
        res = locate(
            imgs[i],
            templates,
            np.asarray(windows),
            pool=pool,
            subpixel=True,
            mask_level=mask_level,
        )
        for j, label in enumerate(pts[i]):
            if res.status[j] == 0 and np.hypot(*(res.points[j] - label)) <= tolerance:
                found.append((i, j, label, res.points[j].copy(), int(res.template_index[j])))
    if not found:
        return RefinerFit(None, math.nan, math.nan, 0, tuple(chosen))

    before, after, moves = [], [], []
    tip_errors: dict[tuple[int, int], tuple[float, float]] = {}
    for f in range(n_folds):
        refiner = predictor(f)
        for i, j, label, p, t in found:
            if fold_of_image[i] != f:
                continue
            out = refiner.refine(imgs[i], (float(p[0]), float(p[1])), t)
            if out is None:
                continue
            (rx, ry), step = out
            before.append(float(np.hypot(*(p - label))))
            after.append(float(np.hypot(rx - label[0], ry - label[1])))
            moves.append(step)
            tip_errors[(i, j)] = (before[-1], after[-1])
    if not before:
        return RefinerFit(None, math.nan, math.nan, 0, tuple(chosen))
    ncc_err, refined_err = float(np.mean(before)), float(np.mean(after))
    gain = np.square(before) - np.square(after)
    spread = float(np.std(gain, ddof=1)) if len(gain) > 1 else 0.0
    if spread > 0:
        t_stat = float(np.mean(gain)) / (spread / math.sqrt(len(gain)))
    else:
        t_stat = math.inf if float(np.mean(gain)) > 0 else 0.0
    if t_stat < min_t:
        return RefinerFit(
            None, ncc_err, refined_err, len(before), tuple(chosen), t_stat, None, tip_errors
        )
    # Trust corrections up to half again the longest seen on held-out images.
    max_step = max(1.0, 1.5 * max(moves))
    return RefinerFit(
        predictor(None),
        ncc_err,
        refined_err,
        len(before),
        tuple(chosen),
        t_stat,
        max_step,
        tip_errors,
    )


def save_refiner(path: str | os.PathLike, refiner: Refiner) -> Path:
    """Write `refiner` as an ``.npz`` file, atomically."""
    buf = io.BytesIO()
    np.savez(buf, **refiner.to_arrays())
    return atomic_write_with(path, lambda p: p.write_bytes(buf.getvalue()))


def load_refiner(path: str | os.PathLike, shapes: Sequence[tuple[int, int]]) -> Refiner:
    """Read a refiner written by :func:`save_refiner` for templates of the given shapes.

    Raises
    ------
    InvalidModel
        The file is missing, corrupt, of another version, or does not fit the templates.
    """
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            return Refiner.from_arrays(z, shapes)
    except InvalidModel as exc:
        raise InvalidModel(f"{path}: {exc}") from exc
    except (OSError, ValueError, EOFError, zipfile.BadZipFile, zlib.error) as exc:
        # NumPy takes any file that is not an .npz archive for a pickle it refuses to load.
        why = "not an .npz archive" if "pickled" in str(exc) else str(exc)
        raise InvalidModel(f"{path} is not a readable refiner: {why}") from exc
