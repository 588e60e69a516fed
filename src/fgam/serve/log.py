"""The results log: one SQLite row per request, answered or refused.

The database runs in WAL mode with one writer connection (serialised by a lock) and a fresh
read-only connection per query, so readers never block the writer. ``synchronous=NORMAL``
keeps every committed row through a killed process (WAL's guarantee); pass
``durable=True`` for ``synchronous=FULL``, which also survives a power cut at the cost of
one fsync per request. :meth:`ResultsLog.insert` returns after the commit: the server
replies only then, so a kill at any moment loses no answered request.
"""

from __future__ import annotations

import json
import os
import sqlite3
import threading
import time
from collections.abc import Iterator
from contextlib import closing, contextmanager
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

from fgam.errors import FgamError

__all__ = ["Record", "ResultsLog", "Retention", "open_readonly", "reading", "STATUSES"]

STATUSES = ("ok", "alarm", "refused")

_SCHEMA = """
CREATE TABLE IF NOT EXISTS results (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    time REAL NOT NULL,
    station TEXT,
    client TEXT,
    protocol TEXT NOT NULL,
    status TEXT NOT NULL CHECK (status IN ('ok', 'alarm', 'refused')),
    http_status INTEGER NOT NULL,
    reason TEXT,
    message TEXT,
    sha256 TEXT,
    image_format TEXT,
    image_bytes INTEGER,
    points_px TEXT,
    points_mm TEXT,
    scores TEXT,
    timings TEXT,
    latency_ms REAL,
    result TEXT,
    kept TEXT
);
CREATE INDEX IF NOT EXISTS results_time ON results (time);
CREATE INDEX IF NOT EXISTS results_status ON results (status, id);
"""

_JSON_COLUMNS = ("points_px", "points_mm", "scores", "timings", "result")


@dataclass
class Record:
    """One row of the log (``id`` is set by :meth:`ResultsLog.insert`).

    Attributes
    ----------
    time : float
        Unix time the request arrived.
    station, client, protocol : str
        Station name (None when the request named none), the peer ``host:port``, and
        ``http`` or ``tcp``.
    status : str
        ``ok``, ``alarm`` (answered, no trusted points) or ``refused`` (a 4xx/5xx or NG).
    http_status : int
        The HTTP status answered (the TCP protocol logs the one HTTP would give).
    reason : str or None
        Comma-separated codes: the alarm's reasons, or the refusal's (``auth``, ``image``,
        ``too_large``, ``overload``, ...).
    message : str or None
        The alarm or refusal as one line for a person.
    sha256, image_format, image_bytes
        The image received (None when none was).
    points_px, points_mm, scores, timings, result
        JSON-compatible values: ``[[x, y], ...]``, ``[[X, Y], ...]`` or None, NCC scores,
        stage timings in ms, and the localizer's full ``Result.to_dict()``.
    latency_ms : float or None
        Server time from the request's arrival to the reply (answered requests).
    kept : str or None
        File name of the kept image in the image store.
    """

    time: float
    protocol: str
    status: str
    http_status: int
    station: str | None = None
    client: str | None = None
    reason: str | None = None
    message: str | None = None
    sha256: str | None = None
    image_format: str | None = None
    image_bytes: int | None = None
    points_px: Any = None
    points_mm: Any = None
    scores: Any = None
    timings: Any = None
    latency_ms: float | None = None
    result: Any = None
    kept: str | None = None
    id: int | None = None


_COLUMNS = tuple(f.name for f in fields(Record) if f.name != "id")
_INSERT = (
    f"INSERT INTO results ({', '.join(_COLUMNS)}) VALUES ({', '.join(':' + c for c in _COLUMNS)})"
)


def _row_dict(cursor: sqlite3.Cursor, row: tuple) -> dict[str, Any]:
    d = {col[0]: value for col, value in zip(cursor.description, row, strict=True)}
    for key in _JSON_COLUMNS:
        if d.get(key) is not None:
            try:
                d[key] = json.loads(d[key])
            except (TypeError, ValueError):
                where = getattr(cursor.connection, "path", None)
                log = "the results log" if where is None else f"results log {str(where)!r}"
                raise FgamError(f"{log}: record {d.get('id')}: {key} is not valid JSON") from None
    return d


