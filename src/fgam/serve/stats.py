"""Production statistics from the results log: counts, ok rate, alarms by reason, latency."""

from __future__ import annotations

import math
import re
import sqlite3
import threading
import time
from collections import Counter
from datetime import datetime, timezone
from typing import Any

import numpy as np

from fgam.errors import FgamError
from fgam.serve.log import reading

__all__ = ["StatsCache", "compute_stats", "format_stats", "parse_since"]

_DURATION = re.compile(r"^(\d+(?:\.\d+)?)([smhd])$")
_UNIT_S = {"s": 1.0, "m": 60.0, "h": 3600.0, "d": 86400.0}


#: The earliest unix time taken as one (2001-09-09, the first of 10 digits): a shorter
#: number is more likely a date (``20991231``), a year or a duration without its unit.
MIN_UNIX_TIME = 1e9
#: The latest (5138-11-16, the first of 12 digits): a larger one is likely milliseconds.
MAX_UNIX_TIME = 1e11


def parse_since(text: str, now: float | None = None, name: str = "--since") -> float:
    """A start time as unix seconds from ``"30m"``, ``"2h"``, ``"1d"`` (ago), an ISO 8601
    date or time (UTC where it names no zone), or unix seconds (10 or 11 digits).

    Parameters
    ----------
    text : str
        The time.
    now : float, optional
        Unix time the durations count back from (default: now).
    name : str
        What the errors call the value (the option, or the query parameter).

    Raises
    ------
    FgamError
        Anything else, with the accepted forms.

    Examples
    --------
    >>> parse_since("2h", now=10000.0), parse_since("1700000000")
    (2800.0, 1700000000.0)
    >>> parse_since("20991231") == parse_since("2099-12-31")
    True
    """
    text = text.strip()
    m = _DURATION.match(text)
    if m:
        return (time.time() if now is None else now) - float(m.group(1)) * _UNIT_S[m.group(2)]
    forms = "give a duration (30m, 2h, 1d), an ISO 8601 date or time, or unix seconds"
    basic_date = len(text) == 8 and text.isdigit()  # 20991231: ISO 8601's basic form
    try:
        value = float(text)
    except ValueError:
        value = None
    if value is not None and not basic_date:
        if not math.isfinite(value):
            raise FgamError(f"{name} {text!r}: {forms}")
        if value < MIN_UNIX_TIME:
            raise FgamError(
                f"{name} {text!r}: a unix time has 10 digits (this one is before 2001); {forms}"
            )
        if value > MAX_UNIX_TIME:
            raise FgamError(f"{name} {text!r}: give unix seconds, not milliseconds")
        return value
    try:
        if basic_date:  # which Python 3.10's fromisoformat lacks
            dt = datetime.strptime(text, "%Y%m%d")
        else:
            dt = datetime.fromisoformat(text)
    except ValueError:
        raise FgamError(f"{name} {text!r}: {forms}") from None
    if dt.tzinfo is None:
        dt = dt.replace(tzinfo=timezone.utc)
    return dt.timestamp()


def _split(reason: str | None) -> list[str]:
    return [r for r in (reason or "").split(",") if r]


class StatsCache:
    """The counts of a log's rows up to an id, so that :func:`compute_stats` adds only the
    rows since (the operators' page asks every second; a year's log holds millions).

    Parameters
    ----------
    log : ResultsLog
        The log whose ``prunes`` say when rows were deleted: the counts then start over.
    """

    def __init__(self, log: Any):
        self.log = log
        self.lock = threading.Lock()
        self.prunes = -1
        self.upto = 0
        self.groups: dict[tuple[str, str | None], list[float]] = {}
        self.stations: Counter[str | None] = Counter()

    def update(self, conn: sqlite3.Connection) -> None:
        """Add the rows after :attr:`upto` (all of them after a prune); under :attr:`lock`."""
        if self.prunes != self.log.prunes:
            self.prunes, self.upto = self.log.prunes, 0
            self.groups, self.stations = {}, Counter()
        top = conn.execute("SELECT max(id) FROM results").fetchone()[0] or 0
        if top <= self.upto:
            return
        groups, stations = _counts(conn, "id > ? AND id <= ?", [self.upto, top])
        for status, reason, n, t0, t1 in groups:
            g = self.groups.setdefault((status, reason), [0, math.inf, -math.inf])
            g[0], g[1], g[2] = g[0] + n, min(g[1], t0), max(g[2], t1)
        for station, n in stations:
            self.stations[station] += n
        self.upto = top


def _counts(conn: sqlite3.Connection, where: str | None, args: list) -> tuple[list, list]:
    """The rows matching `where` (all where None): ``(status, reason, count, first time,
    last time)`` per status and reason, and ``(station, count)`` of the answered ones."""
    cond = f" WHERE {where}" if where else ""
    groups = conn.execute(
        f"SELECT status, reason, count(*), min(time), max(time) FROM results{cond} "
        "GROUP BY status, reason",
        args,
    ).fetchall()
    answered = f"{where} AND status != 'refused'" if where else "status != 'refused'"
    stations = conn.execute(
        f"SELECT station, count(*) FROM results WHERE {answered} GROUP BY station", args
    ).fetchall()
    return groups, stations


def compute_stats(
    conn: sqlite3.Connection,
    since: float | None = None,
    window: int = 1000,
    cache: StatsCache | None = None,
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
    cache : StatsCache, optional
        Counts kept from the previous call on the same log, used where `since` is None:
        only the rows added since are read.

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
        if cache is not None and since is None:
            with cache.lock:
                cache.update(conn)
                rows = [(st, r, g[0], g[1], g[2]) for (st, r), g in cache.groups.items()]
                stations = list(cache.stations.items())
        else:
            rows, stations = _counts(conn, "time >= ?" if since is not None else None, args)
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
