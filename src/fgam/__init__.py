"""fgam: the Fine-Grained Attention Model for locating weld points in camera images.

>>> import fgam
>>> points = fgam.localize("image.bmp")        # doctest: +SKIP
>>> loc = fgam.Localizer.load()                # doctest: +SKIP
>>> result = loc.localize("image.bmp")         # doctest: +SKIP

The localizer names are loaded on first use, so ``import fgam.dataset`` (say) does not pay
for onnxruntime.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

from fgam.errors import DatasetError, FgamError, InvalidImage, InvalidModel

__version__ = "0.1.0"

_LAZY = {
    "localize": "fgam.localizer",
    "Localizer": "fgam.localizer",
    "Result": "fgam.types",
    "Point": "fgam.types",
    "Rejection": "fgam.types",
    "LocalizationAlarm": "fgam.localizer",
}

__all__ = ["__version__", "FgamError", "InvalidImage", "InvalidModel", "DatasetError", *_LAZY]

if TYPE_CHECKING:
    from fgam.localizer import LocalizationAlarm, Localizer, localize  # noqa: F401
    from fgam.types import Point, Rejection, Result  # noqa: F401


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'fgam' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_LAZY))
