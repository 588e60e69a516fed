"""The TCP line protocol of ``fgam serve``: real sockets to a real server on loopback."""

import asyncio
import re
import socket
import sqlite3
import time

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
from fgam.serve.tcp import TcpServer  # noqa: E402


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
