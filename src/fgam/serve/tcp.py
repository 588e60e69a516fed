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

Each connection is served on a thread of its own, with blocking reads and writes: a robot
keeps one connection open and sends one line at a time, and its request is read, localized,
logged and answered on that thread, with no hand-off to an event loop or a worker pool and
back (half a millisecond per request on a busy 2-core machine). At most ``--workers``
requests localize at once, over TCP and HTTP together (:meth:`CellService.worker_slot`).
"""

from __future__ import annotations

import asyncio
import hmac
import selectors
import socket
import threading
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


SEND_TIMEOUT = 30.0
"""Seconds a reply may take to leave; a client that stops reading loses its connection."""

LINGER_S = 1.0
"""Seconds a closing connection waits for its client to close too (its unread lines are
read and dropped, so that the last reply is not lost to a reset)."""


class _Closed(Exception):
    """The client closed its side; `partial` holds the bytes of a line it never ended."""

    def __init__(self, partial: bytes):
        self.partial = partial


class _TooLong(Exception):
    """A line longer than :data:`MAX_LINE`."""


class _Connection:
    """A client's socket, read line by line and written reply by reply (blocking)."""

    def __init__(self, sock: socket.socket, peer: object):
        self.sock = sock
        if isinstance(peer, tuple):
            self.client, self.host = f"{peer[0]}:{peer[1]}", str(peer[0])
        else:
            self.client = self.host = str(peer)
        self._buffer = bytearray()

    def readline(self, timeout: float) -> bytes:
        """The next line, with its ``\\n``, all of it within `timeout` seconds.

        Raises
        ------
        TimeoutError, _Closed, _TooLong
        """
        deadline = time.monotonic() + timeout
        while True:
            end = self._buffer.find(b"\n")
            if end > MAX_LINE or (end < 0 and len(self._buffer) > MAX_LINE):
                raise _TooLong
            if end >= 0:
                line = bytes(self._buffer[: end + 1])
                del self._buffer[: end + 1]
                return line
            left = deadline - time.monotonic()
            if left <= 0:
                raise TimeoutError
            self.sock.settimeout(left)
            chunk = self.sock.recv(65536)  # TimeoutError (socket.timeout) past the deadline
            if not chunk:
                raise _Closed(bytes(self._buffer))
            self._buffer += chunk

    def send(self, reply: bytes) -> None:
        self.sock.settimeout(SEND_TIMEOUT)
        self.sock.sendall(reply)

    def close(self) -> None:
        """Send the end of the stream, read what the client still sends for up to
        :data:`LINGER_S`, then close: closing a socket with unread bytes would reset the
        connection, and the client could lose the reply sent last."""
        try:
            self.sock.shutdown(socket.SHUT_WR)
            deadline = time.monotonic() + LINGER_S
            while (left := deadline - time.monotonic()) > 0:
                self.sock.settimeout(left)
                if not self.sock.recv(65536):
                    break
        except OSError:
            pass
        finally:
            self.sock.close()


def _turn_away(sock: socket.socket, threads: int) -> None:
    """``NG busy`` without a row, from the accepting thread, and close: a flood of
    connections gets no thread each."""
    try:
        sock.setblocking(False)
        sock.send(_ng("busy", f"{threads} connections are being served or refused; retry"))
    except OSError:
        pass
    finally:
        sock.close()


def _listeners(host: str, port: int) -> list[socket.socket]:
    """Listening sockets on every address `host` resolves to, as ``asyncio.start_server``
    binds them (OSError where none can be bound)."""
    infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM, flags=socket.AI_PASSIVE)
    out: list[socket.socket] = []
    try:
        for family, kind, proto, _, address in dict.fromkeys(infos):
            sock = socket.socket(family, kind, proto)
            out.append(sock)
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            if family == socket.AF_INET6:
                sock.setsockopt(socket.IPPROTO_IPV6, socket.IPV6_V6ONLY, 1)
            sock.bind(address)
            sock.listen(128)
    except OSError:
        for sock in out:
            sock.close()
        raise
    return out


