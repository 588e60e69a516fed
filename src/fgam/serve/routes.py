"""The HTTP routers: one per concern (localize, results, stats, health and the page)."""

from __future__ import annotations

import asyncio
import hmac
import sys
import time
from pathlib import Path
from typing import Annotated, Any

from fastapi import APIRouter, Depends, Query, Request
from fastapi.responses import FileResponse, JSONResponse, Response
from starlette.concurrency import run_in_threadpool

from fgam import __version__
from fgam.errors import FgamError
from fgam.serve.log import STATUSES
from fgam.serve.models import (
    ErrorResponse,
    HealthResponse,
    LocalizeResponse,
    ResultRow,
    StatsResponse,
)
from fgam.serve.service import CellService, Refused
from fgam.serve.stats import parse_since

__all__ = [
    "get_service",
    "require_token",
    "token_refusal",
    "build_routers",
    "localize_response",
    "refusal_response",
    "LocalizeFastPath",
    "STATIC",
]

STATIC = Path(__file__).with_name("static")
BODY_TIMEOUT_S = 30.0
_ERRORS: dict[int | str, dict[str, Any]] = {
    code: {"model": ErrorResponse} for code in (400, 401, 404, 408, 413, 415, 503)
}


async def get_service(request: Request) -> CellService:
    """The app's :class:`CellService` (``async``: FastAPI would run a plain function on a
    thread, a hand-off per request)."""
    return request.app.state.service


Service = Annotated[CellService, Depends(get_service)]


def _client(request: Request) -> str | None:
    return f"{request.client.host}:{request.client.port}" if request.client else None


async def _logged(service: CellService, exc: Refused, request: Request, **kw: Any) -> Refused:
    if exc.record_id is None:
        await run_in_threadpool(service.refuse, exc, "http", _client(request), **kw)
    return exc


def token_refusal(request: Request, service: CellService) -> Refused | None:
    """The 401 for a request without the server's token (``Authorization: Bearer <token>``,
    compared in constant time), or None where it has it or the server has none."""
    token = service.config.token
    if token is None:
        return None
    scheme, _, value = request.headers.get("authorization", "").partition(" ")
    if scheme.lower() != "bearer" or not value.strip():
        return Refused(401, "auth", "this server needs 'Authorization: Bearer <token>'")
    if not hmac.compare_digest(value.strip().encode(), token.encode()):
        return Refused(401, "auth", "wrong token")
    return None


async def require_token(request: Request, service: Service) -> None:
    """Auth for the reading endpoints. Their refusals are not rows of the results log,
    which records the camera's requests: an operators' page opened without its token asks
    twice a second."""
    exc = token_refusal(request, service)
    if exc is not None:
        raise exc


async def _from_log(fn: Any, *args: Any) -> Any:
    """``fn(*args)`` on a thread; the log unreadable (moved, corrupt) is a 503."""
    try:
        return await run_in_threadpool(fn, *args)
    except FgamError as exc:
        raise Refused(503, "log", str(exc)) from None


async def _read_body(request: Request, limit: int, length: int | None) -> bytes | bytearray:
    """The body, from the ASGI messages themselves (Starlette's ``request.stream()``, an
    async generator over the same messages, is slower), refused once it passes `limit`.

    With a Content-Length (`length`), each chunk is copied as it arrives into one buffer
    of that size, made up front: joining the chunks at the end was the largest copy of
    the body on the event loop (a fresh 1.3 MB for a BMP, after the last chunk).
    """
    chunks: list[bytes] = []
    total = 0
    buffer = bytearray(length) if length else None
    view = memoryview(buffer) if buffer is not None else None
    while True:
        message = await request.receive()
        if message["type"] == "http.disconnect":
            raise Refused(400, "request", "the client went away before the body ended")
        chunk = message.get("body", b"")
        end = total + len(chunk)
        if end > limit:
            raise Refused(413, "too_large", f"the body is over the limit of {limit} bytes")
        if view is not None:
            if end > len(view):
                raise Refused(400, "request", "the body is longer than its Content-Length")
            view[total:end] = chunk
        elif chunk:
            chunks.append(chunk)
        total = end
        if not message.get("more_body", False):
            if buffer is not None:
                if total != len(buffer):
                    raise Refused(400, "request", "the body is shorter than its Content-Length")
                return buffer
            return chunks[0] if len(chunks) == 1 else b"".join(chunks)


