"""Load on ``fgam serve`` over loopback: what the server adds over ``Localizer.localize`` on
the same images, one request at a time, and concurrent clients over HTTP and TCP.

Usage::

    python benchmarks/load_serve.py [--seconds 30] [--clients 8] [--rounds 60] [--model DIR]
                                    [--threads N] [--screenshot docs/operators-page.png] [--json]

1. One request at a time, ``--rounds`` rounds; each round sends every image format (BMP,
   PNG, JPEG) over HTTP (the body) and over TCP (a file in the server's image folder), in
   turn, so that a machine whose load drifts weighs on each the same, and in an order of
   its own (seeded), so that no row always comes first or after the same. Just before each
   request the same body is decoded with the server's decoder
   (:func:`fgam.serve.decode.decode_image`) and localized with ``Localizer.localize`` here,
   with the server's onnxruntime threads. What the server adds is the median over requests
   of ``round trip - (decode + localize)``, the target being at most 2 ms. The same
   difference with the server's own decode and localize timings of that very request
   (``timings_ms.image_decode`` and ``timings_ms.localize.total``) is printed beside it:
   it does not depend on two runs of the localizer taking the same time. Each round also
   posts every body to a bare socket server in a process of its own
   (:func:`bare_http_server`: it reads the body and sends a fixed reply, nothing else), the
   floor that moving the body over loopback sets on this machine, and to a bare ASGI app
   under uvicorn (:func:`bare_asgi_server`: the body into one buffer, one hop to a worker
   thread and back, the same reply), the floor of the stack the server is built on; HTTP's
   added time beyond each floor is printed too. Then where the added time goes, step by
   step, from the server's timings.
2. ``--clients`` clients at once for ``--seconds`` in all, half over HTTP and half over
   TCP, cycling the formats: throughput, p50 and p99 latency, errors; then the server's
   resident memory, now and at its peak.

The server runs in a subprocess on free loopback ports (``tests/_serve.py``) with a fresh
database, a station calibration (so the points are converted to mm) and kept alarm images;
the clients run in this process. The HTTP client is a plain HTTP/1.1 keep-alive client on a
socket, as a camera's software would be, so that the round trip holds no client-side header
parsing. One image in four gives an alarm (a tip painted over). The load average is printed
at the start and the end: on a machine shared with other work, compare figures within one
run only.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import os
import random
import socket
import statistics
import sys
import tempfile
import threading
import time
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))  # the servers and browser of the test suite

from _serve import Server, headless_chromium  # noqa: E402
from bench_matcher import cpu_model  # noqa: E402

from fgam.calibration import fit_calibration  # noqa: E402
from fgam.localizer import Localizer  # noqa: E402
from fgam.serve.decode import decode_image  # noqa: E402
from fgam.serve.service import ServeConfig, localizer_threads  # noqa: E402
from fgam.synth import render_scene, scene_rng  # noqa: E402

FORMATS = (".bmp", ".png", ".jpg")
FORMAT_NAMES = {".bmp": "BMP", ".png": "PNG", ".jpg": "JPEG"}
PROTOCOLS = ("http", "tcp")
TARGET_MS = 2.0
# The floors each body is also posted to, and what the report calls them.
FLOORS = {
    "bare": "the same bodies posted to a bare socket server in Python (it reads the headers and"
    " the body\n  into one buffer and sends a fixed reply of the server's size, nothing else)",
    "asgi": "and to a bare ASGI app under uvicorn, configured as fgam serve configures it (the"
    " body into\n  one buffer, one hop to a worker thread that does nothing and back, the same"
    " reply)",
}
# The server's steps besides decoding and localizing (timings_ms keys).
STEPS = ("body", "queue", "calibration", "hash_wait", "keep", "log")


def content_length(header: bytes) -> int:
    """The Content-Length of an HTTP message's header block (0 without one)."""
    for line in header.split(b"\r\n")[1:]:
        name, _, value = line.partition(b":")
        if name.strip().lower() == b"content-length":
            return int(value)
    return 0


