"""The TCP line protocol of ``fgam serve``: real sockets to a real server on loopback."""

import asyncio
import re
import select
import socket
import sqlite3
import threading
import time
from concurrent.futures import ThreadPoolExecutor

import cv2
import numpy as np
import pytest

pytest.importorskip("fastapi")
pytest.importorskip("uvicorn")

from _serve import (  # noqa: E402
    LineClient,
    Server,
    alarm_image,
    encode,
    free_port,
    get_json,
    post_image,
    scene_images,
)

from fgam.calibration import Calibration, fit_calibration  # noqa: E402
from fgam.serve.service import CellService, ServeConfig  # noqa: E402
from fgam.serve.tcp import MAX_BUSY_ROWS, MAX_PENDING_PER_HOST, TcpServer  # noqa: E402

TOKEN = "s3cret-token-0123456789"


@pytest.fixture(scope="module")
def cell(tmp_path_factory):
    work = tmp_path_factory.mktemp("tcp")
    pixels = np.array([[0, 0], [1280, 0], [1280, 1024], [0, 1024.0]])
    calib = fit_calibration(pixels, pixels * 0.25 + [10.0, 20.0]).save(work / "line1.json")
    images = work / "images"
    (images / "sub").mkdir(parents=True)
    for i, gray in enumerate(scene_images(2)):
        cv2.imwrite(str(images / f"part {i}.bmp"), gray)
    cv2.imwrite(str(images / "sub" / "alarm.png"), alarm_image())
    (work / "secret.bmp").write_bytes(encode(scene_images(1)[0], ".bmp"))
    (images / "link.bmp").symlink_to(work / "secret.bmp")
    (images / "notes.txt").write_text("not an image")
    server = Server(work, "--calibration", f"line1={calib}", "--image-dir", str(images)).start()
    yield server
    server.stop()


@pytest.fixture(scope="module")
def guarded(tmp_path_factory):
    """A server with a token."""
    work = tmp_path_factory.mktemp("tcp-guarded")
    (work / "token").write_text(TOKEN + "\n")
    (work / "images").mkdir()
    cv2.imwrite(str(work / "images" / "s.png"), scene_images(1)[0])
    server = Server(
        work, "--token-file", str(work / "token"), "--image-dir", str(work / "images")
    ).start()
    yield server
    server.stop()


def connect(port: int, source: str = "127.0.0.1", timeout: float = 10) -> socket.socket:
    """A TCP connection to the server on loopback, from the loopback address `source`."""
    return socket.create_connection(("127.0.0.1", port), timeout, source_address=(source, 0))


def reply_of(sock: socket.socket) -> str:
    """The next reply line on `sock` ("" when the server has closed it)."""
    data = b""
    while not data.endswith(b"\n") and (chunk := sock.recv(1)):
        data += chunk
    return data.decode("ascii")


def serve_during(service: CellService, scenario, **options):
    """``scenario(port)`` (blocking socket code) on a thread, while a :class:`TcpServer`
    over `service` with `options` serves on the event loop; what it returns."""

    async def run():
        port = free_port()
        server = TcpServer(service, "127.0.0.1", port, **options)
        await server.start()
        try:
            return await asyncio.to_thread(scenario, port)
        finally:
            await server.stop()

    return asyncio.run(run())


def logged(service: CellService, reply: str) -> dict:
    """The log row whose id ends `reply`."""
    match = re.search(r" id=(\d+)\r\n$", reply)
    assert match, reply
    return service.log.get(int(match.group(1)))


@pytest.fixture(scope="module")
def open_service(tmp_path_factory):
    """A cell service without a token, for servers run in this process."""
    db = tmp_path_factory.mktemp("tcp-open") / "r.sqlite"
    service = CellService(ServeConfig(db=db, workers=1, threads=1))
    yield service
    service.close()


@pytest.fixture(scope="module")
def token_service(tmp_path_factory):
    """A cell service with a token, for servers run in this process."""
    db = tmp_path_factory.mktemp("tcp-token") / "r.sqlite"
    service = CellService(ServeConfig(db=db, token=TOKEN, workers=1, threads=1))
    yield service
    service.close()


