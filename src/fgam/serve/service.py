"""The cell service: what the HTTP and TCP front ends share.

One :class:`CellService` holds the loaded :class:`~fgam.localizer.Localizer`, the stations'
calibrations, the results log, the kept-image store and a bounded pool of worker threads.
A request is admitted only while fewer than ``workers + queue`` are in flight; beyond that
it is refused at once (:class:`Refused` with status 503), never queued without bound.
Every request, answered or refused, becomes one row of the log, committed before the reply.
"""

from __future__ import annotations

import hashlib
import math
import os
import re
import sqlite3
import threading
import time
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from fgam.attention import ROI, physical_cores
from fgam.calibration import Calibration, CalibrationError
from fgam.draw import draw_result
from fgam.errors import FgamError, InvalidImage
from fgam.localizer import Localizer, Point, Rejection, Result
from fgam.serve.affinity import CoreSteering
from fgam.serve.decode import MAX_PIXELS, UnsupportedFormat, decode_image
from fgam.serve.log import Record, ResultsLog, Retention
from fgam.serve.stats import StatsCache, compute_stats
from fgam.serve.store import ImageStore

__all__ = [
    "ServeConfig",
    "CellService",
    "Refused",
    "Answer",
    "result_from_dict",
    "localizer_threads",
]

_STATION = re.compile(r"^[A-Za-z0-9_.-]{1,64}$")


@dataclass
class ServeConfig:
    """What ``fgam serve`` is told (see its ``--help``).

    Attributes
    ----------
    model : path or None
        Model directory (None: the bundled model).
    calibrations : dict
        Station name -> calibration file.
    db : path
        The results log (SQLite).
    keep : path or None
        Folder for kept images (None: keep none).
    keep_all : bool
        Keep every image, not only those of alarmed requests.
    keep_max_bytes : int
        Cap on the kept images' disk use.
    image_dir : path or None
        The one folder the TCP protocol reads image files from.
    token : str or None
        The bearer token every request but ``/v1/health`` must carry (None: no auth).
    max_body_bytes : int
        Largest request body (and TCP image file) accepted.
    max_pixels : int
        Largest image accepted, in pixels.
    workers : int
        Threads that localize (they share one Localizer).
    queue : int
        Requests admitted beyond the busy workers; more get 503 at once.
    threads : int or None
        onnxruntime threads of the shared Localizer (None: the physical cores shared out
        among the workers, see :func:`localizer_threads`).
    durable : bool
        ``synchronous=FULL`` in the log.
    retain_rows, retain_days : int, float or None
        Keep at most the newest `retain_rows` rows of the log, and only those of the last
        `retain_days` days (None: no limit; see :class:`~fgam.serve.log.Retention`).
    """

    model: str | os.PathLike | None = None
    calibrations: dict[str, str | os.PathLike] = field(default_factory=dict)
    db: str | os.PathLike = "results.sqlite"
    keep: str | os.PathLike | None = None
    keep_all: bool = False
    keep_max_bytes: int = 2 * 1024**3
    image_dir: str | os.PathLike | None = None
    token: str | None = None
    max_body_bytes: int = 32 * 1024 * 1024
    max_pixels: int = MAX_PIXELS
    workers: int = 2
    queue: int = 16
    threads: int | None = None
    durable: bool = False
    retain_rows: int | None = None
    retain_days: float | None = None


class Refused(FgamError):
    """A request the service does not answer with a result.

    Attributes
    ----------
    status : int
        The HTTP status (4xx, or 503 when overloaded).
    code : str
        Short machine-readable reason (``auth``, ``image``, ``station``, ``too_large``,
        ``overload``, ``path``, ``request``, ...).
    message : str
        One line for a person.
    record_id : int or None
        The log row of the refusal, once written.
    """

    def __init__(self, status: int, code: str, message: str, record_id: int | None = None):
        super().__init__(message)
        self.status, self.code, self.message, self.record_id = status, code, message, record_id

    def __reduce__(self) -> tuple[type, tuple[int, str, str, int | None]]:
        return (type(self), (self.status, self.code, self.message, self.record_id))


@dataclass(frozen=True)
class Answer:
    """An answered request: its log row id, the JSON reply and the pixel/mm points."""

    id: int
    payload: dict[str, Any]
    ok: bool
    alarm: str | None
    points: list[list[float]]
    unit: str


