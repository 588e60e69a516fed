"""The HTTP API of ``fgam serve``: a real server (uvicorn) on loopback, real SQLite, real images."""

import hashlib
import http.client
import json
import socket
import sqlite3
import subprocess
import sys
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
    get_json,
    post_image,
    request,
    scene_images,
    tiff_claiming,
)

from fgam.calibration import Calibration, fit_calibration  # noqa: E402

TOKEN = "s3cret-token-0123456789"
MAX_BODY_MB = 4
STATUS = ("ok", "alarm", "refused")


def write_calibration(path, scale, offset):
    pixels = np.array([[0, 0], [1280, 0], [1280, 1024], [0, 1024], [640, 512.0]])
    robot = pixels * scale + offset
    return fit_calibration(pixels, robot).save(path)


@pytest.fixture(scope="module")
def cell(tmp_path_factory):
    work = tmp_path_factory.mktemp("cell")
    a = write_calibration(work / "a.json", 0.1, [100.0, -50.0])
    b = write_calibration(work / "b.json", 0.2, [0.0, 0.0])
    (work / "images").mkdir()
    server = Server(
        work,
        "--calibration",
        f"a={a}",
        "--calibration",
        f"b={b}",
        "--keep",
        str(work / "kept"),
        "--image-dir",
        str(work / "images"),
        "--max-body-mb",
        str(MAX_BODY_MB),
    ).start()
    yield server
    server.stop()


@pytest.fixture(scope="module")
def guarded(tmp_path_factory):
    """A server with a token and room for one request at a time (1 worker, no queue)."""
    work = tmp_path_factory.mktemp("guarded")
    (work / "token").write_text(TOKEN + "\n")
    (work / "images").mkdir()
    server = Server(
        work,
        "--token-file",
        str(work / "token"),
        "--workers",
        "1",
        "--queue",
        "0",
        "--image-dir",
        str(work / "images"),
    ).start()
    yield server
    server.stop()


@pytest.fixture(scope="module")
def images():
    return scene_images(2)


def test_health_and_openapi(cell):
    status, health = get_json(cell.port, "/v1/health")
    assert status == 200 and health["k"] == 2 and health["stations"] == ["a", "b"]
    status, schema = get_json(cell.port, "/openapi.json")
    assert status == 200
    for path in ("/v1/localize", "/v1/results", "/v1/results/{record_id}", "/v1/stats"):
        assert path in schema["paths"]
    assert "LocalizeResponse" in schema["components"]["schemas"]


@pytest.mark.parametrize("ext", [".bmp", ".png", ".jpg", ".tif"])
def test_localize_each_format_in_px_and_mm(cell, images, localizer, ext):
    gray = images[0]
    data = encode(gray, ext)
    status, _, body = post_image(cell.port, data, station="a")
    assert status == 200, body
    assert body["ok"] and body["alarm"] is None and body["station"] == "a"
    assert body["image"]["format"] == {".jpg": "jpeg", ".tif": "tiff"}.get(ext, ext[1:])
    assert body["image"]["width"] == 1280 and body["image"]["height"] == 1024
    assert body["image"]["sha256"] == hashlib.sha256(data).hexdigest()
    # The same pixels as the library on the same decoded image ...
    decoded = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_GRAYSCALE)
    expected = localizer.localize(decoded)
    np.testing.assert_allclose(body["points_px"], [[p.x, p.y] for p in expected.points], atol=1e-9)
    # ... and the same millimetres as Calibration.to_robot.
    calib = Calibration.load(cell.workdir / "a.json")
    np.testing.assert_allclose(body["points_mm"], calib.to_robot(body["points_px"]), atol=1e-9)
    assert body["points"][0]["X_mm"] == body["points_mm"][0][0]
    t = body["timings_ms"]
    assert {"image_decode", "localize", "log", "server"} <= set(t)
    assert t["server"] >= t["image_decode"] + t["localize"]["total"]
    status, row = get_json(cell.port, f"/v1/results/{body['id']}")
    assert status == 200 and row["status"] == "ok" and row["station"] == "a"
    assert row["points_mm"] == body["points_mm"] and row["sha256"] == body["image"]["sha256"]