async def _read_body_within(
    request: Request, limit: int, length: int | None, timeout: float
) -> bytes | bytearray:
    """:func:`_read_body` under a time limit (``asyncio.timeout`` where there is one: unlike
    ``wait_for`` it runs the read in this task, not in a new one)."""
    if sys.version_info >= (3, 11):
        async with asyncio.timeout(timeout):
            return await _read_body(request, limit, length)
    return await asyncio.wait_for(_read_body(request, limit, length), timeout)


_IMAGE_BODY = {
    "requestBody": {
        "required": True,
        "description": "the image file's bytes: PNG, BMP, TIFF or JPEG",
        "content": {
            t: {"schema": {"type": "string", "format": "binary"}}
            for t in ("image/png", "image/bmp", "image/tiff", "image/jpeg")
        },
    }
}


def refusal_response(exc: Refused) -> JSONResponse:
    """The JSON reply to a refused request (``Retry-After`` on a 503, ``WWW-Authenticate``
    on a 401)."""
    headers = {}
    if exc.status == 503:
        headers["Retry-After"] = "1"
    if exc.status == 401:
        headers["WWW-Authenticate"] = "Bearer"
    body = {"detail": exc.message, "code": exc.code, "id": exc.record_id}
    return JSONResponse(body, status_code=exc.status, headers=headers)


async def localize_response(request: Request, station: str | None) -> Response:
    """Answer ``POST /v1/localize``: token, station, body limit, admission, the body, the
    worker; the reply once the row is committed.

    Raises
    ------
    Refused
        Logged already (its ``record_id`` set).
    """
    arrived, t0 = time.time(), time.perf_counter()
    service: CellService = request.app.state.service
    refusal = token_refusal(request, service)
    if refusal is not None:
        raise await _logged(service, refusal, request, station=station, arrived=arrived)
    limit = service.config.max_body_bytes
    try:
        name, calib = service.station(station)
        header = request.headers.get("content-length")
        length = None
        if header is not None:
            if not header.isdigit():
                raise Refused(400, "request", f"malformed Content-Length {header[:20]!r}")
            length = int(header)
            if length > limit:
                raise Refused(
                    413, "too_large", f"the body of {length} bytes is over the limit of {limit}"
                )
        if not service.try_admit():
            raise Refused(503, "overload", "the server is busy; retry in a second")
    except Refused as exc:
        raise await _logged(service, exc, request, station=station, arrived=arrived) from None
    try:
        try:
            data = await _read_body_within(request, limit, length, BODY_TIMEOUT_S)
        except (TimeoutError, asyncio.TimeoutError):
            raise Refused(
                408, "timeout", f"the body did not arrive within {BODY_TIMEOUT_S:.0f} s"
            ) from None
        t_body = time.perf_counter()
        loop = asyncio.get_running_loop()
        answer = await loop.run_in_executor(
            service.pool,
            service.localize_in_slot,
            data,
            name,
            calib,
            "http",
            _client(request),
            arrived,
            t0,
            t_body,
        )
    except Refused as exc:
        raise await _logged(service, exc, request, station=name, arrived=arrived) from None
    finally:
        service.release()
    answer.payload["timings_ms"]["server"] = (time.perf_counter() - t0) * 1000.0
    return JSONResponse(answer.payload)


class LocalizeFastPath:
    """ASGI middleware that answers ``POST /v1/localize`` itself, with
    :func:`localize_response`, before FastAPI's routing and dependency solving (a few
    tenths of a millisecond per request on a busy 2-core machine); every other request
    goes on to `app`. Inside FastAPI's error middleware, so an unexpected error still
    becomes a 500.

    Parameters
    ----------
    app : ASGI app
        The rest of the middleware stack.
    """

    def __init__(self, app: Any):
        self.app = app

    async def __call__(self, scope: dict, receive: Any, send: Any) -> None:
        if scope["type"] != "http" or scope["path"] != "/v1/localize" or scope["method"] != "POST":
            await self.app(scope, receive, send)
            return
        request = Request(scope, receive)
        try:
            response = await localize_response(request, request.query_params.get("station"))
        except Refused as exc:
            response = refusal_response(exc)
        await response(scope, receive, send)