class _Reader(sqlite3.Connection):
    """A read-only connection to a log that knows its file, to name it in errors."""

    path: Path


def open_readonly(path: str | os.PathLike) -> sqlite3.Connection:
    """A read-only connection to an existing log (rows come back as dicts).

    Raises
    ------
    FgamError
        `path` does not exist, is not an SQLite database, or is one without the log's
        ``results`` table (not an fgam results log).
    """
    p = Path(path)
    if not p.is_file():
        what = "is a folder, not a file" if p.is_dir() else "does not exist"
        raise FgamError(f"results database {str(p)!r} {what}")
    try:
        conn, have = _connect_readonly(p, immutable=False)
    except sqlite3.DatabaseError as exc:
        # A log in WAL mode needs its folder writable even to be read (SQLite makes its
        # -shm file there). A log closed cleanly (no -wal file) is read as it is.
        wal = p.with_name(p.name + "-wal")
        if wal.exists() or os.access(p.parent, os.W_OK):
            raise FgamError(f"results database {str(p)!r}: {exc}") from None
        try:
            conn, have = _connect_readonly(p, immutable=True)
        except sqlite3.DatabaseError:
            raise FgamError(f"results database {str(p)!r}: {exc}") from None
    lacking = [c for c in ("id", *_COLUMNS) if c not in have]
    if lacking:
        conn.close()
        # SQLite takes a 0-byte file for an empty database: say what it is instead.
        if not have:
            what = "an empty file" if p.stat().st_size == 0 else "a database with no results table"
            if what != "an empty file" and not p.with_name(p.name + "-wal").exists():
                what += "; a copy of a log in use needs its -wal file beside it"
        else:
            more = f" and {len(lacking) - 3} more" if len(lacking) > 3 else ""
            what = f"its results table lacks the column(s) {', '.join(lacking[:3])}{more}"
        raise FgamError(f"{str(p)!r} is not an fgam results log ({what})")
    conn.row_factory = _row_dict
    return conn


def _connect_readonly(p: Path, immutable: bool) -> tuple[sqlite3.Connection, set[str]]:
    """A read-only connection to `p` and the columns of its ``results`` table (none where
    it has no such table); ``immutable``: SQLite takes the file as unchanging, so it
    needs no lock and no -shm file."""
    conn = sqlite3.connect(
        f"{p.resolve().as_uri()}?mode=ro{'&immutable=1' if immutable else ''}",
        uri=True,
        timeout=10.0,
        check_same_thread=False,
        factory=_Reader,
    )
    conn.path = p
    try:
        return conn, {r[1] for r in conn.execute("PRAGMA table_info(results)").fetchall()}
    except sqlite3.DatabaseError:
        conn.close()
        raise


@contextmanager
def reading(conn: sqlite3.Connection) -> Iterator[sqlite3.Connection]:
    """Use `conn`, then close it; an SQLite error on the way becomes one naming the log.

    Raises
    ------
    FgamError
        The database could not be read (a truncated or corrupt file, a locked database).
    """
    try:
        with closing(conn):
            yield conn
    except sqlite3.DatabaseError as exc:
        where = getattr(conn, "path", None)
        name = "results database" if where is None else f"results database {str(where)!r}"
        raise FgamError(f"{name}: {exc}") from None