class HttpClient:
    """HTTP/1.1 on one keep-alive connection: POST a body, GET a path."""

    def __init__(self, port: int):
        self.sock = socket.create_connection(("127.0.0.1", port), timeout=30)
        self.sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self.buf = b""

    def _exchange(self, head: bytes, body: bytes = b"") -> tuple[int, bytes]:
        self.sock.sendall(head)
        if body:
            self.sock.sendall(body)
        while b"\r\n\r\n" not in self.buf:
            self._recv()
        header, self.buf = self.buf.split(b"\r\n\r\n", 1)
        status = int(header.split(maxsplit=2)[1])
        length = content_length(header)
        while len(self.buf) < length:
            self._recv()
        out, self.buf = self.buf[:length], self.buf[length:]
        return status, out

    def _recv(self) -> None:
        chunk = self.sock.recv(1 << 16)
        if not chunk:
            raise ConnectionError("the server closed the connection")
        self.buf += chunk

    def post(self, body: bytes) -> tuple[int, bytes]:
        head = (
            "POST /v1/localize HTTP/1.1\r\nHost: 127.0.0.1\r\n"
            f"Content-Type: application/octet-stream\r\nContent-Length: {len(body)}\r\n\r\n"
        )
        return self._exchange(head.encode("ascii"), body)

    def get(self, path: str) -> tuple[int, bytes]:
        return self._exchange(f"GET {path} HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n".encode("ascii"))

    def close(self) -> None:
        self.sock.close()


class TcpClient:
    """The line protocol: ``LOCALIZE - <file>`` -> the reply line."""

    def __init__(self, port: int):
        self.sock = socket.create_connection(("127.0.0.1", port), timeout=30)
        self.sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self.file = self.sock.makefile("rwb")

    def send(self, name: str) -> bytes:
        self.file.write(f"LOCALIZE - {name}\n".encode("ascii"))
        self.file.flush()
        return self.file.readline()

    def close(self) -> None:
        self.file.close()
        self.sock.close()


def _answered(reply: bytes) -> int | None:
    """The record id of a TCP reply that answers (OK, or an alarm), else None."""
    if reply.startswith((b"OK ", b"NG alarm:")) and b" id=" in reply:
        return int(reply.rsplit(b" id=", 1)[1])
    return None


def bare_http_server(listener: socket.socket, replies) -> None:
    """Answer every POST on `listener` (one client at a time) with the bytes first received
    on the pipe `replies`, doing nothing else: the headers read, the Content-Length body
    copied into one buffer of that size as the server reads it, then the fixed reply. Its
    round trip with a body is what moving that body over loopback and back costs on this
    machine, for any server in Python."""
    reply = replies.recv()
    response = (
        b"HTTP/1.1 200 OK\r\nContent-Type: application/json\r\n"
        b"Content-Length: %d\r\n\r\n" % len(reply)
    ) + reply
    while True:
        conn, _ = listener.accept()
        conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        with conn:
            _answer_bare(conn, response)


def _answer_bare(conn: socket.socket, response: bytes) -> None:
    # Requests on one connection until the client closes it.
    pending = b""
    while True:
        while b"\r\n\r\n" not in pending:
            chunk = conn.recv(1 << 16)
            if not chunk:
                return
            pending += chunk
        header, pending = pending.split(b"\r\n\r\n", 1)
        length = content_length(header)
        view = memoryview(bytearray(length))
        got = min(len(pending), length)
        view[:got], pending = pending[:got], pending[got:]
        while got < length:
            n = conn.recv_into(view[got:])
            if not n:
                return
            got += n
        conn.sendall(response)


def bare_asgi_server(listener: socket.socket, replies) -> None:
    """Serve on `listener` with uvicorn, configured as ``fgam serve`` configures it, an ASGI
    app that does the least a localize request needs, with the bytes first received on the
    pipe `replies` as its reply: the Content-Length body copied into one buffer as it
    arrives, one hop to a worker thread that does nothing and back, the fixed reply. Its
    round trip beyond the bare socket server's is what uvicorn and the two hops cost."""
    import asyncio
    from concurrent.futures import ThreadPoolExecutor

    import uvicorn

    reply = replies.recv()
    head = {
        "type": "http.response.start",
        "status": 200,
        "headers": [
            (b"content-type", b"application/json"),
            (b"content-length", str(len(reply)).encode()),
        ],
    }
    pool = ThreadPoolExecutor(2)

    async def app(scope, receive, send) -> None:
        length = int(dict(scope["headers"]).get(b"content-length", b"0"))
        view, got = memoryview(bytearray(length)), 0
        while True:
            message = await receive()
            chunk = message.get("body", b"")
            view[got : got + len(chunk)] = chunk
            got += len(chunk)
            if not message.get("more_body", False):
                break
        await asyncio.get_running_loop().run_in_executor(pool, len, view)
        await send(head)
        await send({"type": "http.response.body", "body": reply})

    config = uvicorn.Config(
        app,
        log_level="warning",
        access_log=False,
        timeout_keep_alive=30,
        limit_concurrency=1024,
        lifespan="off",
    )
    uvicorn.Server(config).run(sockets=[listener])


