"""fgam: the Fine-Grained Attention Model for locating weld points in camera images.

``fgam.localize(path_or_array)`` gives the points of one image with the bundled model, or
raises :class:`LocalizationAlarm`; ``fgam.Localizer.load(model_dir)`` a model to call
``localize`` on, which gives a :class:`Result` with the reasons for any alarm.

>>> import fgam
>>> from fgam.synth import render_scene, scene_rng
>>> scene = render_scene(scene_rng(1, 0))          # a synthetic image of two rod tips
>>> points = fgam.localize(scene.image)
>>> labels = sorted(lab.point for lab in scene.labels)
>>> all(abs(p.x - x) < 1 and abs(p.y - y) < 1 for p, (x, y) in zip(points, labels))
True

The localizer names are loaded on first use, so ``import fgam.dataset`` (say) does not pay
for onnxruntime.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

from fgam.errors import DatasetError, FgamError, InvalidArgument, InvalidImage, InvalidModel

__version__ = "0.2.0"

_LAZY = {
    "localize": "fgam.localizer",
    "Localizer": "fgam.localizer",
    "Result": "fgam.types",
    "Point": "fgam.types",
    "Rejection": "fgam.types",
    "JudgedCandidate": "fgam.types",
    "LocalizationAlarm": "fgam.localizer",
}

__all__ = [
    "__version__",
    "FgamError",
    "InvalidArgument",
    "InvalidImage",
    "InvalidModel",
    "DatasetError",
    *_LAZY,
]

if TYPE_CHECKING:
    from fgam.localizer import LocalizationAlarm, Localizer, localize  # noqa: F401
    from fgam.types import JudgedCandidate, Point, Rejection, Result  # noqa: F401


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'fgam' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_LAZY))