def _sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def localizer_threads(config: ServeConfig) -> int:
    """onnxruntime threads per request: ``config.threads``, else the physical cores over the
    workers (at least 1), so that busy workers do not oversubscribe the cores (onnxruntime's
    idle threads spin, and would hold the cores the event loop needs to reply)."""
    return config.threads or max(1, physical_cores() // max(1, config.workers))


#: The alarm of a result whose points the station's calibration cannot map.
BEYOND_CALIBRATION = (
    "a point lies on or beyond the horizon of the station's calibration: no robot "
    "coordinates (check the calibration against this camera's view)"
)


def alarm_reasons(result: Result, beyond_calibration: bool = False) -> list[str]:
    """Short codes of why a result is an alarm: the safeguards' reasons, ``few_rois``, and
    ``calibration`` for points the station's calibration cannot map."""
    codes: list[str] = ["calibration"] if beyond_calibration else []
    if len(result.rois) < result.k:
        codes.append("few_rois")
    for rej in result.rejected:
        for r in rej.reasons:
            if r not in codes:
                codes.append(r)
    return codes or ["other"]


def _build(cls: type, d: dict[str, Any]) -> Any:
    names = {f.name for f in fields(cls)}
    return cls(**{k: v for k, v in d.items() if k in names})


def result_from_dict(d: dict[str, Any]) -> Result:
    """Rebuild a :class:`~fgam.localizer.Result` from its ``to_dict()`` (e.g. for drawing)."""

    def tup(v: Any) -> tuple:
        return tuple(v) if isinstance(v, list) else v

    points = tuple(_build(Point, {**p, "box": tup(p["box"])}) for p in d["points"])
    rejected = tuple(
        _build(
            Rejection,
            {
                **r,
                "box": tup(r["box"]),
                "reasons": tup(r["reasons"]),
                "x": float("nan") if r.get("x") is None else r["x"],
                "y": float("nan") if r.get("y") is None else r["y"],
                "score": float("-inf") if r.get("score") is None else r["score"],
            },
        )
        for r in d["rejected"]
    )
    rois = tuple(ROI(tup(r["box"]), r["confidence"]) for r in d["rois"])
    return _build(
        Result,
        {
            **d,
            "points": points,
            "rejected": rejected,
            "rois": rois,
            "image_size": tup(d["image_size"]),
        },
    )


def _check_camera_size(
    shape: tuple[int, ...], calibration: Calibration | None, station: str | None
) -> None:
    """An image of another size than the station's lens model was calibrated on would be
    undistorted with the wrong camera matrix: refused (InvalidImage)."""
    camera = None if calibration is None else calibration.camera
    if camera is not None and tuple(shape[:2]) != tuple(camera.image_size):
        (h, w), (ch, cw) = shape[:2], camera.image_size
        raise InvalidImage(
            f"the image is {h}x{w} px, the lens model of station {station!r} was calibrated "
            f"on {ch}x{cw} images: its millimetres would be wrong"
        )


class CellService:
    """The shared state of a server: model, calibrations, log, kept images, workers.

    Parameters
    ----------
    config : ServeConfig

    Raises
    ------
    FgamError
        A model, calibration, database or folder that cannot be used (one line).
    """

    def __init__(self, config: ServeConfig):
        self.config = config
        for name in config.calibrations:
            if not _STATION.match(name):
                raise FgamError(f"station name {name!r}: use 1-64 letters, digits, '_', '.' or '-'")
        self.calibrations: dict[str, Calibration] = {}
        for name, path in config.calibrations.items():
            try:
                self.calibrations[name] = Calibration.load(path)
            except CalibrationError as exc:
                raise CalibrationError(f"--calibration {name}: {exc}") from None
        self.localizer = Localizer.load(config.model, threads=localizer_threads(config))
        self.image_dir = None
        if config.image_dir is not None:
            self.image_dir = Path(os.path.realpath(config.image_dir))
            if not self.image_dir.is_dir():
                what = "is not a folder" if self.image_dir.exists() else "does not exist"
                raise FgamError(f"--image-dir {str(config.image_dir)!r} {what}")
        self.store = None
        if config.keep is not None:
            try:
                self.store = ImageStore(config.keep, config.keep_max_bytes)
            except OSError as exc:
                raise FgamError(f"--keep {str(config.keep)!r}: {exc.strerror or exc}") from None
        if Path(config.db).is_dir():
            raise FgamError(f"--db {str(config.db)!r} is a folder, not a database file")
        self.log = ResultsLog(
            config.db,
            durable=config.durable,
            retention=Retention(config.retain_rows, config.retain_days),
        )
        self.stats_cache = StatsCache(self.log)
        self.capacity = config.workers + config.queue
        self.pool = ThreadPoolExecutor(config.workers, thread_name_prefix="fgam-localize")
        # The HTTP front end localizes on the pool's threads, the TCP one on its
        # connections' threads: both take one of these slots first.
        self._slots = threading.BoundedSemaphore(config.workers)
        # The SHA-256 of a body runs beside its localizing while a core is left over by
        # the workers localizing at that moment; else in turn (see :meth:`localize`).
        self._cores = physical_cores()
        self._threads = localizer_threads(config)
        self._hasher = ThreadPoolExecutor(config.workers, thread_name_prefix="fgam-sha256")
        self._steering = CoreSteering()
        self._localizing = 0
        self.started = time.time()
        self._lock = threading.Lock()
        self._in_flight = 0
        self._last: tuple[int, np.ndarray, Result] | None = None
        self._last_overlay: tuple[int, bytes] | None = None

    # -- admission -------------------------------------------------------------------------

    def try_admit(self) -> bool:
        """Take a slot for one request; False when ``workers + queue`` are in flight."""
        with self._lock:
            if self._in_flight >= self.capacity:
                return False
            self._in_flight += 1
            return True

    def release(self) -> None:
        """Give back a slot taken by :meth:`try_admit`."""
        with self._lock:
            self._in_flight -= 1

    @contextmanager
    def worker_slot(self) -> Iterator[None]:
        """Hold one of the ``workers`` slots: at most that many requests localize at once,
        over HTTP and TCP together (the wait for one is the request's ``queue`` time)."""
        with self._slots:
            yield

    def localize_in_slot(self, *args: Any) -> Answer:
        """:meth:`localize` (same arguments) in a :meth:`worker_slot`."""
        with self.worker_slot():
            return self.localize(*args)

    @property
    def in_flight(self) -> int:
        """Requests admitted and not yet answered."""
        return self._in_flight

    # -- stations --------------------------------------------------------------------------

    def station(self, name: str | None) -> tuple[str | None, Calibration | None]:
        """The station a request names and its calibration.

        With calibrations configured, the name must be one of them (it may be left out when
        there is exactly one); without, any valid name is a label in the log.

        Raises
        ------
        Refused
            404 for an unknown station, 400 for a malformed or missing name.
        """
        if name is not None and not _STATION.match(name):
            raise Refused(400, "station", "station names are 1-64 letters, digits, '_', '.', '-'")
        if not self.calibrations:
            return name, None
        if name is None:
            if len(self.calibrations) == 1:
                only = next(iter(self.calibrations))
                return only, self.calibrations[only]
            raise Refused(
                400, "station", f"name the station: one of {', '.join(sorted(self.calibrations))}"
            )
        if name not in self.calibrations:
            raise Refused(
                404,
                "station",
                f"unknown station {name!r} (known: {', '.join(sorted(self.calibrations))})",
            )
        return name, self.calibrations[name]

    def image_path(self, name: str) -> Path:
        """The file a TCP request names, inside the image folder.

        Raises
        ------
        Refused
            No image folder configured, or a path that leaves it (``..``, an absolute path
            elsewhere, a symlink out), or no such file.
        """
        if self.image_dir is None:
            raise Refused(400, "path", "the server has no image folder (fgam serve --image-dir)")
        if "\x00" in name or not name:
            raise Refused(400, "path", "empty or malformed file name")
        real = Path(os.path.realpath(self.image_dir / name))
        if os.path.commonpath([real, self.image_dir]) != str(self.image_dir):
            raise Refused(403, "path", f"{name!r} leaves the image folder")
        if not real.is_file():
            raise Refused(404, "path", f"no image file {name!r} in the image folder")
        return real

    def read_image_file(self, path: Path) -> bytes:
        """The bytes of an image file from :meth:`image_path`, under the body limit."""
        try:
            fd = os.open(path, os.O_RDONLY | getattr(os, "O_NOFOLLOW", 0))
        except OSError as exc:
            raise Refused(404, "path", f"cannot open {path.name!r}: {exc.strerror}") from None
        limit = self.config.max_body_bytes
        with os.fdopen(fd, "rb", buffering=0) as f:
            # Read the size the file has, plus a byte to see one that grew (read(limit)
            # would allocate the whole limit first: 0.4 ms more for a 1.3 MB BMP).
            size = min(os.fstat(fd).st_size, limit)
            data = f.read(size + 1)
            if len(data) > size:
                data += f.read(limit + 1 - len(data))
        if len(data) > limit:
            raise Refused(
                413, "too_large", f"the image file is over {self.config.max_body_bytes} bytes"
            )
        return data

    # -- requests --------------------------------------------------------------------------

    def refuse(
        self,
        exc: Refused,
        protocol: str,
        client: str | None,
        station: str | None = None,
        arrived: float | None = None,
        data: bytes | None = None,
    ) -> Refused:
        """Log a refusal (one row) and return `exc` with its ``record_id`` set."""
        rec = Record(
            time=arrived if arrived is not None else time.time(),
            protocol=protocol,
            status="refused",
            http_status=exc.status,
            station=station,
            client=client,
            reason=exc.code,
            message=exc.message[:500],
            sha256=_sha256(data) if data else None,
            image_bytes=len(data) if data is not None else None,
        )
        try:
            exc.record_id = self.log.insert(rec)
        except sqlite3.Error:
            pass  # the log itself failed: the refusal is still answered, without an id
        return exc

    def localize(
        self,
        data: bytes,
        station: str | None,
        calibration: Calibration | None,
        protocol: str,
        client: str | None,
        arrived: float,
        t0: float,
        t_body: float | None = None,
        t_worker: float | None = None,
    ) -> Answer:
        """Decode, localize, map to mm, keep, log; runs on a worker thread.

        The timings (ms) name each step: ``body`` (the body's arrival over HTTP, the image
        file read over TCP), ``queue`` (the wait for a worker), ``image_decode``,
        ``localize`` (the localizer's own stages), ``calibration``, ``hash_wait`` (the
        SHA-256: waited for where it ran beside localizing, computed then where no core
        was spare), ``keep`` and ``log`` (the row built and committed).

        Parameters
        ----------
        data : bytes
            The image body.
        arrived, t0 : float
            Unix time and ``perf_counter`` when the request arrived.
        t_body : float, optional
            ``perf_counter`` when the image's bytes were in hand.
        t_worker : float, optional
            ``perf_counter`` when a worker took the request, where that came before the
            bytes (TCP reads the file on the worker): ``queue`` then ends there, and
            ``body`` starts there.

        Raises
        ------
        Refused
            A body that is not an accepted image (logged).
        """
        t_start = t1 = time.perf_counter()
        try:
            image = decode_image(data, self.config.max_pixels, self.localizer.config.bit_depth)
            t2 = time.perf_counter()
            _check_camera_size(image.gray.shape, calibration, station)
            # While the workers localizing leave a core free, the SHA-256 is computed
            # beside localizing (hashlib lets go of the GIL), by a hasher thread that first
            # moves off this thread's core, and waited for when the row is written; else
            # in turn, after localizing (beside a localizer with no core to spare, it slows
            # it by its own time or more).
            hashing = None
            if self._spare_core():
                cpu = self._steering.current_cpu()
                hashing = self._hasher.submit(self._hash_off_core, data, cpu)
            result = self._localize(image.gray)
        except InvalidImage as exc:
            raise self.refuse(
                Refused(415 if isinstance(exc, UnsupportedFormat) else 400, "image", str(exc)),
                protocol,
                client,
                station,
                arrived,
                data,
            ) from None
        t3 = time.perf_counter()
        px = [[p.x, p.y] for p in result.points]
        mm = None
        beyond = False  # a point the calibration cannot map (on or past its horizon)
        if calibration is not None:
            mm = calibration.to_robot(np.asarray(px).reshape(-1, 2)).tolist() if px else []
            beyond = not np.isfinite(mm).all() if mm else False
            if beyond:
                mm = [[v if math.isfinite(v) else None for v in xy] for xy in mm]
                alarm = BEYOND_CALIBRATION if result.ok else f"{result.alarm}; {BEYOND_CALIBRATION}"
                result = replace(result, ok=False, alarm=alarm)
        t4 = time.perf_counter()
        digest = hashing.result() if hashing is not None else _sha256(data)
        t_hash = time.perf_counter()
        kept = None
        if self.store is not None and (self.config.keep_all or not result.ok):
            try:
                kept = self.store.put(digest, image.ext, data)
            except OSError:
                kept = None  # a full or failing disk costs the kept image, not the answer
        t5 = time.perf_counter()
        ms = 1000.0
        t_bytes = t_body if t_body is not None else t0
        if t_worker is None:  # HTTP: the body arrives, then waits for a worker
            body, queue = t_bytes - t0, t_start - t_bytes
        else:  # TCP: the request waits for a worker, which reads the file
            body, queue = t_bytes - t_worker, t_worker - t0
        timings = {
            "body": body * ms,
            "queue": queue * ms,
            "hash_wait": (t_hash - t4) * ms,
            "image_decode": (t2 - t1) * ms,
            "localize": dict(result.timings_ms),
            "calibration": (t4 - t3) * ms,
            "keep": (t5 - t_hash) * ms,
        }
        result_dict = result.to_dict()  # JSON-safe: NaN and infinities are None
        rec = Record(
            time=arrived,
            protocol=protocol,
            status="ok" if result.ok else "alarm",
            http_status=200,
            station=station,
            client=client,
            reason=None if result.ok else ",".join(alarm_reasons(result, beyond)),
            message=result.alarm,
            sha256=digest,
            image_format=image.format,
            image_bytes=len(data),
            points_px=px,
            points_mm=mm,
            scores=[p.score for p in result.points],
            timings=timings,
            latency_ms=(time.perf_counter() - t0) * ms,
            result=result_dict,
            kept=kept,
        )
        try:
            record_id = self.log.insert(rec)
        except sqlite3.Error as exc:
            # No row, no answer: a reply must never outrun its record.
            raise Refused(503, "log", f"the results log cannot be written: {exc}") from None
        timings["log"] = (time.perf_counter() - t5) * ms
        with self._lock:
            self._last = (record_id, image.gray, result)
        points = []
        for i, p in enumerate(result.points):
            point = {
                "x": p.x,
                "y": p.y,
                "score": p.score,
                "confidence": p.confidence,
                "box": list(p.box),
            }
            if mm is not None:
                point["X_mm"], point["Y_mm"] = mm[i]
            points.append(point)
        payload = {
            "id": record_id,
            "ok": result.ok,
            "alarm": result.alarm,
            "station": station,
            "points": points,
            "points_px": px,
            "points_mm": mm,
            "scores": [p.score for p in result.points],
            "timings_ms": timings,
            "image": {
                "format": image.format,
                "width": int(image.gray.shape[1]),
                "height": int(image.gray.shape[0]),
                "bytes": len(data),
                "sha256": digest,
                "kept": kept is not None,
            },
            "result": result_dict,
        }
        return Answer(
            record_id,
            payload,
            result.ok,
            result.alarm,
            mm if mm is not None else px,
            "mm" if mm is not None else "px",
        )

    def _hash_off_core(self, data: bytes, cpu: int | None) -> str:
        """The SHA-256 of `data`, on a hasher thread moved off the core of `cpu` (the
        localizing worker's) first: else the scheduler often runs it there, by turns with
        the worker (:mod:`fgam.serve.affinity`)."""
        self._steering.move_off(cpu)
        return _sha256(data)

    def _spare_core(self) -> bool:
        """True while the workers localizing leave a physical core free (this one counted)."""
        return (self._localizing + 1) * self._threads < self._cores

    def _localize(self, gray: np.ndarray) -> Result:
        """``Localizer.localize``, counted in the workers localizing."""
        with self._lock:
            self._localizing += 1
        try:
            return self.localizer.localize(gray)
        finally:
            with self._lock:
                self._localizing -= 1

    # -- overlays --------------------------------------------------------------------------

    def stats(self, since: float | None = None, window: int = 1000) -> dict[str, Any]:
        """:func:`fgam.serve.stats.compute_stats` of the log; without `since`, only the rows
        added since the previous call are read."""
        return compute_stats(self.log.reader(), since, window, self.stats_cache)

    def last_id(self) -> int | None:
        """Id of the last answered request of this process."""
        last = self._last
        return None if last is None else last[0]

    def overlay_png(self, record_id: int) -> bytes | None:
        """The overlay of a request as PNG: the last one's, or a kept image's; else None."""
        cached = self._last_overlay
        if cached is not None and cached[0] == record_id:
            return cached[1]
        last = self._last
        if last is not None and last[0] == record_id:
            gray, result = last[1], last[2]
        else:
            row = self.log.get(record_id)
            if row is None or not row.get("kept") or self.store is None or not row.get("result"):
                return None
            path = self.store.path(row["kept"])
            if path is None:
                return None
            try:
                gray = decode_image(
                    path.read_bytes(), self.config.max_pixels, self.localizer.config.bit_depth
                ).gray
            except (OSError, InvalidImage):
                return None
            result = result_from_dict(row["result"])
        ok, png = cv2.imencode(".png", draw_result(gray, result), [cv2.IMWRITE_PNG_COMPRESSION, 1])
        if not ok:
            return None
        data = png.tobytes()
        if last is not None and last[0] == record_id:
            self._last_overlay = (record_id, data)
        return data

    def close(self) -> None:
        """Stop the workers and close the log."""
        self.pool.shutdown(wait=True)
        self._hasher.shutdown(wait=True)
        self.log.close()