def start_bare_server(target=bare_http_server):
    """`target` (:func:`bare_http_server` or :func:`bare_asgi_server`) in a process of its
    own (as the server runs in one), on a free loopback port, forked before this process
    starts any thread; returns the process, the port and the pipe to send it its reply on."""
    listener = socket.socket()
    listener.bind(("127.0.0.1", 0))
    listener.listen()
    replies, child_end = multiprocessing.Pipe()
    proc = multiprocessing.get_context("fork").Process(
        target=target, args=(listener, child_end), daemon=True
    )
    proc.start()
    port = listener.getsockname()[1]
    listener.close()
    return proc, port, replies


def median(values: list[float]) -> float:
    return float(statistics.median(values)) if values else float("nan")


def pct(values: list[float], q: float) -> float:
    return float(np.percentile(np.asarray(values), q)) if values else float("nan")


def server_cpu_ms(pid: int) -> tuple[float, float]:
    """CPU time (ms) the server process has used so far: its main thread's (the event loop:
    HTTP parsing, the body's arrival, the replies) and all its threads' (Linux's
    per-thread schedstat; NaN where there is none)."""
    main = total = 0
    try:
        for tid in os.listdir(f"/proc/{pid}/task"):
            with open(f"/proc/{pid}/task/{tid}/schedstat") as f:
                ns = int(f.read().split()[0])
            total += ns
            main += ns if int(tid) == pid else 0
    except (OSError, ValueError):
        return float("nan"), float("nan")
    return main / 1e6, total / 1e6


def server_memory_mb(pid: int) -> dict[str, float]:
    """The server's resident memory now and at its peak (MB; Linux's VmRSS and VmHWM, NaN
    where there are none)."""
    out = {"rss": float("nan"), "peak": float("nan")}
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                key, _, value = line.partition(":")
                if key in ("VmRSS", "VmHWM"):
                    out["rss" if key == "VmRSS" else "peak"] = int(value.split()[0]) / 1024
    except (OSError, ValueError):
        pass
    return out


