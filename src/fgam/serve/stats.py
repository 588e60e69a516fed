"""Production statistics from the results log: counts, ok rate, alarms by reason, latency."""

from __future__ import annotations

import math
import re
import sqlite3
import time
from collections import Counter
from datetime import datetime, timezone
from typing import Any

import numpy as np

from fgam.errors import FgamError
from fgam.serve.log import reading

__all__ = ["compute_stats", "format_stats", "parse_since"]

_DURATION = re.compile(r"^(\d+(?:\.\d+)?)([smhd])$")
_UNIT_S = {"s": 1.0, "m": 60.0, "h": 3600.0, "d": 86400.0}


def parse_since(text: str, now: float | None = None) -> float:
    """A start time as unix seconds from ``"30m"``, ``"2h"``, ``"1d"`` (ago), ISO 8601 or unix.

    Raises
    ------
    FgamError
        Anything else, with the accepted forms.
    """
    text = text.strip()
    m = _DURATION.match(text)
    if m:
        return (time.time() if now is None else now) - float(m.group(1)) * _UNIT_S[m.group(2)]
    try:
        value = float(text)
        if math.isfinite(value):
            return value
    except ValueError:
        pass
    try:
        dt = datetime.fromisoformat(text)
    except ValueError:
        raise FgamError(
            f"--since {text!r}: give a duration (30m, 2h, 1d), an ISO 8601 time or unix seconds"
        ) from None
    if dt.tzinfo is None:
        dt = dt.replace(tzinfo=timezone.utc)
    return dt.timestamp()


def _split(reason: str | None) -> list[str]:
    return [r for r in (reason or "").split(",") if r]


def compute_stats(
    conn: sqlite3.Connection, since: float | None = None, window: int = 1000
) -> dict[str, Any]:
    """Statistics of a results log (closes `conn`).

    Parameters
    ----------
    conn : sqlite3.Connection
        A connection to the log (:func:`fgam.serve.log.open_readonly`).
    since : float, optional
        Unix time: count only rows from then on.
    window : int
        Latency percentiles over the last `window` answered requests (in `since`).

    Returns
    -------
    dict
        ``requests`` (all rows), ``ok``, ``alarm``, ``refused``, ``ok_rate`` (ok over
        answered; None when none was answered), ``alarms_by_reason``, ``refused_by_reason``,
        ``stations`` (answered per station), ``latency_ms`` (``p50``, ``p90``, ``p99``,
        ``n``), ``first`` and ``last`` (unix times).

    Raises
    ------
    FgamError
        The log could not be read (a truncated or corrupt file).
    """
    where, args = "", []
    if since is not None:
        where, args = " WHERE time >= ?", [float(since)]
    conn.row_factory = None
    with reading(conn):
        rows = conn.execute(
            f"SELECT status, reason, count(*), min(time), max(time) FROM results{where} "
            "GROUP BY status, reason",
            args,
        ).fetchall()
        stations = conn.execute(
            f"SELECT station, count(*) FROM results{where}"
            + (" AND" if where else " WHERE")
            + " status != 'refused' GROUP BY station",
            args,
        ).fetchall()
        lat_where = where + (" AND" if where else " WHERE") + " status != 'refused'"
        latencies = conn.execute(
            f"SELECT latency_ms FROM results{lat_where} ORDER BY id DESC LIMIT ?",
            [*args, max(int(window), 1)],
        ).fetchall()
    counts: Counter[str] = Counter()
    alarms: Counter[str] = Counter()
    refused: Counter[str] = Counter()
    first, last = math.inf, -math.inf
    for status, reason, n, t0, t1 in rows:
        counts[status] += n
        first, last = min(first, t0), max(last, t1)
        for code in _split(reason) or ["unspecified"]:
            if status == "alarm":
                alarms[code] += n
            elif status == "refused":
                refused[code] += n
    answered = counts["ok"] + counts["alarm"]
    lat = np.array([r[0] for r in latencies if r[0] is not None], np.float64)
    lat = lat[np.isfinite(lat)]
    latency: dict[str, Any] = {"n": int(lat.size), "p50": None, "p90": None, "p99": None}
    if lat.size:
        for q in (50, 90, 99):
            latency[f"p{q}"] = float(np.percentile(lat, q))
    return {
        "requests": int(sum(counts.values())),
        "ok": counts["ok"],
        "alarm": counts["alarm"],
        "refused": counts["refused"],
        "ok_rate": counts["ok"] / answered if answered else None,
        "alarms_by_reason": dict(alarms.most_common()),
        "refused_by_reason": dict(refused.most_common()),
        "stations": {str(s) if s is not None else "-": int(n) for s, n in stations},
        "latency_ms": latency,
        "window": int(window),
        "first": first if math.isfinite(first) else None,
        "last": last if math.isfinite(last) else None,
    }


def _when(t: float | None) -> str:
    if t is None:
        return "-"
    return datetime.fromtimestamp(t, timezone.utc).strftime("%Y-%m-%d %H:%M:%S UTC")


def format_stats(s: dict[str, Any]) -> str:
    """:func:`compute_stats`'s figures as text for a terminal."""
    rate = "-" if s["ok_rate"] is None else f"{100 * s['ok_rate']:.1f} %"
    lines = [
        f"requests: {s['requests']} ({_when(s['first'])} to {_when(s['last'])})",
        f"answered: {s['ok'] + s['alarm']}  ok: {s['ok']}  alarm: {s['alarm']}  "
        f"refused: {s['refused']}  ok rate: {rate}",
    ]
    lat = s["latency_ms"]
    if lat["n"]:
        lines.append(
            f"latency (last {lat['n']} answered, ms): p50 {lat['p50']:.2f}  "
            f"p90 {lat['p90']:.2f}  p99 {lat['p99']:.2f}"
        )
    for title, key in (("alarms by reason", "alarms_by_reason"), ("refused", "refused_by_reason")):
        if s[key]:
            lines.append(f"{title}:")
            lines.extend(f"  {code}: {n}" for code, n in s[key].items())
    if s["stations"]:
        per = ", ".join(f"{k} {v}" for k, v in s["stations"].items())
        lines.append(f"answered by station: {per}")
    return "\n".join(lines)