class TcpServer:
    """Serve the line protocol for `service`: a thread accepts, one thread per connection
    serves it.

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
        self._lock = threading.Lock()  # the counts below, and the connections' set
        self._connections = 0
        self._pending: dict[str, int] = {}  # client address -> connections awaiting AUTH
        self._busy_rows = 0  # NG busy refusals being logged
        self._open: set[_Connection] = set()
        self._threads: set[threading.Thread] = set()
        self._listening: list[socket.socket] = []
        self._wake_r: socket.socket | None = None
        self._wake_w: socket.socket | None = None
        self._acceptor: threading.Thread | None = None

    def bind(self) -> None:
        """Bind and listen on the address (OSError where it cannot be bound); connections
        wait in the backlog until :meth:`start`."""
        if not self._listening:
            self._listening = _listeners(self.host, self.port)

    def unbind(self) -> None:
        """Close the listening sockets of a server that was bound but never started."""
        if self._acceptor is None:
            for sock in self._listening:
                sock.close()
            self._listening = []

    async def start(self) -> None:
        """Start serving, bound first where :meth:`bind` was not called (OSError where the
        address cannot be bound)."""
        self.bind()
        self._wake_r, self._wake_w = socket.socketpair()
        self._acceptor = threading.Thread(target=self._accept, name="fgam-tcp-accept", daemon=True)
        self._acceptor.start()

    async def stop(self) -> None:
        """Stop listening, end the connections and wait for their threads."""
        if self._acceptor is None:
            return
        await asyncio.get_running_loop().run_in_executor(None, self._stop)

    def _stop(self) -> None:
        assert self._wake_w is not None and self._acceptor is not None
        self._wake_w.send(b"x")
        self._acceptor.join()
        with self._lock:
            for conn in self._open:
                try:
                    conn.sock.shutdown(socket.SHUT_RDWR)  # its thread's read ends
                except OSError:
                    pass
            threads = list(self._threads)
        for thread in threads:
            thread.join(SEND_TIMEOUT)
        for sock in (*self._listening, self._wake_r, self._wake_w):
            if sock is not None:
                sock.close()
        self._acceptor = None

    def _accept(self) -> None:
        with selectors.DefaultSelector() as selector:
            for sock in self._listening:
                selector.register(sock, selectors.EVENT_READ)
            selector.register(self._wake_r, selectors.EVENT_READ)
            while True:
                for key, _ in selector.select():
                    if key.fileobj is self._wake_r:
                        return
                    try:
                        sock, peer = key.fileobj.accept()  # type: ignore[union-attr]
                    except OSError:
                        continue  # the client went away before it was accepted
                    sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
                    conn = _Connection(sock, peer)
                    thread = threading.Thread(
                        target=self._handle, args=(conn,), name="fgam-tcp", daemon=True
                    )
                    with self._lock:
                        crowded = len(self._threads) >= self._most_threads
                        if not crowded:
                            self._open.add(conn)
                            self._threads.add(thread)
                    if crowded:
                        _turn_away(sock, len(self._threads))
                    else:
                        thread.start()

    @property
    def _most_threads(self) -> int:
        """Connection threads at most: those served, those awaiting AUTH, and those
        answered ``NG busy`` with a row; a connection beyond them is turned away at once."""
        return self.max_connections + self.max_pending + MAX_BUSY_ROWS

    def _refuse(self, exc: Refused, client: str, station: str | None = None) -> bytes:
        if exc.record_id is None:
            self.service.refuse(exc, "tcp", client, station)
        return _ng(exc.code, exc.message, exc.record_id)

    def _handle(self, conn: _Connection) -> None:
        try:
            if self.service.config.token is None:
                self._admit(conn)
            else:
                self._authenticate(conn)
        except OSError:
            pass  # the client went away, or the server stops
        finally:
            conn.close()
            with self._lock:
                self._open.discard(conn)
                self._threads.discard(threading.current_thread())

    def _authenticate(self, conn: _Connection) -> None:
        """Hold one of the slots of the connections awaiting AUTH while the first line is
        read and checked; serve the connection once it has authenticated."""
        host = conn.host
        with self._lock:
            full = self._pending_full(host)
            if full is None:
                self._pending[host] = self._pending.get(host, 0) + 1
        if full is not None:
            conn.send(self._busy(full, conn.client))
            return
        try:
            authed = self._first_line(conn)
        finally:
            with self._lock:
                self._pending[host] -= 1
                if not self._pending[host]:
                    del self._pending[host]
        if authed:
            self._admit(conn, b"OK\r\n")

    def _pending_full(self, host: str) -> str | None:
        """Why a new connection from `host` finds no slot among those awaiting AUTH; None
        when there is one (called under the lock)."""
        if self._pending.get(host, 0) >= self.max_pending_per_host:
            return f"more than {self.max_pending_per_host} connections from {host} await AUTH"
        if sum(self._pending.values()) >= self.max_pending:
            return f"more than {self.max_pending} connections await AUTH"
        return None

    def _busy(self, why: str, client: str) -> bytes:
        """``NG busy`` for a connection refused for want of a slot: logged while fewer than
        :data:`MAX_BUSY_ROWS` are, else at once without a row."""
        refusal = Refused(503, "busy", f"{why}; retry")
        with self._lock:
            logging = self._busy_rows < MAX_BUSY_ROWS
            if logging:
                self._busy_rows += 1
        if not logging:
            return _ng(refusal.code, refusal.message)
        try:
            return self._refuse(refusal, client)
        finally:
            with self._lock:
                self._busy_rows -= 1

    def _first_line(self, conn: _Connection) -> bool:
        """Read the first line within the AUTH deadline: True for ``AUTH`` with the right
        token; else False, after the ``NG`` that says why."""
        late = Refused(401, "auth", f"no AUTH <token> line within {self.auth_timeout:g} s")
        raw = self._next_line(conn, self.auth_timeout, late)
        if raw is None:
            return False
        try:
            cmd, rest = _split(_decode(raw))
            if cmd.upper() != "AUTH":
                raise Refused(401, "auth", "send AUTH <token> first")
            if not _token_matches(rest, self.service.config.token or ""):
                raise Refused(401, "auth", "wrong token")
        except Refused as exc:
            conn.send(self._refuse(exc, conn.client))
            return False
        return True

    def _admit(self, conn: _Connection, greeting: bytes = b"") -> None:
        """Take a connection slot and serve the connection, or refuse it (``NG busy``)."""
        with self._lock:
            admitted = self._connections < self.max_connections
            if admitted:
                self._connections += 1
        if not admitted:
            conn.send(self._busy(f"more than {self.max_connections} connections", conn.client))
            return
        try:
            if greeting:
                conn.send(greeting)
            self._serve(conn)
        finally:
            with self._lock:
                self._connections -= 1

    def _serve(self, conn: _Connection) -> None:
        """Answer request lines until the client quits, goes silent or breaks the protocol."""
        while (raw := self._next_line(conn, self.idle_timeout)) is not None:
            reply, close = self._line(raw, conn.client)
            conn.send(reply)
            if close:
                return

    def _next_line(
        self, conn: _Connection, timeout: float, late: Refused | None = None
    ) -> bytes | None:
        """The next line within `timeout`; None when the connection is to end, after the
        ``NG`` that says why (`late` on a timeout; none there by default)."""
        try:
            return conn.readline(timeout)
        except _Closed as exc:
            refusal = None
            if exc.partial.strip():
                refusal = Refused(400, "request", "a request line must end with a newline")
        except _TooLong:
            refusal = Refused(400, "request", f"line longer than {MAX_LINE} bytes")
        except TimeoutError:
            refusal = late
        if refusal is not None:
            conn.send(self._refuse(refusal, conn.client))
        return None

    def _line(self, raw: bytes, client: str) -> tuple[bytes, bool]:
        """Answer one request line of a connection being served (authenticated, or to a
        server without a token): (reply, close the connection)."""
        try:
            word, rest = _split(_decode(raw))
        except Refused as exc:
            return self._refuse(exc, client), False
        cmd = word.upper()
        if cmd == "PING":
            return b"OK\r\n", False
        if cmd == "QUIT":
            return b"OK\r\n", True
        if cmd == "AUTH":
            token = self.service.config.token
            if token is None or _token_matches(rest, token):
                return b"OK\r\n", False
            return self._refuse(Refused(401, "auth", "wrong token"), client), False
        if cmd != "LOCALIZE":
            what = f"unknown command {_clean(word, 20)!r}" if word else "empty line"
            exc = Refused(400, "request", f"{what}; use LOCALIZE <station> <file>, PING or QUIT")
            return self._refuse(exc, client), False
        return self._localize(rest, client), False

    def _localize(self, rest: str, client: str) -> bytes:
        arrived, t0 = time.time(), time.perf_counter()
        svc = self.service
        station_arg, name = _split(rest)
        station = None if station_arg in ("", "-") else station_arg
        name = name.strip()
        try:
            if not name:
                raise Refused(400, "request", "usage: LOCALIZE <station> <file>")
            station, calib = svc.station(station)
            if not svc.try_admit():
                raise Refused(503, "busy", "the server is busy; retry in a second")
        except Refused as exc:
            return self._refuse(exc, client, station)
        try:
            with svc.worker_slot():
                answer = self._run(name, station, calib, client, arrived, t0)
        except Refused as exc:
            return self._refuse(exc, client, station)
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
        # Once a worker slot is taken: the file is read, then localized.
        t_worker = time.perf_counter()
        svc = self.service
        try:
            data = svc.read_image_file(svc.image_path(name))
        except Refused as exc:
            raise svc.refuse(exc, "tcp", client, station, arrived) from None
        return svc.localize(
            data, station, calib, "tcp", client, arrived, t0, time.perf_counter(), t_worker
        )
