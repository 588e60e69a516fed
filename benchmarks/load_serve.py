"""Load on ``fgam serve`` over loopback: concurrent clients over HTTP and TCP, and what the
server adds over ``Localizer.localize`` on the same images.

Usage::

    python benchmarks/load_serve.py [--seconds 30] [--clients 8] [--model DIR] [--threads N]
                                    [--screenshot docs/operators-page.png] [--json]

1. One request at a time (HTTP, then TCP; BMP, PNG, JPEG), each paired with the same body
   decoded (the server's own decoder) and localized with ``Localizer.localize`` in this
   process: the median of ``round trip - (decode + localize)`` is what the server adds
   (the target: at most 2 ms). The server's own timings give the part spent inside it.
2. ``--clients`` clients at once for ``--seconds`` in all, half of it over HTTP and half
   over TCP, cycling BMP, PNG and JPEG: throughput, p50 / p99 latency, errors.

The server runs in a subprocess on free loopback ports with a fresh database, a station
calibration (so the points are converted to mm) and kept alarm images; clients run in this
process. One of the four images gives an alarm (a tip painted over). On a machine shared
with other work the figures are noisy: compare them within one run.
"""

from __future__ import annotations

import argparse
import http.client
import json
import socket
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import cv2
import numpy as np

from fgam.calibration import fit_calibration
from fgam.localizer import Localizer
from fgam.serve.decode import decode_image
from fgam.serve.service import ServeConfig, localizer_threads
from fgam.synth import render_scene, scene_rng

FORMATS = (".bmp", ".png", ".jpg")
SEQUENTIAL_RUNS = 60
PARTS = ("body", "queue", "log", "return")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def pct(values: list[float], q: float) -> float:
    return float(np.percentile(np.asarray(values), q)) if values else float("nan")


class HttpClient:
    def __init__(self, port: int):
        self.conn = http.client.HTTPConnection("127.0.0.1", port, timeout=30)

    def send(self, data: bytes) -> tuple[bool, dict | None]:
        self.conn.request("POST", "/v1/localize", body=data)
        resp = self.conn.getresponse()
        body = resp.read()
        return resp.status == 200, json.loads(body) if resp.status == 200 else None

    def close(self) -> None:
        self.conn.close()


class TcpClient:
    def __init__(self, port: int):
        self.sock = socket.create_connection(("127.0.0.1", port), timeout=30)
        self.file = self.sock.makefile("rwb")

    def send(self, name: str) -> tuple[bool, None]:
        self.file.write(f"LOCALIZE - {name}\n".encode())
        self.file.flush()
        reply = self.file.readline()
        return reply.startswith((b"OK ", b"NG alarm:")), None  # an alarm is an answer

    def close(self) -> None:
        self.file.close()
        self.sock.close()


def start_server(
    work: Path, model: str | None, threads: int | None
) -> tuple[subprocess.Popen, int, int]:
    port, tcp_port = free_port(), free_port()
    cmd = [sys.executable, "-m", "fgam.cli", "serve", "--port", str(port)]
    cmd += ["--tcp-port", str(tcp_port), "--db", str(work / "results.sqlite")]
    cmd += ["--image-dir", str(work / "images"), "--keep", str(work / "kept")]
    cmd += ["--calibration", f"cell={work / 'cell.json'}"]
    if model:
        cmd += ["--model", model]
    if threads:
        cmd += ["--threads", str(threads)]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=open(work / "serve.log", "wb"))
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        try:
            conn = http.client.HTTPConnection("127.0.0.1", port, timeout=2)
            conn.request("GET", "/v1/health")
            if conn.getresponse().status == 200:
                return proc, port, tcp_port
        except OSError:
            time.sleep(0.1)
    proc.kill()
    raise SystemExit(f"the server did not start: {(work / 'serve.log').read_text()}")


