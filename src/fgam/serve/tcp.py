"""The TCP line protocol, for robot controllers that speak only sockets.

ASCII lines ending in ``\\n`` (a ``\\r`` before it is ignored); one reply line per request
line, on a connection kept open as long as the robot likes (up to an idle timeout)::

    AUTH <token>                  -> OK            (first line, when the server has a token)
    LOCALIZE <station> <file>     -> OK X1 Y1 X2 Y2 id=N | NG <code>: <reason> id=N
    PING                          -> OK
    QUIT                          -> OK, and the server closes the connection

Fields are separated by spaces or tabs. ``<station>`` is a station name, or ``-`` for the
default; ``<file>`` is the rest of the line, a path relative to the server's image folder
(``--image-dir``) of an image the camera software wrote. Coordinates are in mm with the
station's calibration, in px without, with 3 decimals, in the order of
:class:`fgam.localizer.Result`'s points. ``NG`` is followed by a reason code, a colon and
one line for a person (``NG alarm: 1 of 2 points found, ...``). Every ``LOCALIZE`` and
every refusal is one row of the results log, and its reply ends in the token ``id=N``, the
row's id (``GET /v1/results/N``); a controller that reads the documented fields first and
ignores what follows them is unaffected. The ``OK`` of ``AUTH``, ``PING`` and ``QUIT`` has
no row and no id.

With a token, the first line must come within :data:`AUTH_TIMEOUT` seconds, and
connections that have not yet authenticated are capped apart from the authenticated ones
(:data:`MAX_PENDING` in all, :data:`MAX_PENDING_PER_HOST` from one address): silent
connections cannot hold the slots of the robots that know the token. A later ``AUTH`` on
an authenticated connection is checked too (``NG auth: wrong token``, the connection kept).
"""

from __future__ import annotations

import asyncio
import hmac
import sys
import time

from fgam.calibration import Calibration
from fgam.serve.service import Answer, CellService, Refused

__all__ = [
    "TcpServer",
    "MAX_LINE",
    "AUTH_TIMEOUT",
    "MAX_PENDING",
    "MAX_PENDING_PER_HOST",
    "MAX_BUSY_ROWS",
]

MAX_LINE = 4096
"""Longest request line in bytes; a longer one ends the connection with ``NG``."""

AUTH_TIMEOUT = 10.0
"""Seconds a connection to a server with a token has to send its ``AUTH`` line."""

MAX_PENDING = 64
"""Connections waiting for their ``AUTH`` line at once, from all addresses together."""

MAX_PENDING_PER_HOST = 4
"""Connections waiting for their ``AUTH`` line at once from one client address."""

MAX_BUSY_ROWS = 16
"""``NG busy`` refusals of connections being logged at once; beyond them one is answered at
once without a row (and without an id), so that a flood of connections does not queue up
behind the results log."""


def _clean(text: str, limit: int = 400) -> str:
    """One printable ASCII line."""
    out = "".join(c if 32 <= ord(c) < 127 else " " for c in text)
    return " ".join(out.split())[:limit]


def _with_id(fields: str, record_id: int | None) -> bytes:
    """A reply line: `fields`, then `` id=N`` where a log row records the request."""
    tail = f" id={record_id}" if record_id is not None else ""
    return f"{fields}{tail}\r\n".encode("ascii")


def _ng(code: str, message: str, record_id: int | None = None) -> bytes:
    return _with_id(f"NG {code}: {_clean(message)}", record_id)


def _split(text: str) -> tuple[str, str]:
    """The first word of `text` and the rest (without the whitespace before it), split on
    the first run of spaces or tabs."""
    parts = text.split(None, 1)
    first = parts[0] if parts else ""
    rest = parts[1] if len(parts) > 1 else ""
    return first, rest


def _decode(raw: bytes) -> str:
    """A request line as text, without its line end.

    Raises
    ------
    Refused
        A line that is not ASCII, or that holds control characters other than tabs.
    """
    try:
        line = raw.decode("ascii").rstrip("\r\n")
    except UnicodeDecodeError:
        raise Refused(400, "request", "the line is not ASCII text") from None
    if any(ord(c) < 32 and c != "\t" for c in line):
        raise Refused(400, "request", "the line holds control characters")
    return line


def _token_matches(given: str, token: str) -> bool:
    """`given` (an ``AUTH`` line's rest) is `token`, compared in constant time."""
    return hmac.compare_digest(given.strip().encode(), token.encode())


def _peer(writer: asyncio.StreamWriter) -> tuple[str, str]:
    """The client as ``address:port`` (for the log) and its address alone."""
    peer = writer.get_extra_info("peername")
    if isinstance(peer, tuple):
        return f"{peer[0]}:{peer[1]}", str(peer[0])
    return str(peer), str(peer)