def test_ok_line_in_mm_matches_http(cell):
    client = LineClient(cell.tcp_port)
    try:
        assert client.send("PING") == "OK\r\n"
        reply = client.send("LOCALIZE line1 part 0.bmp")
        again = client.send("localize - part 0.bmp")  # default station, lower-case command
        assert client.send("QUIT") == "OK\r\n"
        assert client.file.readline() == b""
    finally:
        client.close()
    assert reply.endswith("\r\n")
    # The documented fields first, then the log row's id: each request has its own row.
    fields, other = reply.split(), again.split()
    assert fields[0] == "OK" and len(fields) == 6 and fields[:5] == other[:5]
    first, second = (int(re.fullmatch(r"id=(\d+)", f[5]).group(1)) for f in (fields, other))
    assert second > first
    status, row = get_json(cell.port, f"/v1/results/{first}")
    assert status == 200 and row["protocol"] == "tcp" and row["status"] == "ok"
    np.testing.assert_allclose(
        [float(v) for v in fields[1:5]], np.ravel(row["points_mm"]), atol=6e-4
    )
    data = (cell.workdir / "images" / "part 0.bmp").read_bytes()
    status, _, body = post_image(cell.port, data, station="line1")
    assert status == 200
    np.testing.assert_allclose(
        [float(v) for v in fields[1:5]], np.ravel(body["points_mm"]), atol=6e-4
    )
    calib = Calibration.load(cell.workdir / "line1.json")
    np.testing.assert_allclose(body["points_mm"], calib.to_robot(body["points_px"]), atol=1e-9)


@pytest.mark.parametrize(
    ("line", "reply"),
    [
        ("LOCALIZE line1 ../secret.bmp", "NG path: '../secret.bmp' leaves the image folder"),
        ("LOCALIZE line1 sub/../../secret.bmp", "NG path: 'sub/../../secret.bmp' leaves"),
        ("LOCALIZE line1 /etc/hostname", "NG path: '/etc/hostname' leaves the image folder"),
        ("LOCALIZE line1 link.bmp", "NG path: 'link.bmp' leaves the image folder"),
        ("LOCALIZE line1 missing.bmp", "NG path: no image file 'missing.bmp'"),
        ("LOCALIZE line1 sub", "NG path: no image file 'sub'"),
        ("LOCALIZE line1 notes.txt", "NG image: the body is not a PNG, BMP, TIFF or JPEG image"),
        ("LOCALIZE line2 part 0.bmp", "NG station: unknown station 'line2' (known: line1)"),
        ("LOCALIZE line1", "NG request: usage: LOCALIZE <station> <file>"),
        ("LOCALIZE line1 sub/alarm.png", "NG alarm: 1 of 2 points found"),
        ("HELLO robot", "NG request: unknown command 'HELLO'"),
        ("", "NG request: empty line"),
        (b"LOCALIZE line1 \xff\xfe.bmp", "NG request: the line is not ASCII text"),
        (b"LOCALIZE\x07 line1 x.bmp", "NG request: the line holds control characters"),
    ],
    ids=lambda v: v[:28] if isinstance(v, str) else "bytes",
)
def test_each_bad_line_gets_an_ng_and_the_connection_goes_on(cell, line, reply):
    client = LineClient(cell.tcp_port)
    try:
        got = client.send(line)
        assert got.startswith(reply) and got.endswith("\r\n"), got
        assert client.send("PING") == "OK\r\n"
    finally:
        client.close()
    # The reply ends in the id of the row that logs it.
    record_id = int(re.search(r" id=(\d+)\r\n$", got).group(1))
    status, row = get_json(cell.port, f"/v1/results/{record_id}")
    assert status == 200 and row["protocol"] == "tcp"
    assert row["status"] == ("alarm" if reply.startswith("NG alarm") else "refused")
    code = "alarm" if row["status"] == "alarm" else row["reason"]
    assert got.startswith(f"NG {code}: ")