def sequential(loc, port, tcp_port, bodies, names):
    """One request at a time, each paired with the same image decoded and localized here.

    The pairs alternate, so both sides see the same load on a shared machine; the added
    latency is the median over pairs of ``round trip - (decode + localize)``.
    """
    out = {}
    for proto in ("http", "tcp"):
        client = HttpClient(port) if proto == "http" else TcpClient(tcp_port)
        for ext in FORMATS:
            rt, dec, lo, added, inside, parts = [], [], [], [], [], []
            for i in range(SEQUENTIAL_RUNS):
                k = i % len(bodies[ext])
                t0 = time.perf_counter()
                gray = decode_image(bodies[ext][k]).gray
                t1 = time.perf_counter()
                loc.localize(gray)
                t2 = time.perf_counter()
                ok, body = client.send(bodies[ext][k] if proto == "http" else names[ext][k])
                t3 = time.perf_counter()
                if not ok:
                    raise SystemExit(f"{proto} {ext}: request failed")
                rt.append((t3 - t2) * 1e3)
                dec.append((t1 - t0) * 1e3)
                lo.append((t2 - t1) * 1e3)
                added.append(((t3 - t2) - (t2 - t0)) * 1e3)
                if body is not None:
                    t = body["timings_ms"]
                    inside.append(t["server"] - t["image_decode"] - t["localize"]["total"])
                    named = [t[k] for k in ("body", "queue", "log")]
                    rest = inside[-1] - sum(named) - t["calibration"] - t["keep"] - t["hash_wait"]
                    parts.append([*named, rest])
            out[f"{proto} {ext}"] = {
                "decode_p50": statistics.median(dec),
                "localize_p50": statistics.median(lo),
                "round_trip_p50": statistics.median(rt),
                "added_p50": statistics.median(added),
                "inside_server_p50": statistics.median(inside) if inside else None,
                "inside_parts_p50": (
                    dict(zip(PARTS, np.median(parts, axis=0).tolist(), strict=True))
                    if parts
                    else None
                ),
            }
        client.close()
    return out


