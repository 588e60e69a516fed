"""A check under glare: NCC against the template as the camera would clip it.

Where glare drives part of a tip's patch to the sensor's white level, plain NCC compares
the template with an image whose brightest pixels are cut off, and its peak drifts towards
where the outline of the clipped area fits best: often by a pixel or two, under strong
glare by five or more, and then a point 7 px from the tip can pass every other check. A
tip whose patch is clipped by a share ``q`` looks, to a camera that clips uniformly, like
the template with its ``q`` brightest pixels flattened to one level
(:func:`flatten_brightest`). :class:`GlareCheck` matches that flattened template within a
few pixels of the plain peak (OpenCV's ``TM_CCOEFF_NORMED`` over the window, unpooled, the
peak refined to sub-pixel by a parabola along each axis). A point whose patch is that
clipped is accepted only where the two agree (within ``agree`` px) and, where the model
sets one (``ModelConfig.glare_floor``), the flattened template's score reaches a floor
(:func:`fgam.safeguards.assess`). Models ``fgam train`` writes now set none: the accept
rule weighs the same evidence (``glare_ncc`` in :mod:`fgam.verify`), fitted on right and
wrong candidates under glare, where models of formats 5 and 6 held that score to the
plain NCC floor, fitted on neither. The point reported stays the plain, refined one: the
check only turns points down, so the accept rule and what it was fitted on are unchanged.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from fgam.errors import InvalidArgument
from fgam.safeguards import saturated_fraction

__all__ = [
    "GLARE_AGREE",
    "GLARE_RADIUS",
    "GLARE_SHARE",
    "GlareCheck",
    "GlareMatch",
    "flatten_brightest",
]

#: Clipped share of a point's patch from which ``fgam train``'s models check it.
GLARE_SHARE = 0.25

#: How far (px, along each axis) from the plain peak the flattened template is matched,
#: for the paper's 40 x 30 template (``fgam train`` scales it with the template).
GLARE_RADIUS = 8

#: How far (px) the point may lie from the flattened template's peak, for the paper's
#: template: half the 7 px within which a point counts as right.
GLARE_AGREE = 3.5


def flatten_brightest(template: np.ndarray, share: float) -> np.ndarray:
    """The template with its brightest `share` of pixels flattened to one level.

    Parameters
    ----------
    template : numpy.ndarray
        2-D template (any real dtype; the result has the same).
    share : float
        Fraction of the pixels to flatten, in [0, 1]. Pixels equal to the level are
        flattened alike, so a few more than ``share`` may be.

    Returns
    -------
    numpy.ndarray
        ``minimum(template, level)`` with ``level`` the template's value at the ``1 -
        share`` quantile (``numpy.quantile``'s ``"lower"``: the value just below it where
        it falls between two); `template` itself for ``share`` 0.

    Examples
    --------
    >>> t = np.arange(10, dtype=np.uint8).reshape(2, 5)
    >>> flatten_brightest(t, 0.3)
    array([[0, 1, 2, 3, 4],
           [5, 6, 6, 6, 6]], dtype=uint8)
    """
    if not 0.0 <= share <= 1.0:
        raise InvalidArgument(f"share must lie in [0, 1], got {share}")
    t = np.asarray(template)
    if share == 0.0:
        return t
    level = np.quantile(t, 1.0 - share, method="lower")
    return np.minimum(t, level).astype(t.dtype, copy=False)


@dataclass(frozen=True)
class GlareMatch:
    """The flattened template's peak near a point whose patch is clipped.

    Attributes
    ----------
    point : (x, y)
        The peak, full-image coordinates.
    score : float
        NCC of the flattened template there.
    agree : float
        How far (px) the point judged may lie from `point`.
    floor : float or None
        The score it must reach (None: none).
    """

    point: tuple[float, float]
    score: float
    agree: float
    floor: float | None = None


@dataclass(frozen=True)
class GlareCheck:
    """Check points whose template patch holds at least `share` of clipped pixels.

    Attributes
    ----------
    templates : tuple of numpy.ndarray
        The model's templates (uint8), indexed as the matcher's template indices.
    share : float
        Clipped share of the patch (pixels at `level` or above) from which a point is
        checked.
    radius : int
        How far, along each axis, the flattened template's peak may lie from the plain one.
    agree : float
        How far (px) the point may lie from that peak.
    level : int
        The saturation level (``Safeguards.saturation_level``).
    floor : float or None
        The score the flattened template's peak must reach (None: none).
    """

    templates: tuple[np.ndarray, ...]
    share: float
    radius: int = GLARE_RADIUS
    agree: float = GLARE_AGREE
    level: int = 250
    floor: float | None = None

    @classmethod
    def for_model(cls, config, templates: Sequence[np.ndarray]) -> GlareCheck | None:
        """The check a :class:`~fgam.types.ModelConfig` asks for (None: it asks none)."""
        if config.glare_check is None:
            return None
        return cls(
            tuple(np.ascontiguousarray(t) for t in templates),
            float(config.glare_check),
            int(config.glare_radius),
            float(config.glare_agree),
            int(config.safeguards.saturation_level),
            config.glare_floor,
        )

    def __call__(
        self, gray: np.ndarray, point: tuple[float, float], template: int
    ) -> GlareMatch | None:
        """The flattened template's peak near the plain peak `point`, or None.

        None where less than `share` of the patch at `point` is clipped, where the
        flattened template is constant (the whole patch clipped) or where the window
        would leave the image.
        """
        t = self.templates[template]
        share = saturated_fraction(gray, point, t.shape, self.level)
        if share < self.share:
            return None
        flat = flatten_brightest(t, share)
        if int(flat.max()) == int(flat.min()):
            return None
        h, w = t.shape
        r = self.radius
        x0 = int(round(point[0])) - w // 2 - r
        y0 = int(round(point[1])) - h // 2 - r
        if x0 < 0 or y0 < 0 or x0 + w + 2 * r > gray.shape[1] or y0 + h + 2 * r > gray.shape[0]:
            return None
        crop = np.ascontiguousarray(gray[y0 : y0 + h + 2 * r, x0 : x0 + w + 2 * r], np.float32)
        scores = cv2.matchTemplate(crop, flat.astype(np.float32), cv2.TM_CCOEFF_NORMED)
        scores = np.nan_to_num(scores, nan=-1.0)
        iy, ix = np.unravel_index(int(np.argmax(scores)), scores.shape)
        dx = _parabola_peak(scores[iy, ix - 1 : ix + 2]) if 0 < ix < scores.shape[1] - 1 else 0.0
        dy = _parabola_peak(scores[iy - 1 : iy + 2, ix]) if 0 < iy < scores.shape[0] - 1 else 0.0
        # Map position (i, j) holds the template's corner; its centre lies (w - 1) / 2 on.
        x = x0 + ix + dx + 0.5 * (w - 1)
        y = y0 + iy + dy + 0.5 * (h - 1)
        return GlareMatch((float(x), float(y)), float(scores[iy, ix]), self.agree, self.floor)


def _parabola_peak(v: np.ndarray) -> float:
    """Offset in (-0.5, 0.5) of the vertex of the parabola through three values (0: flat)."""
    a, b, c = (float(x) for x in v)
    den = a - 2.0 * b + c
    return 0.5 * (a - c) / den if den < 0 else 0.0