def test_garbage_long_lines_and_half_lines(cell):
    # A line over 4096 bytes: NG, then the server closes the connection.
    client = LineClient(cell.tcp_port)
    assert client.send(b"A" * 10000).startswith("NG request: line longer than 4096 bytes")
    assert client.file.readline() == b""
    client.close()
    # Binary garbage and a last line without a newline: an NG each, nothing breaks.
    with socket.create_connection(("127.0.0.1", cell.tcp_port), timeout=30) as s:
        s.sendall(np.random.default_rng(5).bytes(3000).replace(b"\n", b"") + b"\n" + b"LOCAL")
        s.shutdown(socket.SHUT_WR)
        data = b""
        while chunk := s.recv(4096):
            data += chunk
    lines = data.decode("ascii").splitlines()
    assert len(lines) == 2 and all(line.startswith("NG request:") for line in lines)
    assert "must end with a newline" in lines[1]
    client = LineClient(cell.tcp_port)
    assert client.send("PING") == "OK\r\n"
    client.close()


def test_tcp_requests_are_logged(cell):
    client = LineClient(cell.tcp_port)
    replies = [
        client.send("LOCALIZE line1 part 1.bmp"),
        client.send("LOCALIZE line1 ../secret.bmp"),
    ]
    client.close()
    ids = [int(r.rsplit("id=", 1)[1]) for r in replies]
    with sqlite3.connect(cell.db) as conn:
        rows = [
            conn.execute(
                "SELECT status, reason, station, protocol FROM results WHERE id = ?", (i,)
            ).fetchone()
            for i in ids
        ]
    assert rows == [("ok", None, "line1", "tcp"), ("refused", "path", "line1", "tcp")]


def test_a_silent_connection_is_closed_after_the_idle_timeout(tmp_path):
    # In process, with a short idle timeout: a line is answered, then silence ends the
    # connection (and a new connection is served again).
    service = CellService(ServeConfig(db=tmp_path / "r.sqlite", workers=1, threads=1))

    def client(port: int) -> tuple[bytes, bytes, float]:
        with socket.create_connection(("127.0.0.1", port), timeout=10) as s:
            s.sendall(b"PING\n")
            reply = s.recv(64)
            t0 = time.monotonic()
            closed = s.recv(64)  # b"" once the server closes the connection
            return reply, closed, time.monotonic() - t0

    async def run() -> list[tuple[bytes, bytes, float]]:
        port = free_port()
        server = TcpServer(service, "127.0.0.1", port, idle_timeout=0.3)
        await server.start()
        try:
            return [await asyncio.to_thread(client, port) for _ in range(2)]
        finally:
            await server.stop()

    try:
        for reply, closed, waited in asyncio.run(run()):
            assert reply == b"OK\r\n" and closed == b"" and 0.2 < waited < 5
    finally:
        service.close()


def test_fields_may_be_separated_by_tabs(cell):
    client = LineClient(cell.tcp_port)
    try:
        spaced = client.send("LOCALIZE line1 part 0.bmp").split()
        tabbed = client.send("LOCALIZE\tline1\tpart 0.bmp").split()
        mixed = client.send("localize \t-\t  part 0.bmp\t").split()
        unknown = client.send("HELLO\tthere robot")
        assert client.send("PING\t") == "OK\r\n"
    finally:
        client.close()
    assert spaced[0] == tabbed[0] == mixed[0] == "OK"
    assert spaced[1:5] == tabbed[1:5] == mixed[1:5]
    # An unknown command is named alone, as sent, not the whole line upper-cased.
    assert unknown.startswith("NG request: unknown command 'HELLO'; use LOCALIZE"), unknown


def test_a_second_auth_is_checked(guarded):
    client = LineClient(guarded.tcp_port)
    try:
        assert client.send(f"AUTH {TOKEN}") == "OK\r\n"
        wrong = client.send("AUTH wrong-" + TOKEN)
        assert re.fullmatch(r"NG auth: wrong token id=\d+\r\n", wrong), wrong
        assert client.send("PING") == "OK\r\n"  # the connection goes on
        assert client.send(f"AUTH {TOKEN}") == "OK\r\n"
        assert client.send("LOCALIZE - s.png").startswith("OK ")
    finally:
        client.close()
    status, row = get_json(guarded.port, f"/v1/results/{int(wrong.rsplit('=', 1)[1])}", TOKEN)
    assert status == 200 and row["reason"] == "auth" and row["protocol"] == "tcp"