async def _read_line(reader: asyncio.StreamReader, timeout: float) -> bytes:
    """The next line, under a time limit (``asyncio.timeout`` where there is one: unlike
    ``wait_for`` it reads in this task rather than in a new one per line)."""
    if sys.version_info >= (3, 11):
        async with asyncio.timeout(timeout):
            return await reader.readuntil(b"\n")
    return await asyncio.wait_for(reader.readuntil(b"\n"), timeout)


class TcpServer:
    """Serve the line protocol for `service` on an asyncio event loop.

    Parameters
    ----------
    service : CellService
    host, port : str, int
        Where to listen.
    idle_timeout : float
        Seconds a connection may stay silent before the server closes it.
    max_connections : int
        Authenticated connections served at once (all connections, without a token); one
        more gets ``NG busy`` and is closed.
    auth_timeout : float
        With a token: seconds a new connection has to send its ``AUTH`` line; then it gets
        ``NG auth`` and is closed.
    max_pending, max_pending_per_host : int
        With a token: connections not yet authenticated at once, in all and from one
        client address; one more gets ``NG busy`` and is closed. They do not count in
        `max_connections`.
    """

    def __init__(
        self,
        service: CellService,
        host: str,
        port: int,
        idle_timeout: float = 300.0,
        max_connections: int = 64,
        auth_timeout: float = AUTH_TIMEOUT,
        max_pending: int = MAX_PENDING,
        max_pending_per_host: int = MAX_PENDING_PER_HOST,
    ):
        self.service = service
        self.host, self.port = host, port
        self.idle_timeout = idle_timeout
        self.max_connections = max_connections
        self.auth_timeout = auth_timeout
        self.max_pending = max_pending
        self.max_pending_per_host = max_pending_per_host
        self._connections = 0
        self._pending: dict[str, int] = {}  # client address -> connections awaiting AUTH
        self._busy_rows = 0  # NG busy refusals being logged
        self._server: asyncio.AbstractServer | None = None

    async def start(self) -> None:
        """Start listening."""
        self._server = await asyncio.start_server(
            self._handle, self.host, self.port, limit=MAX_LINE
        )

    async def stop(self) -> None:
        """Stop listening and close the connections."""
        if self._server is not None:
            self._server.close()
            await self._server.wait_closed()

    async def _refuse(self, exc: Refused, client: str, station: str | None = None) -> bytes:
        if exc.record_id is None:
            loop = asyncio.get_running_loop()
            await loop.run_in_executor(None, self.service.refuse, exc, "tcp", client, station)
        return _ng(exc.code, exc.message, exc.record_id)

    async def _handle(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        client, host = _peer(writer)
        try:
            if self.service.config.token is None:
                await self._admit(reader, writer, client)
            else:
                await self._authenticate(reader, writer, client, host)
        except (ConnectionError, OSError):
            pass
        finally:
            await self._close(writer)

    async def _authenticate(
        self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter, client: str, host: str
    ) -> None:
        """Hold one of the slots of the connections awaiting AUTH while the first line is
        read and checked; serve the connection once it has authenticated."""
        full = self._pending_full(host)
        if full is not None:
            writer.write(await self._busy(full, client))
            return
        self._pending[host] = self._pending.get(host, 0) + 1
        try:
            authed = await self._first_line(reader, writer, client)
        finally:
            self._pending[host] -= 1
            if not self._pending[host]:
                del self._pending[host]
        if authed:
            await self._admit(reader, writer, client, b"OK\r\n")

    def _pending_full(self, host: str) -> str | None:
        """Why a new connection from `host` finds no slot among those awaiting AUTH; None
        when there is one."""
        if self._pending.get(host, 0) >= self.max_pending_per_host:
            return f"more than {self.max_pending_per_host} connections from {host} await AUTH"
        if sum(self._pending.values()) >= self.max_pending:
            return f"more than {self.max_pending} connections await AUTH"
        return None

    async def _busy(self, why: str, client: str) -> bytes:
        """``NG busy`` for a connection refused for want of a slot: logged while fewer than
        :data:`MAX_BUSY_ROWS` are, else at once without a row."""
        refusal = Refused(503, "busy", f"{why}; retry")
        if self._busy_rows >= MAX_BUSY_ROWS:
            return _ng(refusal.code, refusal.message)
        self._busy_rows += 1
        try:
            return await self._refuse(refusal, client)
        finally:
            self._busy_rows -= 1

    async def _first_line(
        self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter, client: str
    ) -> bool:
        """Read the first line within the AUTH deadline: True for ``AUTH`` with the right
        token; else False, after the ``NG`` that says why."""
        late = Refused(401, "auth", f"no AUTH <token> line within {self.auth_timeout:g} s")
        raw = await self._next_line(reader, writer, client, self.auth_timeout, late)
        if raw is None:
            return False
        try:
            cmd, rest = _split(_decode(raw))
            if cmd.upper() != "AUTH":
                raise Refused(401, "auth", "send AUTH <token> first")
            if not _token_matches(rest, self.service.config.token or ""):
                raise Refused(401, "auth", "wrong token")
        except Refused as exc:
            writer.write(await self._refuse(exc, client))
            return False
        return True

    async def _admit(
        self,
        reader: asyncio.StreamReader,
        writer: asyncio.StreamWriter,
        client: str,
        greeting: bytes = b"",
    ) -> None:
        """Take a connection slot and serve the connection, or refuse it (``NG busy``)."""
        if self._connections >= self.max_connections:
            writer.write(await self._busy(f"more than {self.max_connections} connections", client))
            return
        self._connections += 1
        try:
            if greeting:
                writer.write(greeting)
                await writer.drain()
            await self._serve(reader, writer, client)
        finally:
            self._connections -= 1

    async def _serve(
        self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter, client: str
    ) -> None:
        """Answer request lines until the client quits, goes silent or breaks the protocol."""
        while (raw := await self._next_line(reader, writer, client, self.idle_timeout)) is not None:
            reply, close = await self._line(raw, client)
            writer.write(reply)
            await writer.drain()
            if close:
                return

    async def _next_line(
        self,
        reader: asyncio.StreamReader,
        writer: asyncio.StreamWriter,
        client: str,
        timeout: float,
        late: Refused | None = None,
    ) -> bytes | None:
        """The next line within `timeout`; None when the connection is to end, after the
        ``NG`` that says why (`late` on a timeout; none there by default)."""
        try:
            return await _read_line(reader, timeout)
        except asyncio.IncompleteReadError as exc:
            refusal = None
            if exc.partial.strip():
                refusal = Refused(400, "request", "a request line must end with a newline")
        except asyncio.LimitOverrunError:
            refusal = Refused(400, "request", f"line longer than {MAX_LINE} bytes")
        except (TimeoutError, asyncio.TimeoutError):
            refusal = late
        if refusal is not None:
            writer.write(await self._refuse(refusal, client))
        return None

    async def _line(self, raw: bytes, client: str) -> tuple[bytes, bool]:
        """Answer one request line of a connection being served (authenticated, or to a
        server without a token): (reply, close the connection)."""
        try:
            word, rest = _split(_decode(raw))
        except Refused as exc:
            return await self._refuse(exc, client), False
        cmd = word.upper()
        if cmd == "PING":
            return b"OK\r\n", False
        if cmd == "QUIT":
            return b"OK\r\n", True
        if cmd == "AUTH":
            token = self.service.config.token
            if token is None or _token_matches(rest, token):
                return b"OK\r\n", False
            return await self._refuse(Refused(401, "auth", "wrong token"), client), False
        if cmd != "LOCALIZE":
            what = f"unknown command {_clean(word, 20)!r}" if word else "empty line"
            exc = Refused(400, "request", f"{what}; use LOCALIZE <station> <file>, PING or QUIT")
            return await self._refuse(exc, client), False
        return await self._localize(rest, client), False

    async def _localize(self, rest: str, client: str) -> bytes:
        arrived, t0 = time.time(), time.perf_counter()
        svc = self.service
        station_arg, name = _split(rest)
        station = None if station_arg in ("", "-") else station_arg
        name = name.strip()
        loop = asyncio.get_running_loop()
        try:
            if not name:
                raise Refused(400, "request", "usage: LOCALIZE <station> <file>")
            station, calib = svc.station(station)
            if not svc.try_admit():
                raise Refused(503, "busy", "the server is busy; retry in a second")
        except Refused as exc:
            return await self._refuse(exc, client, station)
        try:
            answer = await loop.run_in_executor(
                svc.pool, self._run, name, station, calib, client, arrived, t0
            )
        except Refused as exc:
            return await self._refuse(exc, client, station)
        finally:
            svc.release()
        if not answer.ok:
            return _ng("alarm", answer.alarm or "no trusted points", answer.id)
        coords = " ".join(f"{v:.3f}" for pt in answer.points for v in pt)
        return _with_id(f"OK {coords}", answer.id)

    def _run(
        self,
        name: str,
        station: str | None,
        calib: Calibration | None,
        client: str,
        arrived: float,
        t0: float,
    ) -> Answer:
        # On a worker thread: the file is read there, off the event loop.
        t_worker = time.perf_counter()
        svc = self.service
        try:
            data = svc.read_image_file(svc.image_path(name))
        except Refused as exc:
            raise svc.refuse(exc, "tcp", client, station, arrived) from None
        return svc.localize(
            data, station, calib, "tcp", client, arrived, t0, time.perf_counter(), t_worker
        )

    @staticmethod
    async def _close(writer: asyncio.StreamWriter) -> None:
        try:
            await writer.drain()
            writer.close()
            await writer.wait_closed()
        except (ConnectionError, OSError):
            pass