def sequential(loc, server, bodies, names, rounds, bare_port, asgi_port):
    """One request at a time, each just after its image decoded and localized here; and
    the same bodies posted to the bare servers on `bare_port` (:func:`bare_http_server`)
    and `asgi_port` (:func:`bare_asgi_server`)."""
    http, tcp = HttpClient(server.port), TcpClient(server.tcp_port)
    floors = {"bare": HttpClient(bare_port), "asgi": HttpClient(asgi_port)}
    floor: dict[str, dict[str, list[float]]] = {
        kind: {ext: [] for ext in FORMATS} for kind in floors
    }
    rows: dict[str, list[dict[str, float]]] = {f"{p} {e}": [] for p in PROTOCOLS for e in FORMATS}
    idle: dict[str, list[float]] = {"GET /v1/health": [], "TCP PING": []}
    # Every request of a round, each one just after this process decoded and localized:
    # the six rows and two requests that do nothing (after the same pause), the floor of a
    # round trip on this machine, and each body posted to the bare server. Each round in
    # its own order (seeded), so that no row always comes first, or after the same one.
    order = [("idle", key) for key in idle] + [(e, p) for e in FORMATS for p in PROTOCOLS]
    order += [(e, kind) for e in FORMATS for kind in floors]
    rng = random.Random(0)
    try:
        for r in range(rounds):
            rng.shuffle(order)
            for ext, proto in order:
                if ext == "idle":
                    loc.localize(decode_image(bodies[".bmp"][r % len(bodies[".bmp"])]).gray)
                    t0 = time.perf_counter()
                    if proto == "TCP PING":
                        tcp.file.write(b"PING\n")
                        tcp.file.flush()
                        tcp.file.readline()
                    else:
                        http.get("/v1/health")
                    idle[proto].append((time.perf_counter() - t0) * 1000.0)
                    continue
                k = r % len(bodies[ext])
                if proto in floors:
                    loc.localize(decode_image(bodies[ext][k]).gray)
                    t0 = time.perf_counter()
                    floors[proto].post(bodies[ext][k])
                    floor[proto][ext].append((time.perf_counter() - t0) * 1000.0)
                    continue
                # The server is idle from here to the request (the CPU it uses meanwhile
                # is then this request's).
                cpu0 = server_cpu_ms(server.proc.pid)
                t0 = time.perf_counter()
                gray = decode_image(bodies[ext][k]).gray
                t1 = time.perf_counter()
                loc.localize(gray)
                t2 = time.perf_counter()
                if proto == "http":
                    status, reply = http.post(bodies[ext][k])
                    t3 = time.perf_counter()
                    cpu1 = server_cpu_ms(server.proc.pid)
                    if status != 200:
                        raise SystemExit(f"HTTP {ext}: status {status}: {reply[:200]!r}")
                    answer = json.loads(reply)
                    timings, inside = answer["timings_ms"], answer["timings_ms"]["server"]
                else:
                    line = tcp.send(names[ext][k])
                    t3 = time.perf_counter()
                    cpu1 = server_cpu_ms(server.proc.pid)
                    record_id = _answered(line)
                    if record_id is None:
                        raise SystemExit(f"TCP {ext}: {line[:200]!r}")
                    # The row's timings, fetched after the timed request; they were
                    # written in the row before its commit, which they cannot hold.
                    row = json.loads(http.get(f"/v1/results/{record_id}")[1])
                    timings, inside = row["timings"], row["latency_ms"]
                ms = 1000.0
                rt = (t3 - t2) * ms
                own = timings["image_decode"] + timings["localize"]["total"]
                entry = {
                    "decode": (t1 - t0) * ms,
                    "localize": (t2 - t1) * ms,
                    "round_trip": rt,
                    "added": rt - (t2 - t0) * ms,
                    "server_decode": timings["image_decode"],
                    "server_localize": timings["localize"]["total"],
                    "added_own": rt - own,
                    **{s: timings.get(s, float("nan")) for s in STEPS},
                    "front_end": rt - inside,
                    "cpu_loop": cpu1[0] - cpu0[0],
                    "cpu_all": cpu1[1] - cpu0[1],
                }
                entry["rest"] = inside - own - sum(timings.get(s, 0.0) for s in STEPS)
                rows[f"{proto} {ext}"].append(entry)
    finally:
        http.close()
        tcp.close()
        for client in floors.values():
            client.close()
    out = {key: {k: median([e[k] for e in es]) for k in es[0]} for key, es in rows.items()}
    for ext in FORMATS:
        r = out[f"http {ext}"]
        for kind in floors:
            r[kind] = median(floor[kind][ext])
            r[f"beyond_{kind}"] = r["added"] - r[kind]
    return out, {key: median(v) for key, v in idle.items()}


def load(server, bodies, names, clients, seconds, proto):
    lat: list[float] = []
    errors: list[str] = []
    lock = threading.Lock()
    stop_at = time.monotonic() + seconds

    def run(c: int) -> None:
        try:
            client = HttpClient(server.port) if proto == "http" else TcpClient(server.tcp_port)
        except OSError as exc:
            with lock:
                errors.append(repr(exc))
            return
        i = c
        while time.monotonic() < stop_at:
            ext = FORMATS[i % len(FORMATS)]
            k = (i // len(FORMATS)) % len(bodies[ext])
            t0 = time.perf_counter()
            try:
                if proto == "http":
                    ok = client.post(bodies[ext][k])[0] == 200
                else:
                    ok = _answered(client.send(names[ext][k])) is not None
            except OSError as exc:
                with lock:
                    errors.append(repr(exc))
                break
            dt = (time.perf_counter() - t0) * 1e3
            with lock:
                if ok:
                    lat.append(dt)
                else:
                    errors.append("not answered")
            i += 1
        client.close()

    threads = [threading.Thread(target=run, args=(c,)) for c in range(clients)]
    t0 = time.monotonic()
    for t in threads:
        t.start()
    for t in threads:
        t.join(seconds + 60)
    wall = time.monotonic() - t0
    return {
        "requests": len(lat) + len(errors),
        "throughput_per_s": len(lat) / wall,
        "p50": pct(lat, 50),
        "p99": pct(lat, 99),
        "errors": len(errors),
    }


def screenshot(port: int, path: Path, last: bytes) -> None:
    """A PNG of the operators' page, after one more request (`last`) to show."""
    from selenium.webdriver.support.ui import WebDriverWait

    client = HttpClient(port)
    client.post(last)
    client.close()
    with headless_chromium(1100, 1000) as driver:
        driver.get(f"http://127.0.0.1:{port}/")
        WebDriverWait(driver, 30).until(
            lambda d: d.execute_script(
                "const i = document.getElementById('last-image');"
                "return i.complete && i.naturalWidth > 0 && i.style.display === 'block';"
            )
        )
        png = driver.get_screenshot_as_png()
    img = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)
    img = cv2.resize(img, None, fx=0.8, fy=0.8, interpolation=cv2.INTER_AREA)
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), img, [cv2.IMWRITE_PNG_COMPRESSION, 9])