def test_silent_connections_do_not_lock_out_a_robot_with_the_token(guarded):
    # 70 connections from one address that never send AUTH: those beyond the few awaiting
    # AUTH per address are refused at once, and hold no slot of the authenticated ones.
    silent = [connect(guarded.tcp_port) for _ in range(70)]
    try:
        with connect(guarded.tcp_port, "127.0.0.2") as robot:
            robot.sendall(f"AUTH {TOKEN}\nLOCALIZE - s.png\n".encode())
            assert reply_of(robot) == "OK\r\n"
            assert reply_of(robot).startswith("OK ")
        refused, deadline = {}, time.monotonic() + 10
        while len(refused) < len(silent) - MAX_PENDING_PER_HOST and time.monotonic() < deadline:
            ready, _, _ = select.select([s for s in silent if s not in refused], [], [], 1)
            refused.update((s, reply_of(s)) for s in ready)
        assert len(refused) == len(silent) - MAX_PENDING_PER_HOST
        busy = f"NG busy: more than {MAX_PENDING_PER_HOST} connections from 127.0.0.1 await AUTH"
        assert all(r.startswith(busy) for r in refused.values()), set(refused.values())
        assert all(reply_of(s) == "" for s in refused)  # closed
    finally:
        for s in silent:
            s.close()


def test_auth_must_come_within_the_deadline(token_service):
    def scenario(port: int) -> list[tuple[str, str, float]]:
        out = []
        for first in (b"", b"AUTH s3cret"):  # silence, and a first line never ended
            with connect(port) as s:
                s.sendall(first)
                t0 = time.monotonic()
                reply = reply_of(s)
                out.append((reply, reply_of(s), time.monotonic() - t0))
        with connect(port) as s:  # the slots are free again
            s.sendall(f"AUTH {TOKEN}\nPING\n".encode())
            out.append((reply_of(s), reply_of(s), 0.0))
        return out

    *late, fine = serve_during(token_service, scenario, auth_timeout=0.3)
    for reply, after, waited in late:
        assert reply.startswith("NG auth: no AUTH <token> line within 0.3 s id=")
        assert after == "" and 0.2 < waited < 5
        row = logged(token_service, reply)
        assert row["status"] == "refused" and row["reason"] == "auth"
    assert fine == ("OK\r\n", "OK\r\n", 0.0)


def test_connections_awaiting_auth_are_capped_per_address_and_in_all(token_service):
    def scenario(port: int) -> dict[str, str]:
        held, out = [], {}
        try:
            held += [connect(port), connect(port)]  # two await AUTH from 127.0.0.1
            with connect(port) as s:
                out["third from one address"] = reply_of(s)
            robot = connect(port, "127.0.0.2")
            held.append(robot)
            robot.sendall(f"AUTH {TOKEN}\nPING\n".encode())
            out["robot"] = reply_of(robot) + reply_of(robot)
            with connect(port, "127.0.0.3") as s:  # the one authenticated slot is taken
                s.sendall(f"AUTH {TOKEN}\n".encode())
                out["second robot"] = reply_of(s)
            held += [connect(port, "127.0.0.3"), connect(port, "127.0.0.4")]
            with connect(port, "127.0.0.5") as s:
                out["fifth awaiting AUTH"] = reply_of(s)
        finally:
            for s in held:
                s.close()
        return out

    got = serve_during(
        token_service,
        scenario,
        auth_timeout=30,
        max_connections=1,
        max_pending=4,
        max_pending_per_host=2,
    )
    assert got["robot"] == "OK\r\nOK\r\n"
    expected = {
        "third from one address": "more than 2 connections from 127.0.0.1 await AUTH; retry",
        "second robot": "more than 1 connections; retry",
        "fifth awaiting AUTH": "more than 4 connections await AUTH; retry",
    }
    for what, message in expected.items():
        assert got[what].startswith(f"NG busy: {message} id="), (what, got[what])
        row = logged(token_service, got[what])
        assert row["reason"] == "busy" and row["http_status"] == 503 and row["protocol"] == "tcp"


