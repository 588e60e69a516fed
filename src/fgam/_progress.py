"""A dependency-free progress bar on stderr (the runtime does not depend on tqdm)."""

from __future__ import annotations

import sys
import time
from collections.abc import Iterable, Iterator
from typing import TextIO, TypeVar

T = TypeVar("T")

__all__ = ["progress"]


def progress(
    items: Iterable[T],
    total: int | None = None,
    desc: str = "",
    stream: TextIO | None = None,
    enabled: bool = True,
    postfix: dict[str, float] | None = None,
) -> Iterator[T]:
    """Yield `items` while drawing ``desc [#####.....] i/total`` on `stream` (stderr).

    `postfix` is read at every redraw, so a caller may update it (a running loss, say)
    while iterating. On a terminal the bar redraws in place at most ten times a second;
    elsewhere (logs, CI) it prints a line at every tenth of the way.
    """
    stream = stream or sys.stderr
    if total is None:
        try:
            total = len(items)  # type: ignore[arg-type]
        except TypeError:
            total = None
    tty = hasattr(stream, "isatty") and stream.isatty()
    last_draw = 0.0
    last_decile = -1
    start = time.perf_counter()

    def draw(i: int, final: bool = False) -> None:
        nonlocal last_draw, last_decile
        now = time.perf_counter()
        if total:
            decile = (10 * i) // total
            if not tty and decile == last_decile:
                return  # a log already has this line
            if not final and tty and now - last_draw < 0.1:
                return
            last_decile = decile
            filled = (30 * i) // total
            bar = f"[{'#' * filled}{'.' * (30 - filled)}] {i}/{total}"
        else:
            if not final and now - last_draw < (0.1 if tty else 5.0):
                return
            bar = f"{i}"
        last_draw = now
        extra = "".join(f" {k}={v:.4g}" for k, v in (postfix or {}).items())
        line = f"{desc} {bar} {now - start:.1f}s{extra}"
        stream.write(("\r" + line) if tty else (line + "\n"))
        if final and tty:
            stream.write("\n")
        stream.flush()

    i = 0
    if not enabled:
        yield from items
        return
    for item in items:
        yield item
        i += 1
        draw(i)
    draw(i, final=True)