def _localize_router() -> APIRouter:
    # POST /v1/localize is answered by LocalizeFastPath before it reaches this router; the
    # route describes it in the OpenAPI schema and answers it the same way where the app
    # runs without that middleware.
    router = APIRouter(tags=["localize"])

    @router.post(
        "/v1/localize",
        response_model=LocalizeResponse,
        responses=_ERRORS,
        openapi_extra=_IMAGE_BODY,
        summary="Localize the weld points of one image",
    )
    async def localize(
        request: Request,
        station: str | None = Query(None, description="station (calibration) name"),
    ) -> Response:
        return await localize_response(request, station)

    return router


def _since(text: str | None) -> float | None:
    """The ``since`` query parameter as unix time (None where it is absent or empty; 400
    where it is no time)."""
    try:
        return None if text is None or not text.strip() else parse_since(text, name="since")
    except FgamError as exc:
        raise Refused(400, "request", str(exc)) from None


def _results_router() -> APIRouter:
    router = APIRouter(tags=["results"], dependencies=[Depends(require_token)])

    @router.get("/v1/results/{record_id}", response_model=ResultRow, responses=_ERRORS)
    async def result(record_id: int, service: Service) -> Any:
        row = await _from_log(service.log.get, record_id)
        if row is None:
            raise Refused(404, "not_found", f"no record {record_id}")
        return row

    @router.get("/v1/results", response_model=list[ResultRow], responses=_ERRORS)
    async def results(
        service: Service,
        since: str | None = Query(None, description="30m, 2h, 1d, ISO 8601 or unix seconds"),
        status: str | None = Query(None, description="ok, alarm, refused or answered"),
        limit: int = Query(50, ge=1, le=1000),
    ) -> Any:
        if status is not None and status not in (*STATUSES, "answered"):
            raise Refused(
                400, "request", f"status must be one of {', '.join(STATUSES)} or answered"
            )
        start = _since(since)
        return await _from_log(service.log.query, start, status, limit)

    @router.get(
        "/v1/results/{record_id}/overlay.png",
        responses={200: {"content": {"image/png": {}}}, **_ERRORS},
        response_class=Response,
    )
    async def overlay(record_id: int, service: Service) -> Response:
        png = await _from_log(service.overlay_png, record_id)
        if png is None:
            raise Refused(
                404, "not_found", f"no image for record {record_id} (not kept, or not found)"
            )
        return Response(png, media_type="image/png", headers={"Cache-Control": "no-store"})

    return router


def _stats_router() -> APIRouter:
    router = APIRouter(tags=["stats"], dependencies=[Depends(require_token)])

    @router.get("/v1/stats", response_model=StatsResponse, responses=_ERRORS)
    async def stats(
        service: Service,
        since: str | None = Query(None, description="30m, 2h, 1d, ISO 8601 or unix seconds"),
        window: int = Query(1000, ge=1, le=100000, description="latency over the last N"),
    ) -> Any:
        start = _since(since)
        figures = await _from_log(service.stats, start, window)
        return {
            **figures,
            "last_id": service.last_id(),
            "in_flight": service.in_flight,
            "capacity": service.capacity,
            "uptime_s": time.time() - service.started,
        }

    return router


def _public_router() -> APIRouter:
    router = APIRouter(tags=["health"])

    @router.get("/v1/health", response_model=HealthResponse)
    async def health(service: Service) -> Any:
        return {
            "status": "ok",
            "version": __version__,
            "k": service.localizer.k,
            "stations": sorted(service.calibrations),
        }

    @router.get("/", include_in_schema=False)
    async def page() -> FileResponse:
        # Static: the page holds no data; it reads the token from the URL's #fragment.
        return FileResponse(STATIC / "index.html", headers={"Cache-Control": "no-cache"})

    return router


def build_routers() -> list[APIRouter]:
    """Every router of the app."""
    return [_localize_router(), _results_router(), _stats_router(), _public_router()]