def test_a_connection_beyond_the_cap_is_refused_with_a_logged_ng(open_service):
    def scenario(port: int) -> tuple[str, str, str]:
        with connect(port) as first:
            first.sendall(b"PING\n")
            ok = reply_of(first)
            with connect(port) as second:
                busy, after = reply_of(second), reply_of(second)
        return ok, busy, after

    ok, busy, after = serve_during(open_service, scenario, max_connections=1)
    assert ok == "OK\r\n" and after == ""
    assert busy.startswith("NG busy: more than 1 connections; retry id="), busy
    row = logged(open_service, busy)
    assert row["status"] == "refused" and row["reason"] == "busy" and row["protocol"] == "tcp"


@pytest.mark.parametrize("workers", [1, 2])
def test_connections_localize_at_most_workers_at_once(tmp_path, workers):
    # Each connection has a thread of its own; the localizing is held to the workers'
    # slots all the same (counted around the real localizer's calls).
    (tmp_path / "images").mkdir()
    cv2.imwrite(str(tmp_path / "images" / "s.png"), scene_images(1)[0])
    config = ServeConfig(
        db=tmp_path / "r.sqlite", image_dir=tmp_path / "images", workers=workers, threads=1
    )
    service = CellService(config)
    real, lock, count = service.localizer.localize, threading.Lock(), {"now": 0, "most": 0}

    def counted(image):
        with lock:
            count["now"] += 1
            count["most"] = max(count["most"], count["now"])
        try:
            time.sleep(0.05)  # a slow localize: the requests overlap
            return real(image)
        finally:
            with lock:
                count["now"] -= 1

    service.localizer.localize = counted

    def scenario(port: int) -> list[str]:
        def one(_: int) -> str:
            with connect(port) as s:
                s.sendall(b"LOCALIZE - s.png\n")
                return reply_of(s)

        with ThreadPoolExecutor(4) as pool:
            return list(pool.map(one, range(4)))

    try:
        replies = serve_during(service, scenario)
    finally:
        service.close()
    assert all(r.startswith("OK ") for r in replies), replies
    assert count["most"] == workers


def test_stopping_ends_the_open_connections(open_service):
    def scenario(port: int) -> socket.socket:
        s = connect(port)
        s.sendall(b"PING\n")
        assert reply_of(s) == "OK\r\n"
        return s  # left open, silent: the server is stopped meanwhile

    t0 = time.monotonic()
    s = serve_during(open_service, scenario)
    try:
        assert time.monotonic() - t0 < 5  # not the 300 s idle timeout
        assert reply_of(s) == ""  # closed by the server
    finally:
        s.close()


def test_a_flood_of_connections_gets_no_thread_each(token_service):
    # Beyond the connections served, awaiting AUTH and being refused with a row, a new
    # connection is answered NG busy at once by the accepting thread.
    def scenario(port: int) -> tuple[list[str], int]:
        before = threading.active_count()
        socks = [connect(port) for _ in range(80)]
        try:
            replies = [reply_of(s) for s in socks[1:]]  # the first awaits its AUTH
            return replies, threading.active_count() - before
        finally:
            for s in socks:
                s.close()

    cap = dict(max_connections=1, max_pending=1, max_pending_per_host=1)
    replies, threads = serve_during(token_service, scenario, auth_timeout=30, **cap)
    assert all(r.startswith("NG busy: ") for r in replies), set(replies)
    assert any("being served or refused; retry\r\n" in r for r in replies)  # turned away
    assert threads <= 1 + 1 + MAX_BUSY_ROWS  # (+ the acceptor, counted in `before`)


def test_a_tcp_port_in_use_is_one_line_before_anything_serves(tmp_path, capsys):
    from fgam.cli import main

    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        argv = ["serve", "--port", str(free_port()), "--tcp-port", str(port)]
        assert main([*argv, "--db", str(tmp_path / "r.sqlite")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [
        f"fgam serve: error: the server could not listen on TCP port {port} of 127.0.0.1: "
        "Address already in use"
    ]