@dataclass(frozen=True)
class Retention:
    """How many log rows a server keeps: the oldest beyond either limit are deleted.

    Attributes
    ----------
    rows : int or None
        Keep the newest `rows` rows (None: no limit on the count).
    days : float or None
        Keep the rows of the last `days` days (None: no limit on the age).
    """

    rows: int | None = None
    days: float | None = None

    def __post_init__(self) -> None:
        if self.rows is not None and self.rows < 1:
            raise FgamError(f"the log must keep at least 1 row, not {self.rows}")
        if self.days is not None and not self.days > 0:
            raise FgamError(f"the log's retention in days must be > 0, not {self.days}")

    @property
    def limited(self) -> bool:
        """True when either limit is set."""
        return self.rows is not None or self.days is not None

    @property
    def every(self) -> int:
        """Inserts between two prunes: an eighth of `rows` (1 to :data:`PRUNE_EVERY`), so
        the log holds at most ``rows + rows // 8`` rows, and never 256 more than `rows`."""
        if self.rows is None:
            return PRUNE_EVERY
        return max(1, min(PRUNE_EVERY, self.rows // 8))


MAX_ID = 2**63 - 1
"""The largest id SQLite gives a row."""


def _identity(path: Path) -> tuple[int, int] | None:
    """``(device, inode)`` of the file at `path`, or None where there is none."""
    try:
        st = os.stat(path)
    except OSError:
        return None
    return (st.st_dev, st.st_ino)


PRUNE_EVERY = 256
"""Most inserts between two prunes of a log with a retention limit."""
PRUNE_INTERVAL_S = 60.0
"""Seconds between two prunes when few rows come in (the age limit still applies)."""
PRUNE_BATCH = 1000
"""Rows deleted per transaction: a request waits for one batch at most."""


class ResultsLog:
    """The SQLite results log of a server.

    Parameters
    ----------
    path : path
        Database file, created with its schema when missing.
    durable : bool
        ``synchronous=FULL`` (survives a power cut) instead of ``NORMAL`` (survives a
        killed process).
    retention : Retention, optional
        Limits on the rows kept. The log is pruned to them when opened, then on a
        background thread every :attr:`Retention.every` inserts and every
        :data:`PRUNE_INTERVAL_S` seconds, oldest rows first, :data:`PRUNE_BATCH` per
        transaction. Freed pages are reused, so the file stops growing at about the size
        of the rows kept (it does not shrink). Ids are never reused.
    """

    def __init__(
        self,
        path: str | os.PathLike,
        durable: bool = False,
        retention: Retention | None = None,
    ):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        try:
            conn = sqlite3.connect(self.path, timeout=10.0, check_same_thread=False)
            conn.execute("PRAGMA journal_mode=WAL")
            conn.execute(f"PRAGMA synchronous={'FULL' if durable else 'NORMAL'}")
            # The WAL file is cut back to 64 MB after a checkpoint (it would stay at its
            # largest size otherwise).
            conn.execute("PRAGMA journal_size_limit=67108864")
            conn.executescript(_SCHEMA)
            conn.commit()
        except sqlite3.DatabaseError as exc:
            raise FgamError(f"results database {str(self.path)!r}: {exc}") from None
        self._conn = conn
        self._identity = _identity(self.path)
        self._lock = threading.Lock()
        self.retention = retention or Retention()
        self.prunes = 0
        self._since_prune = 0
        self._wake = threading.Event()
        self._closing = False
        self._pruner: threading.Thread | None = None
        if self.retention.limited:
            self.prune()
            self._pruner = threading.Thread(
                target=self._prune_loop, name="fgam-log-prune", daemon=True
            )
            self._pruner.start()

    def prune(self, now: float | None = None) -> int:
        """Delete the rows beyond the retention limits, oldest first; returns how many.

        Parameters
        ----------
        now : float, optional
            Unix time the age limit counts back from (default: now).
        """
        rows, days = self.retention.rows, self.retention.days
        start = None if days is None else (time.time() if now is None else now) - days * 86400
        deleted = 0
        while not self._closing:
            with self._lock:
                n = 0
                if rows is not None:  # older than the newest `rows`
                    n += self._delete(
                        "id <= (SELECT id FROM results ORDER BY id DESC LIMIT 1 OFFSET ?)", rows
                    )
                if start is not None:
                    n += self._delete("time < ?", start)
                self._conn.commit()
            deleted += n
            if n < PRUNE_BATCH:
                break
        if deleted:
            self.prunes += 1
        return deleted

    def _delete(self, where: str, arg: float) -> int:
        # The oldest PRUNE_BATCH rows matching `where` (called under the lock).
        return self._conn.execute(
            "DELETE FROM results WHERE id IN "
            f"(SELECT id FROM results WHERE {where} ORDER BY id LIMIT {PRUNE_BATCH})",
            (arg,),
        ).rowcount

    def _prune_loop(self) -> None:
        while not self._closing:
            self._wake.wait(PRUNE_INTERVAL_S)
            self._wake.clear()
            if self._closing:
                break
            try:
                self.prune()
            except sqlite3.Error:
                pass  # tried again at the next wake-up; the requests go on meanwhile

    def insert(self, record: Record) -> int:
        """Write `record` and commit; returns its id (also set on `record`)."""
        # Read the fields as they are (dataclasses.asdict would deep-copy the whole result,
        # a third of a millisecond per request): the JSON columns are serialised right away.
        values = {name: getattr(record, name) for name in _COLUMNS}
        for key in _JSON_COLUMNS:
            if values[key] is not None:
                values[key] = json.dumps(values[key], allow_nan=False, separators=(",", ":"))
        with self._lock:
            cur = self._conn.execute(_INSERT, values)
            self._conn.commit()
            self._since_prune += 1
            if self._pruner is not None and self._since_prune >= self.retention.every:
                self._since_prune = 0
                self._wake.set()
        record.id = int(cur.lastrowid)
        return record.id

    def reader(self) -> sqlite3.Connection:
        """A fresh read-only connection (close it after use).

        Raises
        ------
        FgamError
            The file at the log's path is no longer the one this log writes (moved,
            deleted or replaced while the server runs), or cannot be read.
        """
        if _identity(self.path) != self._identity:
            raise FgamError(
                f"the results log {str(self.path)!r} was moved, deleted or replaced while "
                "the server runs; new rows still go to the file it opened: restart the "
                "server to log to that path again"
            )
        return open_readonly(self.path)

    def get(self, record_id: int) -> dict[str, Any] | None:
        """The row with `record_id`, or None (also for an id no row can have)."""
        if not 1 <= record_id <= MAX_ID:
            return None
        with reading(self.reader()) as conn:
            return conn.execute("SELECT * FROM results WHERE id = ?", (record_id,)).fetchone()

    def query(
        self, since: float | None = None, status: str | None = None, limit: int = 50
    ) -> list[dict[str, Any]]:
        """Rows newest first, from unix time `since` on, of one `status`, at most `limit`."""
        return query_rows(self.reader(), since=since, status=status, limit=limit)

    def close(self) -> None:
        """Stop the pruning thread and close the writer connection."""
        self._closing = True
        self._wake.set()
        if self._pruner is not None:
            self._pruner.join(30)
        with self._lock:
            self._conn.close()


def query_rows(
    conn: sqlite3.Connection,
    since: float | None = None,
    status: str | None = None,
    limit: int = 50,
    alarms_kept: bool = False,
) -> list[dict[str, Any]]:
    """Rows of an open log connection, newest first (closes `conn`).

    Parameters
    ----------
    since : float, optional
        Unix time: rows at or after it.
    status : str, optional
        One of :data:`STATUSES`, or ``answered`` (ok or alarm).
    limit : int
        At most this many rows (``<= 0``: all).
    alarms_kept : bool
        Only alarm rows whose image was kept.
    """
    where, args = [], []
    if since is not None:
        where.append("time >= ?")
        args.append(float(since))
    if status == "answered":
        where.append("status != 'refused'")
    elif status is not None:
        where.append("status = ?")
        args.append(status)
    if alarms_kept:
        where.append("status = 'alarm' AND kept IS NOT NULL")
    sql = "SELECT * FROM results"
    if where:
        sql += " WHERE " + " AND ".join(where)
    sql += " ORDER BY id DESC"
    if limit > 0:
        sql += f" LIMIT {int(limit)}"
    with reading(conn):
        return conn.execute(sql, args).fetchall()