def _images() -> list[np.ndarray]:
    scenes = [render_scene(scene_rng(4242, i)).image for i in range(3)]
    # One alarm among the images (a tip painted over), as a line has now and then.
    scene = render_scene(scene_rng(4242, 3))
    x, y = (int(round(v)) for v in scene.labels[1].point)
    alarm = scene.image.copy()
    alarm[max(y - 60, 0) : y + 60, max(x - 60, 0) : x + 60] = int(np.median(alarm))
    return [*scenes, alarm]


def _report(figures: dict) -> None:
    seq, n = figures["sequential"], figures["rounds"]
    la = figures["load_average"]
    print(
        f"CPU: {figures['cpu']}, {figures['cpus']} logical CPUs; load average (1 min) "
        f"{la['start']:.2f} at the start, {la['after_sequential']:.2f} after part 1, "
        f"{la['end']:.2f} at the end"
    )
    print(
        f"server and clients on loopback, on the same cores; onnxruntime threads "
        f"{figures['threads']} (server and here); images 1280x1024, one in four an alarm"
    )
    print(
        f"\n1. one request at a time: {n} per row, in turns (each round in its own order); each"
        " just after the same image decoded + localized here (medians, ms)"
    )
    print(
        "  request    decode  localize  round trip   added  <= 2 ms?"
        "  | the server's decode  localize  added"
    )
    for key, r in seq.items():
        verdict = "yes" if r["added"] <= TARGET_MS else "NO"
        print(
            f"  {key:9s} {r['decode']:7.2f}  {r['localize']:8.2f}  {r['round_trip']:10.2f}"
            f"  {r['added']:6.2f}  {verdict:>8s}  | {r['server_decode']:19.2f}"
            f"  {r['server_localize']:8.2f}  {r['added_own']:5.2f}"
        )
    print(
        "  added = round trip - (decode + localize here); the server's: round trip - its own"
        " decode + localize timings"
    )
    print(
        "  a request that does nothing, after the same pause: "
        + ", ".join(f"{k} {v:.2f} ms" for k, v in figures["idle_round_trip"].items())
        + " (round trip)"
    )
    http_rows = [(ext, seq[f"http {ext}"]) for ext in FORMATS]
    for kind, what in FLOORS.items():
        print(
            f"  {what}: "
            + ", ".join(f"{FORMAT_NAMES[ext]} {r[kind]:.2f}" for ext, r in http_rows)
            + " ms round trip;\n  HTTP added beyond it (added - that round trip): "
            + ", ".join(f"{FORMAT_NAMES[ext]} {r['beyond_' + kind]:.2f}" for ext, r in http_rows)
            + " ms"
        )
    print("\n   where the added time goes (medians, ms; they need not sum to the median added):")
    print(
        "   body = the body's arrival (HTTP) or the file read (TCP), queue = the wait for a"
        " worker,\n   hash = the wait for the SHA-256 (beside localizing where a core is free,"
        " else its time),\n   log = the row built and committed, rest = the rest inside the"
        " server, front end = round trip\n   minus the server's own time (HTTP parsing and"
        " routing, event-loop hops, the reply, the\n   client; for TCP the line read and the"
        " reply on the connection's own thread, and the\n   log's commit: the row holds the"
        " timings, so not its own commit)"
    )
    names = {"hash_wait": "hash", "front_end": "front end"}
    cols = (*STEPS, "rest", "front_end")
    print("  request   " + "".join(f"{names.get(c, c):>12s}" for c in cols))
    for key, r in seq.items():
        print(f"  {key:9s} " + "".join(f"{r[c]:12.2f}" for c in cols))
    print(
        "\n   the server's CPU time per request (medians, ms): all its threads; its event"
        " loop's thread\n   (HTTP parsing, the body's arrival, the reply; a TCP connection has"
        " a thread of its own);\n   and all less its own"
        " decode + localize timings\n   (wall times: where those ran slowed by other work, a"
        " lower bound on the rest)"
    )
    print("  request     all threads  event loop  all - decode - localize")
    for key, r in seq.items():
        beyond = r["cpu_all"] - r["server_decode"] - r["server_localize"]
        print(f"  {key:9s} {r['cpu_all']:12.2f} {r['cpu_loop']:11.2f} {beyond:10.2f}")
    print(
        f"\n2. {figures['clients']} clients at once, {figures['seconds'] / 2:.0f} s per"
        " protocol, BMP/PNG/JPEG:"
    )
    for proto, r in figures["load"].items():
        print(
            f"  {proto:4s} {r['requests']:5d} requests  {r['throughput_per_s']:6.1f}/s  "
            f"p50 {r['p50']:6.1f} ms  p99 {r['p99']:6.1f} ms  errors {r['errors']}"
        )
    mem = figures["server_memory_mb"]
    print(
        f"\nthe server's resident memory after part 2: {mem['rss']:.0f} MB, at its peak "
        f"{mem['peak']:.0f} MB"
    )


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=30.0, help="load phase, HTTP + TCP")
    ap.add_argument("--clients", type=int, default=8)
    ap.add_argument("--rounds", type=int, default=60, help="one-at-a-time requests per row")
    ap.add_argument("--model", help="model directory (default: the bundled model)")
    ap.add_argument(
        "--threads",
        type=int,
        help="onnxruntime threads, of the server and of the in-process run (default: the "
        "server's, the physical cores over its 2 workers)",
    )
    ap.add_argument("--screenshot", type=Path, help="PNG of the operators' page after the load")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    if args.threads is None:
        args.threads = localizer_threads(ServeConfig())
    load_start = os.getloadavg()[0]
    bare, bare_port, replies = start_bare_server()
    asgi, asgi_port, asgi_replies = start_bare_server(bare_asgi_server)
    try:
        return _run(args, load_start, (bare_port, asgi_port), (replies, asgi_replies))
    finally:
        bare.kill()
        asgi.kill()