def load(port, tcp_port, bodies, names, clients, seconds, proto):
    lat: list[float] = []
    errors: list[str] = []
    lock = threading.Lock()
    stop_at = time.monotonic() + seconds

    def run(c: int) -> None:
        try:
            client = HttpClient(port) if proto == "http" else TcpClient(tcp_port)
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
                ok, _ = client.send(bodies[ext][k] if proto == "http" else names[ext][k])
            except (OSError, http.client.HTTPException) as exc:
                ok = False
                with lock:
                    errors.append(repr(exc))
                break
            dt = (time.perf_counter() - t0) * 1e3
            with lock:
                if ok:
                    lat.append(dt)
                else:
                    errors.append("not ok")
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
    HttpClient(port).send(last)
    from selenium import webdriver
    from selenium.webdriver.chrome.options import Options
    from selenium.webdriver.chrome.service import Service
    from selenium.webdriver.support.ui import WebDriverWait

    options = Options()
    options.binary_location = "/usr/bin/chromium"
    with tempfile.TemporaryDirectory() as profile:
        for flag in (
            "--headless",
            "--no-sandbox",
            "--disable-gpu",
            "--disable-quic",
            "--no-first-run",
            "--disable-background-networking",
            "--disable-component-update",
            "--disable-sync",
            "--window-size=1100,1000",
            "--hide-scrollbars",
            f"--user-data-dir={profile}",
        ):
            options.add_argument(flag)
        driver = webdriver.Chrome(service=Service("/usr/bin/chromedriver"), options=options)
        try:
            driver.get(f"http://127.0.0.1:{port}/")
            WebDriverWait(driver, 30).until(
                lambda d: d.execute_script(
                    "const i = document.getElementById('last-image');"
                    "return i.complete && i.naturalWidth > 0 && i.style.display === 'block';"
                )
            )
            png = driver.get_screenshot_as_png()
        finally:
            driver.quit()
    img = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)
    img = cv2.resize(img, None, fx=0.8, fy=0.8, interpolation=cv2.INTER_AREA)
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), img, [cv2.IMWRITE_PNG_COMPRESSION, 9])


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=30.0, help="load phase, HTTP + TCP")
    ap.add_argument("--clients", type=int, default=8)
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

    scenes = [render_scene(scene_rng(4242, i)).image for i in range(3)]
    # One alarm among the images (a tip painted over), as a line has now and then.
    scene = render_scene(scene_rng(4242, 3))
    x, y = (int(round(v)) for v in scene.labels[1].point)
    alarm = scene.image.copy()
    alarm[max(y - 60, 0) : y + 60, max(x - 60, 0) : x + 60] = int(np.median(alarm))
    scenes.append(alarm)
    bodies: dict[str, list[bytes]] = {}
    names: dict[str, list[str]] = {}
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        (work / "images").mkdir()
        for ext in FORMATS:
            bodies[ext], names[ext] = [], []
            for i, gray in enumerate(scenes):
                data = cv2.imencode(ext, gray)[1].tobytes()
                bodies[ext].append(data)
                names[ext].append(f"scene{i}{ext}")
                (work / "images" / names[ext][-1]).write_bytes(data)
        corners = np.array([[0, 0], [1280, 0], [1280, 1024], [0, 1024.0]])
        fit_calibration(corners, corners * 0.2 + [400.0, -100.0]).save(work / "cell.json")
        loc = Localizer.load(args.model, threads=args.threads)
        for g in scenes:
            loc.localize(g)  # warm up
        proc, port, tcp_port = start_server(work, args.model, args.threads)
        try:
            HttpClient(port).send(bodies[".bmp"][0])  # warm up the server's session
            seq = sequential(loc, port, tcp_port, bodies, names)
            half = args.seconds / 2
            loaded = {
                proto: load(port, tcp_port, bodies, names, args.clients, half, proto)
                for proto in ("http", "tcp")
            }
            if args.screenshot:
                screenshot(port, args.screenshot, bodies[".bmp"][0])
        finally:
            proc.terminate()
            proc.wait(30)
    cpu = "unknown CPU"
    try:
        for line in open("/proc/cpuinfo", encoding="ascii", errors="replace"):
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    figures = {"cpu": cpu, "threads": args.threads, "sequential": seq, "load": loaded}
    if args.json:
        print(json.dumps(figures, indent=2))
        return 0
    print(
        f"CPU: {cpu}; server and clients on loopback, on the same cores; "
        f"onnxruntime threads {args.threads}"
    )
    print("\none request at a time, each paired with decode + Localizer.localize here (median ms)")
    print("  request    decode  localize  round trip  added  (inside the server)")
    for key, r in seq.items():
        inside = r["inside_server_p50"]
        print(
            f"  {key:9s} {r['decode_p50']:6.2f}  {r['localize_p50']:8.2f}  "
            f"{r['round_trip_p50']:10.2f}  {r['added_p50']:5.2f}"
            + (f"  ({inside:.2f})" if inside is not None else "")
        )
    print("  inside the server, HTTP (median ms): body = its arrival, queue = wait")
    print("  for a worker, log = the row committed, return = back to the event loop")
    for key, r in seq.items():
        if r["inside_parts_p50"]:
            print(
                f"  {key:9s} " + "  ".join(f"{k} {v:.2f}" for k, v in r["inside_parts_p50"].items())
            )
    print(f"\n{args.clients} clients at once, {args.seconds / 2:.0f} s per protocol, BMP/PNG/JPEG:")
    for proto, r in loaded.items():
        print(
            f"  {proto:4s} {r['requests']:5d} requests  {r['throughput_per_s']:6.1f}/s  "
            f"p50 {r['p50']:6.1f} ms  p99 {r['p99']:6.1f} ms  errors {r['errors']}"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