def test_results_query(cell, images):
    ids = [post_image(cell.port, encode(g, ".png"), station="b")[2]["id"] for g in images]
    status, rows = get_json(cell.port, "/v1/results?status=ok&limit=2&since=1h")
    assert status == 200 and [r["id"] for r in rows] == ids[::-1]
    assert get_json(cell.port, "/v1/results?status=bogus")[0] == 400
    assert get_json(cell.port, "/v1/results?since=yesterday")[0] == 400
    assert get_json(cell.port, "/v1/results?limit=0")[0] == 422
    assert get_json(cell.port, "/v1/results/999999")[0] == 404
    for path in ("/v1/results/9223372036854775808", "/v1/results/10000000000000000000/overlay.png"):
        assert get_json(cell.port, path)[0] == 404, path  # beyond SQLite's ids: no such row
    assert get_json(cell.port, "/v1/results?since=20991231") == (200, [])  # a date, not 1970
    assert get_json(cell.port, "/v1/stats?since=&window=10")[0] == 200  # empty: no limit
    status, body = get_json(cell.port, "/v1/results?since=2099")
    assert status == 400 and body["detail"].startswith("since '2099': a unix time has 10 digits")


def test_alarm_is_kept_and_drawn(cell, images):
    status, _, alarm = post_image(cell.port, encode(alarm_image(), ".bmp"), station="a")
    assert status == 200 and not alarm["ok"] and "1 of 2 points found" in alarm["alarm"]
    assert alarm["image"]["kept"]
    kept = list((cell.workdir / "kept").iterdir())
    assert [p.name for p in kept] == [alarm["image"]["sha256"] + ".bmp"]
    _, _, ok = post_image(cell.port, encode(images[1], ".png"), station="a")
    assert ok["ok"] and not ok["image"]["kept"]
    _, _, last = post_image(cell.port, encode(images[0], ".png"), station="a")
    # The kept alarm (not the last request) is drawn from disk; an ok image is not kept.
    for record, expected in ((alarm, 200), (ok, 404), (last, 200)):
        status, headers, png = request(cell.port, "GET", f"/v1/results/{record['id']}/overlay.png")
        assert status == expected
        if expected == 200:
            assert headers["content-type"] == "image/png"
            img = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)
            assert img.shape == (1024, 1280, 3)
    status, row = get_json(cell.port, f"/v1/results/{alarm['id']}")
    assert row["status"] == "alarm" and row["reason"] == "few_rois" and row["kept"]


def _raw(port, data, read_timeout=20):
    """Send raw bytes, return the response's status line and body (the server may close)."""
    with socket.create_connection(("127.0.0.1", port), timeout=read_timeout) as s:
        s.sendall(data)
        reply = b""
        while b"\r\n\r\n" not in reply or len(reply.split(b"\r\n\r\n", 1)[1]) == 0:
            chunk = s.recv(65536)
            if not chunk:
                break
            reply += chunk
    head, _, body = reply.partition(b"\r\n\r\n")
    return int(head.split()[1]), body


