"""SIGKILL while clients are sending: every answered request is in the log afterwards."""

import hashlib
import http.client
import json
import sqlite3
import threading
import time

import cv2
import pytest

pytest.importorskip("fastapi")
pytest.importorskip("uvicorn")

from _serve import LineClient, Server, encode, get_json, scene_images  # noqa: E402

N_HTTP_CLIENTS = 3
KILL_AFTER = 15  # answered requests before the kill
DEADLINE_S = 60.0


def _http_client(port, data, answered, stop):
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=30)
    try:
        while not stop.is_set():
            conn.request("POST", "/v1/localize", body=data)
            resp = conn.getresponse()
            body = json.loads(resp.read())
            if resp.status == 200:
                answered.append(("http", body["id"], body["image"]["sha256"]))
    except (OSError, http.client.HTTPException, ValueError):
        pass  # the server died under us
    finally:
        conn.close()


def _tcp_client(port, names, answered, stop):
    try:
        client = LineClient(port, timeout=30)
        for i in range(10**6):
            if stop.is_set():
                break
            name = names[i % len(names)]
            reply = client.send(f"LOCALIZE - {name}")
            if not reply:
                break
            if reply.startswith("OK"):
                answered.append(("tcp", int(reply.rsplit("id=", 1)[1]), name))
    except OSError:
        pass


def test_sigkill_loses_no_answered_request(tmp_path):
    images = scene_images(3)
    (tmp_path / "images").mkdir()
    for i, gray in enumerate(images):
        cv2.imwrite(str(tmp_path / "images" / f"{i}.png"), gray)
    server = Server(tmp_path, "--image-dir", str(tmp_path / "images")).start()
    answered: list = []
    stop = threading.Event()
    threads = [
        threading.Thread(
            target=_http_client, args=(server.port, encode(images[i], ".bmp"), answered, stop)
        )
        for i in range(N_HTTP_CLIENTS)
    ]
    names = [f"{i}.png" for i in range(len(images))]
    threads.append(
        threading.Thread(target=_tcp_client, args=(server.tcp_port, names, answered, stop))
    )
    try:
        for t in threads:
            t.start()
        deadline = time.monotonic() + DEADLINE_S
        while len(answered) < KILL_AFTER and time.monotonic() < deadline:
            time.sleep(0.01)
        server.kill()  # SIGKILL, mid-stream: clients are still sending
    finally:
        stop.set()
        for t in threads:
            t.join(30)
        server.stop()
    assert len(answered) >= KILL_AFTER
    assert all(not t.is_alive() for t in threads)

    restarted = Server(tmp_path, "--image-dir", str(tmp_path / "images")).start()
    try:
        # Every answer, by the id its reply carried, is its row: the image it named or sent.
        digests = {
            n: hashlib.sha256((tmp_path / "images" / n).read_bytes()).hexdigest() for n in names
        }
        for kind, key, what in answered:
            status, row = get_json(restarted.port, f"/v1/results/{key}")
            sha = what if kind == "http" else digests[what]
            assert status == 200 and row["sha256"] == sha and row["status"] == "ok"
            assert row["protocol"] == kind
        # The log goes on after the restart, with new ids.
        status, rows = get_json(restarted.port, "/v1/results?limit=1")
        last_before = rows[0]["id"]
        reply = LineClient(restarted.tcp_port).send("LOCALIZE - 0.png")
        assert reply.startswith("OK")
        assert get_json(restarted.port, "/v1/results?limit=1")[1][0]["id"] > last_before
    finally:
        restarted.stop()
    with sqlite3.connect(tmp_path / "results.sqlite") as conn:
        assert conn.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
        tcp_ok = conn.execute(
            "SELECT sha256 FROM results WHERE protocol = 'tcp' AND status = 'ok'"
        ).fetchall()
    # The TCP answers are rows of their own (plus the one after the restart).
    n_tcp = sum(kind == "tcp" for kind, _, _ in answered)
    assert len(tcp_ok) >= n_tcp + 1