def _run(
    args: argparse.Namespace, load_start: float, floor_ports: tuple[int, int], replies: tuple
) -> int:
    """Part 1 and 2 against a server of their own, and the report."""
    images = _images()
    bodies: dict[str, list[bytes]] = {}
    names: dict[str, list[str]] = {}
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        (work / "images").mkdir()
        for ext in FORMATS:
            bodies[ext], names[ext] = [], []
            for i, gray in enumerate(images):
                data = cv2.imencode(ext, gray)[1].tobytes()
                bodies[ext].append(data)
                names[ext].append(f"scene{i}{ext}")
                (work / "images" / names[ext][-1]).write_bytes(data)
        corners = np.array([[0, 0], [1280, 0], [1280, 1024], [0, 1024.0]])
        fit_calibration(corners, corners * 0.2 + [400.0, -100.0]).save(work / "cell.json")
        loc = Localizer.load(args.model, threads=args.threads)
        for g in images:
            loc.localize(g)  # warm up
        serve_args = ["--image-dir", str(work / "images"), "--keep", str(work / "kept")]
        serve_args += ["--calibration", f"cell={work / 'cell.json'}"]
        serve_args += ["--model", args.model] if args.model else []
        serve_args += ["--threads", str(args.threads)]
        server = Server(work, *serve_args).start()
        try:
            warm = HttpClient(server.port)
            for ext in FORMATS:  # warm up the server's session and decoders
                reply = warm.post(bodies[ext][0])[1]
            warm.close()
            for pipe in replies:  # the bare servers answer with a reply of the server's
                pipe.send(reply)
            seq, idle = sequential(loc, server, bodies, names, args.rounds, *floor_ports)
            load_mid = os.getloadavg()[0]
            half = args.seconds / 2
            loaded = {
                proto: load(server, bodies, names, args.clients, half, proto) for proto in PROTOCOLS
            }
            memory = server_memory_mb(server.proc.pid)
            if args.screenshot:
                screenshot(server.port, args.screenshot, bodies[".bmp"][0])
        finally:
            server.stop()
    figures = {
        "cpu": cpu_model(),
        "cpus": os.cpu_count(),
        "load_average": {
            "start": load_start,
            "after_sequential": load_mid,
            "end": os.getloadavg()[0],
        },
        "threads": args.threads,
        "server_memory_mb": memory,
        "rounds": args.rounds,
        "clients": args.clients,
        "seconds": args.seconds,
        "sequential": seq,
        "idle_round_trip": idle,
        "load": loaded,
    }
    if args.json:
        print(json.dumps(figures, indent=2))
    else:
        _report(figures)
    return 0


if __name__ == "__main__":
    sys.exit(main())