def _bad_bodies(images):
    png = encode(images[0], ".png")
    bmp = encode(images[0], ".bmp")
    jpg = encode(images[0], ".jpg")
    tif = encode(images[0], ".tif")
    bomb = bytearray(encode(np.zeros((8, 8), np.uint8), ".png"))
    bomb[16:24] = (100000).to_bytes(4, "big") * 2  # IHDR says 100000 x 100000
    return [
        ("empty", b"", "a", 400, "empty"),
        ("text", b"hello, this is not an image", "a", 415, "not a PNG, BMP, TIFF or JPEG"),
        ("random", np.random.default_rng(1).bytes(5000), "a", 415, "not a PNG"),
        ("truncated-png", png[: len(png) // 2], "a", 400, "could not be decoded"),
        ("truncated-bmp", bmp[: len(bmp) // 2], "a", 400, "BMP is truncated"),
        ("truncated-jpeg", jpg[: len(jpg) // 2], "a", 400, "JPEG is truncated"),
        ("truncated-tiff", tif[: len(tif) // 3], "a", 400, "TIFF header is truncated"),
        ("header-only-png", png[:20], "a", 400, "header is truncated"),
        ("bomb", bytes(bomb), "a", 400, "more than"),
        ("tiff-bomb", tiff_claiming(tif, 100000, 100000), "a", 400, "declares 100000x100000 px"),
        ("oversized", b"\x89PNG\r\n\x1a\n" + bytes(MAX_BODY_MB << 20), "a", 413, "over the limit"),
        ("unknown-station", png, "zz", 404, "unknown station 'zz' (known: a, b)"),
        ("bad-station", png, "a%2Fb", 400, "station names are"),
        ("no-station", png, None, 400, "name the station"),
    ]


def test_bad_requests_get_a_4xx_that_names_the_problem(cell, images):
    ids = []
    for name, body, station, expected, text in _bad_bodies(images):
        status, _, reply = post_image(cell.port, body, station=station)
        assert status == expected, (name, reply)
        assert text in reply["detail"], (name, reply)
        ids.append(reply["id"])
        assert cell.alive()
    # A huge Content-Length is refused before any of the body is sent.
    head = b"POST /v1/localize?station=a HTTP/1.1\r\nHost: x\r\nContent-Length: 999999999\r\n\r\n"
    t0 = time.monotonic()
    status, body = _raw(cell.port, head)
    assert status == 413 and time.monotonic() - t0 < 10
    ids.append(json.loads(body)["id"])
    # A chunked body without a length is cut off at the limit.
    chunk = bytes(1 << 20)
    chunked = b"".join(b"%x\r\n%s\r\n" % (len(chunk), chunk) for _ in range(MAX_BODY_MB + 1))
    head = b"POST /v1/localize?station=a HTTP/1.1\r\nHost: x\r\nTransfer-Encoding: chunked\r\n\r\n"
    status, body = _raw(cell.port, head + chunked + b"0\r\n\r\n")
    assert status == 413
    ids.append(json.loads(body)["id"])
    # Garbage instead of HTTP: a 400 from the HTTP layer, the server stays up.
    status, _ = _raw(cell.port, b"\x00\x01\x02 garbage\r\n\r\n")
    assert status == 400
    assert get_json(cell.port, "/v1/health")[0] == 200
    # Every refused request is one row of the log.
    with sqlite3.connect(cell.db) as conn:
        rows = dict(conn.execute("SELECT id, status FROM results WHERE status = 'refused'"))
    assert all(rows.get(i) == "refused" for i in ids), ids


def test_stats_and_the_stats_command(cell, images):
    post_image(cell.port, encode(images[0], ".png"), station="b")
    status, s = get_json(cell.port, "/v1/stats")
    assert status == 200
    with sqlite3.connect(cell.db) as conn:
        counts = dict(conn.execute("SELECT status, count(*) FROM results GROUP BY status"))
    assert s["requests"] == sum(counts.values())
    assert (s["ok"], s["alarm"], s["refused"]) == tuple(counts.get(k, 0) for k in STATUS)
    assert s["ok_rate"] == pytest.approx(s["ok"] / (s["ok"] + s["alarm"]))
    lat = s["latency_ms"]
    assert lat["n"] == s["ok"] + s["alarm"] and lat["p50"] <= lat["p90"] <= lat["p99"]
    if s["alarm"]:
        assert s["alarms_by_reason"].get("few_rois", 0) >= 1
    assert s["last_id"] is not None and s["capacity"] == 18
    out = subprocess.run(
        [sys.executable, "-m", "fgam.cli", "stats", "--db", str(cell.db), "--json"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert out.returncode == 0, out.stderr
    printed = json.loads(out.stdout)
    assert printed["requests"] >= s["requests"] and printed["ok"] >= s["ok"]
    out = subprocess.run(
        [sys.executable, "-m", "fgam.cli", "stats", "--db", str(cell.db), "--since", "1h"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert out.returncode == 0 and "ok rate" in out.stdout and "latency" in out.stdout


def _auth_refusals(server):
    with sqlite3.connect(server.db) as conn:
        return conn.execute("SELECT count(*) FROM results WHERE reason = 'auth'").fetchone()[0]


def test_token_is_required_but_for_health(guarded, images):
    png = encode(images[0], ".png")
    before = _auth_refusals(guarded)
    status, headers, body = post_image(guarded.port, png)
    assert status == 401 and headers["www-authenticate"] == "Bearer" and body["code"] == "auth"
    status, _, body = post_image(guarded.port, png, token="wrong-" + TOKEN)
    assert status == 401 and body["detail"] == "wrong token"
    status, _, body = post_image(guarded.port, png, token=TOKEN)
    assert status == 200 and body["ok"]
    for path in ("/v1/stats", "/v1/results", f"/v1/results/{body['id']}", "/openapi.json"):
        assert get_json(guarded.port, path)[0] == 401, path
        assert get_json(guarded.port, path, token=TOKEN)[0] == 200, path
    assert get_json(guarded.port, "/v1/health")[0] == 200
    # The TCP protocol: AUTH first, or the connection is refused and closed.
    cv2.imwrite(str(guarded.workdir / "images" / "s.png"), images[0])
    for first in ("LOCALIZE - s.png", "AUTH nope"):
        client = LineClient(guarded.tcp_port)
        assert client.send(first).startswith("NG auth:")
        assert client.file.readline() == b""  # closed
        client.close()
    client = LineClient(guarded.tcp_port)
    assert client.send(f"AUTH {TOKEN}") == "OK\r\n"
    reply = client.send("LOCALIZE - s.png").split()
    client.close()
    assert reply[0] == "OK" and reply[-1].startswith("id=")
    np.testing.assert_allclose(
        [float(v) for v in reply[1:-1]], np.ravel(body["points_px"]), atol=6e-4
    )
    # the camera's requests refused are rows; the reads refused are not
    assert _auth_refusals(guarded) - before == 2 + 2


def test_a_log_moved_while_serving_gets_503s_not_another_logs_rows(tmp_path, images):
    server = Server(tmp_path).start()
    try:
        first = post_image(server.port, encode(images[0], ".png"))[2]["id"]
        (tmp_path / "archive").mkdir()
        for p in tmp_path.glob("results.sqlite*"):
            p.rename(tmp_path / "archive" / p.name)
        for path in (f"/v1/results/{first}", "/v1/results", "/v1/stats"):
            status, body = get_json(server.port, path)
            assert status == 503 and body["code"] == "log", (path, body)
            assert "was moved, deleted or replaced while the server runs" in body["detail"]
        status, _, reply = post_image(server.port, encode(images[0], ".png"))
        assert status == 200 and reply["id"] == first + 1  # still logged, to the moved file
        assert server.alive()
    finally:
        server.stop()
    with sqlite3.connect(tmp_path / "archive" / "results.sqlite") as conn:
        assert [r[0] for r in conn.execute("SELECT id FROM results")] == [first, first + 1]


def test_a_point_past_the_horizon_is_an_alarm_the_results_endpoints_can_give(tmp_path, images):
    h = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [-1 / 500, 0.0, 1.0]])  # w = 0 at x = 500
    pixels = np.array([[0, 0], [300, 0], [300, 1024], [0, 1024], [150, 512.0]])
    w = pixels @ h[2, :2] + h[2, 2]
    robot = (pixels @ h[:2, :2].T + h[:2, 2]) / w[:, None]
    fit_calibration(pixels, robot).save(tmp_path / "steep.json")
    server = Server(tmp_path, "--calibration", f"s={tmp_path / 'steep.json'}").start()
    try:
        status, _, body = post_image(server.port, encode(images[0], ".png"), station="s")
        assert status == 200 and not body["ok"] and body["points_mm"] == [[None, None]] * 2
        status, row = get_json(server.port, f"/v1/results/{body['id']}")
        assert status == 200 and row["points_mm"] == [[None, None]] * 2, row
        status, rows = get_json(server.port, "/v1/results?limit=1&status=answered")
        assert status == 200 and rows[0]["reason"].startswith("calibration")
    finally:
        server.stop()


def test_overload_gets_503_at_once(guarded, images):
    png = encode(images[0], ".png")
    head = (
        f"POST /v1/localize HTTP/1.1\r\nHost: x\r\nAuthorization: Bearer {TOKEN}\r\n"
        f"Content-Length: {len(png)}\r\n\r\n"
    ).encode()
    with socket.create_connection(("127.0.0.1", guarded.port), timeout=30) as slow:
        slow.sendall(head + png[:1000])  # admitted: holds the only slot while its body comes
        time.sleep(0.5)
        t0 = time.monotonic()
        status, headers, body = post_image(guarded.port, png, token=TOKEN)
        assert status == 503 and headers["retry-after"] == "1" and body["code"] == "overload"
        assert time.monotonic() - t0 < 5
        slow.sendall(png[1000:])
        reply = b""
        while b"}" not in reply:
            chunk = slow.recv(65536)
            if not chunk:
                break
            reply += chunk
    assert reply.startswith(b"HTTP/1.1 200")
    assert post_image(guarded.port, png, token=TOKEN)[0] == 200
    status, row = get_json(guarded.port, f"/v1/results/{body['id']}", token=TOKEN)
    assert row["status"] == "refused" and row["http_status"] == 503


def test_refuses_to_listen_off_loopback_without_a_token(tmp_path):
    # 192.0.2.1 (TEST-NET-1) is never bound: the refusal comes before any socket.
    out = subprocess.run(
        [sys.executable, "-m", "fgam.cli", "serve", "--host", "192.0.2.1", "--db", "x.sqlite"],
        capture_output=True,
        text=True,
        timeout=60,
        cwd=tmp_path,
    )
    err = out.stderr.strip().splitlines()
    assert out.returncode == 2 and len(err) == 1 and "without a token" in err[0]
    assert not (tmp_path / "x.sqlite").exists()


def test_a_chunked_body_without_a_length_is_answered_like_one_with_it(cell, images):
    data = encode(images[0], ".bmp")
    status, _, sized = post_image(cell.port, data, station="a")
    assert status == 200
    conn = http.client.HTTPConnection("127.0.0.1", cell.port, timeout=60)
    try:
        pieces = (data[i : i + 100_000] for i in range(0, len(data), 100_000))
        conn.request("POST", "/v1/localize?station=a", body=pieces)
        resp = conn.getresponse()
        chunked = json.loads(resp.read())
    finally:
        conn.close()
    assert resp.status == 200 and chunked["id"] != sized["id"]
    assert chunked["image"] == sized["image"] and chunked["points_mm"] == sized["points_mm"]
