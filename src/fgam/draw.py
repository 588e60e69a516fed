"""Overlays of results on images, for people to look at."""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np

from fgam._atomic import check_writable
from fgam.errors import InvalidOutput
from fgam.imageio import write_image
from fgam.localizer import Result

__all__ = ["check_overlay_path", "draw_result", "write_overlay"]

_GREEN = (60, 220, 60)
_RED = (40, 40, 235)
_YELLOW = (0, 220, 255)
_CYAN = (230, 200, 0)


def _box(img: np.ndarray, box: Sequence[float], color: tuple[int, int, int], text: str) -> None:
    x0, y0, x1, y1 = (int(round(v)) for v in box)
    cv2.rectangle(img, (x0, y0), (x1, y1), color, 2, cv2.LINE_AA)
    cv2.putText(
        img, text, (x0, max(y0 - 6, 12)), cv2.FONT_HERSHEY_SIMPLEX, 0.5, color, 1, cv2.LINE_AA
    )


def _cross(img: np.ndarray, x: float, y: float, color: tuple[int, int, int], size: int = 9) -> None:
    # Drawn with 4-bit sub-pixel precision so the cross sits on the sub-pixel point.
    s = 16
    cx, cy = int(round(x * s)), int(round(y * s))
    cv2.line(img, (cx - size * s, cy), (cx + size * s, cy), color, 1, cv2.LINE_AA, 4)
    cv2.line(img, (cx, cy - size * s), (cx, cy + size * s), color, 1, cv2.LINE_AA, 4)
    cv2.circle(img, (cx, cy), 3 * s, color, 1, cv2.LINE_AA, 4)


def draw_result(
    gray: np.ndarray,
    result: Result,
    labels: Sequence[tuple[float, float]] = (),
) -> np.ndarray:
    """Draw ROIs, points and scores of `result` on a BGR copy of `gray`.

    Accepted points and their ROIs are green, rejected candidates red with their reasons,
    and optional ground-truth `labels` (x, y) yellow. A banner states OK or the alarm.
    """
    img = cv2.cvtColor(gray, cv2.COLOR_GRAY2BGR) if gray.ndim == 2 else gray.copy()
    for p in result.points:
        _box(img, p.box, _GREEN, f"conf {p.confidence:.2f} ncc {p.score:.2f}")
        _cross(img, p.x, p.y, _GREEN)
    for r in result.rejected:
        _box(img, r.box, _RED, f"conf {r.confidence:.2f}: {', '.join(r.reasons)}")
        if np.isfinite(r.x) and np.isfinite(r.y):
            _cross(img, r.x, r.y, _RED)
    for x, y in labels:
        cv2.circle(img, (int(round(x)), int(round(y))), 7, _YELLOW, 1, cv2.LINE_AA)
    banner = "OK" if result.ok else f"ALARM: {result.alarm}"
    color = _GREEN if result.ok else _RED
    lines = _wrapped(banner, img.shape[1] - 100)  # the time goes on the right of the first
    cv2.rectangle(img, (0, 0), (img.shape[1], 8 + _LINE_PX * len(lines)), (0, 0, 0), -1)
    for i, line in enumerate(lines):
        cv2.putText(
            img, line, (6, 18 + _LINE_PX * i), cv2.FONT_HERSHEY_SIMPLEX, 0.55, color, 1, cv2.LINE_AA
        )
    t = result.timings_ms.get("total")
    if t is not None:
        cv2.putText(
            img,
            f"{t:.1f} ms",
            (img.shape[1] - 90, 18),
            cv2.FONT_HERSHEY_SIMPLEX,
            0.55,
            _CYAN,
            1,
            cv2.LINE_AA,
        )
    return img


#: Height of a banner line, and the most lines a banner takes (the rest cut to "...").
_LINE_PX = 20
_MAX_LINES = 6


def _wrapped(text: str, width: int) -> list[str]:
    """`text` in lines at most `width` px wide in the banner's font, at word breaks."""

    def fits(line: str) -> bool:
        return cv2.getTextSize(line, cv2.FONT_HERSHEY_SIMPLEX, 0.55, 1)[0][0] <= max(width, 60)

    lines: list[str] = []
    for word in text.split():
        if lines and fits(f"{lines[-1]} {word}"):
            lines[-1] += f" {word}"
        else:
            lines.append(word)
    if len(lines) > _MAX_LINES:
        lines = lines[:_MAX_LINES]
        lines[-1] += " ..."
    return lines or [""]


def check_overlay_path(path: str | os.PathLike) -> Path:
    """Check that an overlay can be written to `path`, before the work that draws it.

    Raises
    ------
    InvalidOutput
        The name has no extension, or one OpenCV writes no image for (such as ``.png``,
        ``.jpg``, ``.bmp``, ``.tif``), or the location is not writable.
    """
    p = Path(path)
    # OpenCV is asked of the extension alone: it crashes on a name that is not valid
    # UTF-8, which the file system allows.
    if not p.suffix.isascii() or not cv2.haveImageWriter("overlay" + p.suffix):
        what = (
            f"{p.suffix!r} is not an image format OpenCV writes"
            if p.suffix
            else "the name has no extension"
        )
        raise InvalidOutput(
            f"cannot write an overlay to {str(p)!r}: {what}; name it .png, .jpg, .bmp or .tif"
        )
    return check_writable(p)


def write_overlay(
    path: str | os.PathLike,
    gray: np.ndarray,
    result: Result,
    labels: Sequence[tuple[float, float]] = (),
) -> Path:
    """Write :func:`draw_result` to `path` (PNG recommended) atomically.

    Raises
    ------
    InvalidOutput
        See :func:`check_overlay_path`, which is called first.
    """
    check_overlay_path(path)
    return write_image(path, draw_result(gray, result, labels))
