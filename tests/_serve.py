"""Helpers of the server tests (and of ``benchmarks/load_serve.py``): a real ``fgam serve`` on
loopback ports, HTTP and TCP clients, and a headless Chromium for the operators' page."""

from __future__ import annotations

import http.client
import json
import os
import shutil
import signal
import socket
import struct
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import cv2
import numpy as np

START_TIMEOUT_S = 60.0


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Server:
    """``python -m fgam.cli serve ...`` in a subprocess, on free loopback ports."""

    def __init__(self, workdir: Path, *args: str):
        self.workdir = Path(workdir)
        self.port = free_port()
        self.tcp_port = free_port()
        self.db = self.workdir / "results.sqlite"
        self.args = [
            "--port",
            str(self.port),
            "--tcp-port",
            str(self.tcp_port),
            "--db",
            str(self.db),
            *args,
        ]
        self.proc: subprocess.Popen | None = None
        self.log = self.workdir / "serve.log"

    def start(self) -> Server:
        with open(self.log, "ab") as log:
            self.proc = subprocess.Popen(
                [sys.executable, "-m", "fgam.cli", "serve", *self.args],
                stdout=log,
                stderr=subprocess.STDOUT,
                cwd=self.workdir,
            )
        deadline = time.monotonic() + START_TIMEOUT_S
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(f"server exited: {self.log.read_text()}")
            try:
                status, _, _ = request(self.port, "GET", "/v1/health", timeout=2)
                if status == 200 and tcp_ready(self.tcp_port):
                    return self
            except OSError:
                pass
            time.sleep(0.1)
        self.stop()
        raise RuntimeError(f"server did not start: {self.log.read_text()}")

    def kill(self) -> None:
        assert self.proc is not None
        os.kill(self.proc.pid, signal.SIGKILL)
        self.proc.wait(10)

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(15)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(10)

    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None


def tcp_ready(port: int) -> bool:
    try:
        with socket.create_connection(("127.0.0.1", port), timeout=2) as s:
            s.sendall(b"PING\n")
            return s.recv(64).startswith((b"OK", b"NG"))
    except OSError:
        return False


def request(
    port: int,
    method: str,
    path: str,
    body: bytes | None = None,
    headers: dict | None = None,
    timeout: float = 60,
) -> tuple[int, dict, bytes]:
    """One HTTP request on a new connection: (status, headers, body)."""
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=timeout)
    try:
        conn.request(method, path, body=body, headers=headers or {})
        resp = conn.getresponse()
        return resp.status, {k.lower(): v for k, v in resp.getheaders()}, resp.read()
    finally:
        conn.close()


def post_image(port: int, data: bytes, station: str | None = None, token: str | None = None):
    """POST /v1/localize: (status, headers, parsed JSON)."""
    path = "/v1/localize" + (f"?station={station}" if station else "")
    headers = {"Content-Type": "application/octet-stream"}
    if token:
        headers["Authorization"] = f"Bearer {token}"
    status, hdrs, body = request(port, "POST", path, data, headers)
    return status, hdrs, json.loads(body)


def get_json(port: int, path: str, token: str | None = None):
    headers = {"Authorization": f"Bearer {token}"} if token else {}
    status, _, body = request(port, "GET", path, headers=headers)
    return status, json.loads(body)


class LineClient:
    """A TCP line-protocol client."""

    def __init__(self, port: int, timeout: float = 60):
        self.sock = socket.create_connection(("127.0.0.1", port), timeout=timeout)
        self.file = self.sock.makefile("rwb")

    def send(self, line: bytes | str) -> str:
        if isinstance(line, str):
            line = line.encode("ascii")
        self.file.write(line + b"\n")
        self.file.flush()
        return self.file.readline().decode("ascii")

    def close(self) -> None:
        self.file.close()
        self.sock.close()


def encode(gray: np.ndarray, ext: str) -> bytes:
    ok, buf = cv2.imencode(ext, gray)
    assert ok
    return buf.tobytes()


def scene_images(n: int = 3, seed: int = 4242) -> list[np.ndarray]:
    """Synthetic camera scenes no shipped model was trained on."""
    from fgam.synth import render_scene, scene_rng

    return [render_scene(scene_rng(seed, i)).image for i in range(n)]


def alarm_image() -> np.ndarray:
    """A scene with one of its two tips painted over: the detector finds one ROI at most."""
    from fgam.synth import render_scene, scene_rng

    scene = render_scene(scene_rng(4242, 0))
    img = scene.image.copy()
    x, y = (int(round(v)) for v in scene.labels[1].point)
    patch = img[max(y - 60, 0) : y + 60, max(x - 60, 0) : x + 60]
    patch[:] = int(np.median(img))
    return img


def tiff_claiming(data: bytes, width: int, height: int) -> bytes:
    """`data` (a TIFF) with its first directory's ImageWidth and ImageLength rewritten as
    LONG values."""
    out = bytearray(data)
    order = "<" if out[:2] == b"II" else ">"
    (ifd,) = struct.unpack_from(order + "I", out, 4)
    (count,) = struct.unpack_from(order + "H", out, ifd)
    for k in range(count):
        at = ifd + 2 + 12 * k
        (tag,) = struct.unpack_from(order + "H", out, at)
        if tag in (256, 257):
            struct.pack_into(order + "HHII", out, at, tag, 4, 1, width if tag == 256 else height)
    return bytes(out)


CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
CHROMEDRIVER = shutil.which("chromedriver") or "/usr/bin/chromedriver"
CHROMIUM_FLAGS = (
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--disable-dev-shm-usage",
    "--hide-scrollbars",
)


def have_chromium() -> bool:
    """Debian's chromium and chromium-driver are installed."""
    return Path(CHROMIUM).exists() and Path(CHROMEDRIVER).exists()


@contextmanager
def headless_chromium(width: int = 1200, height: int = 900) -> Iterator:
    """A headless Chromium driven by its chromedriver (selenium), with a fresh profile that
    is deleted after; the browser is quit on leaving the block."""
    from selenium import webdriver
    from selenium.webdriver.chrome.options import Options
    from selenium.webdriver.chrome.service import Service

    options = Options()
    options.binary_location = CHROMIUM
    with tempfile.TemporaryDirectory() as profile:
        for flag in (
            *CHROMIUM_FLAGS,
            f"--window-size={width},{height}",
            f"--user-data-dir={profile}",
        ):
            options.add_argument(flag)
        driver = webdriver.Chrome(service=Service(CHROMEDRIVER), options=options)
        try:
            driver.set_page_load_timeout(30)
            yield driver
        finally:
            driver.quit()
