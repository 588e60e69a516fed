"""What every scene family returns: the scene, its labels, and the random generator per scene."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fgam.errors import InvalidArgument

__all__ = ["IMAGE_SIZE", "SIDES", "SceneLabel", "Scene", "scene_rng", "check_glare", "side_of"]

IMAGE_SIZE = (1024, 1280)
"""``(height, width)`` of a rendered scene."""

SIDES = ("left", "top", "right", "bottom")
"""Where labelled parts come from; they point along ``(cos a, sin a)``, a = 0, 90, ..."""


@dataclass(frozen=True)
class SceneLabel:
    """One labelled weld point of a scene.

    Attributes
    ----------
    bbox : tuple of float
        COCO ``(x, y, w, h)`` of the loose box around the point.
    point : tuple of float
        ``(x, y)`` of the middle of the part's end face (pixel centres at integers).
    direction : tuple of float
        Unit vector along the part, pointing from the part towards what it is welded to.
    """

    bbox: tuple[float, float, float, float]
    point: tuple[float, float]
    direction: tuple[float, float]


@dataclass(frozen=True)
class Scene:
    """A rendered scene.

    Attributes
    ----------
    image : numpy.ndarray
        uint8 ``(1024, 1280)`` grayscale image.
    labels : tuple of SceneLabel
        The two labelled points.
    distractors : tuple of tuple of float
        ``(x, y)`` of the part ends in view that are not weld points (free, or against a
        fixture block), all at least 86 px from the labelled points.
    side : str
        Which side the first labelled part comes from (one of :data:`SIDES`).
    overexposed : bool
        Whether an overexposed glare was added.
    family : str
        The scene family that drew it.
    look : str
        The look it was drawn with (``"standard"`` or ``"harsh"``).
    """

    image: np.ndarray
    labels: tuple[SceneLabel, ...]
    distractors: tuple[tuple[float, float], ...]
    side: str
    overexposed: bool
    family: str = "shelf"
    look: str = "standard"

    def __iter__(self):
        """Unpack as ``image, [(bbox, point), ...]``."""
        return iter((self.image, [(lab.bbox, lab.point) for lab in self.labels]))


def scene_rng(seed: int, index: int) -> np.random.Generator:
    """The random generator of scene `index` of the dataset drawn with `seed`."""
    if seed < 0 or index < 0:
        raise InvalidArgument(
            f"seed and index must be non-negative, got seed={seed}, index={index}"
        )
    return np.random.default_rng([int(seed), int(index)])


def check_glare(glare: float) -> float:
    """`glare` as a float if it is a probability in ``[0, 1]``; else ValueError."""
    if isinstance(glare, bool) or not isinstance(glare, (int, float, np.integer, np.floating)):
        raise InvalidArgument(f"glare must be a number in [0, 1], got {glare!r}")
    if not 0.0 <= float(glare) <= 1.0:
        raise InvalidArgument(f"glare must be in [0, 1], got {glare!r}")
    return float(glare)


def side_of(direction: tuple[float, float]) -> str:
    """The side of :data:`SIDES` a part pointing along `direction` comes from."""
    angle = np.degrees(np.arctan2(direction[1], direction[0]))
    return SIDES[int(round(angle / 90.0)) % 4]
