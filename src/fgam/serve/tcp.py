"""The TCP line protocol, for robot controllers that speak only sockets.

ASCII lines ending in ``\\n`` (a ``\\r`` before it is ignored); one reply line per request
line, on a connection kept open as long as the robot likes (up to an idle timeout)::

    AUTH <token>                  -> OK            (first line, when the server has a token)
    LOCALIZE <station> <file>     -> OK X1 Y1 X2 Y2 id=N | NG <code>: <reason> id=N
    PING                          -> OK
    QUIT                          -> OK, and the server closes the connection

``<station>`` is a station name, or ``-`` for the default; ``<file>`` is the rest of the
line, a path relative to the server's image folder (``--image-dir``) of an image the camera
software wrote. Coordinates are in mm with the station's calibration, in px without, with
3 decimals, in the order of :class:`fgam.localizer.Result`'s points. ``NG`` is followed by
a reason code, a colon and one line for a person (``NG alarm: 1 of 2 points found, ...``).
Every ``LOCALIZE`` and every refusal is one row of the results log, and its reply ends in
the token ``id=N``, the row's id (``GET /v1/results/N``); a controller that reads the
documented fields first and ignores what follows them is unaffected. The ``OK`` of
``AUTH``, ``PING`` and ``QUIT`` has no row and no id.
"""

from __future__ import annotations

import asyncio
import hmac
import sys
import time

from fgam.calibration import Calibration
from fgam.serve.service import Answer, CellService, Refused

__all__ = ["TcpServer", "MAX_LINE"]

MAX_LINE = 4096
"""Longest request line in bytes; a longer one ends the connection with ``NG``."""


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
        Connections served at once; one more gets ``NG busy`` and is closed.
    """

    def __init__(
        self,
        service: CellService,
        host: str,
        port: int,
        idle_timeout: float = 300.0,
        max_connections: int = 64,
    ):
        self.service = service
        self.host, self.port = host, port
        self.idle_timeout = idle_timeout
        self.max_connections = max_connections
        self._connections = 0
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
        peer = writer.get_extra_info("peername")
        client = f"{peer[0]}:{peer[1]}" if isinstance(peer, tuple) else str(peer)
        if self._connections >= self.max_connections:
            writer.write(_ng("busy", f"more than {self.max_connections} connections; retry"))
            await self._close(writer)
            return
        self._connections += 1
        authed = self.service.config.token is None
        try:
            while True:
                try:
                    raw = await _read_line(reader, self.idle_timeout)
                except asyncio.IncompleteReadError as exc:
                    if exc.partial.strip():
                        reply = await self._refuse(
                            Refused(400, "request", "a request line must end with a newline"),
                            client,
                        )
                        writer.write(reply)
                    break
                except asyncio.LimitOverrunError:
                    refusal = Refused(400, "request", f"line longer than {MAX_LINE} bytes")
                    writer.write(await self._refuse(refusal, client))
                    break
                except (TimeoutError, asyncio.TimeoutError):
                    break
                reply, close, authed = await self._line(raw, client, authed)
                writer.write(reply)
                await writer.drain()
                if close:
                    break
        except (ConnectionError, OSError):
            pass
        finally:
            self._connections -= 1
            await self._close(writer)

    async def _line(self, raw: bytes, client: str, authed: bool) -> tuple[bytes, bool, bool]:
        """Answer one request line: (reply, close the connection, authenticated)."""
        try:
            line = raw.decode("ascii").rstrip("\r\n")
        except UnicodeDecodeError:
            exc = Refused(400, "request", "the line is not ASCII text")
            return await self._refuse(exc, client), not authed, authed
        if any(ord(c) < 32 and c != "\t" for c in line):
            exc = Refused(400, "request", "the line holds control characters")
            return await self._refuse(exc, client), not authed, authed
        cmd, _, rest = line.strip().partition(" ")
        cmd = cmd.upper()
        if not authed:
            token = self.service.config.token or ""
            if cmd == "AUTH" and hmac.compare_digest(rest.strip().encode(), token.encode()):
                return b"OK\r\n", False, True
            message = "wrong token" if cmd == "AUTH" else "send AUTH <token> first"
            return await self._refuse(Refused(401, "auth", message), client), True, False
        if cmd == "PING":
            return b"OK\r\n", False, authed
        if cmd == "QUIT":
            return b"OK\r\n", True, authed
        if cmd == "AUTH":
            return b"OK\r\n", False, authed
        if cmd != "LOCALIZE":
            what = f"unknown command {_clean(cmd, 20)!r}" if cmd else "empty line"
            exc = Refused(400, "request", f"{what}; use LOCALIZE <station> <file>, PING or QUIT")
            return await self._refuse(exc, client), False, authed
        return await self._localize(rest, client), False, authed

    async def _localize(self, rest: str, client: str) -> bytes:
        arrived, t0 = time.time(), time.perf_counter()
        svc = self.service
        station_arg, _, name = rest.strip().partition(" ")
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
