"""argparse value types of the ``fgam`` commands.

Each raises ``argparse.ArgumentTypeError`` on a bad value, so that argparse names the
option ("argument --seed: must be ..."), not the type function.
"""

from __future__ import annotations

import argparse
import math

__all__ = [
    "fraction",
    "integer",
    "non_negative_int",
    "number_in",
    "positive_float",
    "positive_int",
    "size_arg",
]


def positive_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"must be a positive number, got {text!r}")
    return value


def integer(text: str, low: int) -> int:
    """`text` as an integer of at least `low`, else an ArgumentTypeError saying so."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be an integer >= {low}, got {text!r}") from None
    if value < low:
        raise argparse.ArgumentTypeError(f"must be >= {low}, got {value}")
    return value


def positive_int(text: str) -> int:
    return integer(text, 1)


def non_negative_int(text: str) -> int:
    return integer(text, 0)


def number_in(kind: type, low: float, high: float, what: str | None = None):
    """An argparse type: a finite `kind` (int or float) from `low` to `high`; `what` names
    it in the message (``must be a port from 1 to 65535``)."""
    noun = "an integer" if kind is int else "a number"
    span = f"{low} to {high}" if kind is int else f"{low:g} to {high:g}"
    span = f"from {span}" if what is None else f"{what} from {span}"

    def parse(text: str) -> int | float:
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be {noun}, got {text!r}") from None
        if not (math.isfinite(value) and low <= value <= high):
            raise argparse.ArgumentTypeError(f"must be {span}, got {text}")
        return value

    return parse


def size_arg(text: str) -> tuple[int, int]:
    """An argparse type: ``HEIGHTxWIDTH`` as two integers (e.g. ``256x320``)."""
    try:
        h, w = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected HEIGHTxWIDTH, e.g. 256x320, got {text!r}"
        ) from None
    return h, w


def fraction(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a number from 0 to 1, got {text!r}") from None
    if not 0.0 <= value <= 1.0:
        raise argparse.ArgumentTypeError(f"must be from 0 to 1, got {text}")
    return value
