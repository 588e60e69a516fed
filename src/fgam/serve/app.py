"""The ASGI app (FastAPI) and the process that runs it with uvicorn and the TCP server."""

from __future__ import annotations

import ipaddress
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from typing import Any

from fastapi import Depends, FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from fastapi.staticfiles import StaticFiles

from fgam import __version__
from fgam.errors import FgamError
from fgam.serve.routes import (
    STATIC,
    LocalizeFastPath,
    build_routers,
    refusal_response,
    require_token,
)
from fgam.serve.service import CellService, Refused
from fgam.serve.tcp import TcpServer

__all__ = ["create_app", "run_server", "is_loopback"]


def is_loopback(host: str) -> bool:
    """True for an address (or ``localhost``) that only this machine can reach."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def create_app(service: CellService, tcp: TcpServer | None = None) -> FastAPI:
    """The FastAPI app over `service`; with `tcp`, its lifespan also runs that TCP server.

    Parameters
    ----------
    service : CellService
        Built by the caller (so that a bad model or calibration fails before serving).
    tcp : TcpServer, optional
        The TCP line protocol's server over `service` (None: none), bound or not yet.
    """

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        try:
            if tcp is not None:
                await tcp.start()
            yield
        finally:
            if tcp is not None:
                await tcp.stop()
            service.close()

    app = FastAPI(
        title="fgam cell server",
        version=__version__,
        description="Weld points from camera images, in pixels and robot millimetres.",
        lifespan=lifespan,
        openapi_url=None,
        docs_url=None,
        redoc_url=None,
    )
    app.state.service = service
    for router in build_routers():
        app.include_router(router)
    app.mount("/static", StaticFiles(directory=STATIC), name="static")
    app.add_middleware(LocalizeFastPath)

    @app.get("/openapi.json", include_in_schema=False, dependencies=[Depends(require_token)])
    async def openapi() -> dict[str, Any]:
        return app.openapi()

    @app.exception_handler(Refused)
    async def refused(request: Request, exc: Refused) -> JSONResponse:
        return refusal_response(exc)

    @app.exception_handler(RequestValidationError)
    async def invalid(request: Request, exc: RequestValidationError) -> JSONResponse:
        errors = exc.errors()
        first = errors[0] if errors else {}
        where = ".".join(str(v) for v in first.get("loc", ()))
        message = f"{where}: {first.get('msg', 'invalid request')}"
        return JSONResponse({"detail": message, "code": "request", "id": None}, status_code=422)

    return app


def run_server(
    service: CellService,
    host: str = "127.0.0.1",
    port: int = 8080,
    tcp_port: int | None = 5020,
) -> None:
    """Serve `service` over HTTP (uvicorn) and TCP until interrupted.

    Raises
    ------
    FgamError
        Bound to an address other than loopback without a token.
    """
    import uvicorn

    if not is_loopback(host) and service.config.token is None:
        service.close()
        raise FgamError(
            f"refusing to listen on {host} without a token: pass --token-file "
            "(or bind to 127.0.0.1)"
        )
    tcp = None
    if tcp_port is not None:
        tcp = TcpServer(service, host, tcp_port)
        try:
            tcp.bind()  # before uvicorn starts: a port in use is one line, not a traceback
        except OSError as exc:
            service.close()
            raise FgamError(
                f"the server could not listen on TCP port {tcp_port} of {host}: "
                f"{exc.strerror or exc}"
            ) from None
    app = create_app(service, tcp)
    config = uvicorn.Config(
        app,
        host=host,
        port=port,
        log_level="warning",
        access_log=False,
        timeout_keep_alive=30,
        limit_concurrency=1024,
        lifespan="on",
    )
    server = uvicorn.Server(config)
    try:
        server.run()
    except SystemExit:
        server.started = False
    finally:
        if tcp is not None:
            tcp.unbind()
        service.close()
    if not server.started:
        where = f"{host}:{port}" + (f" and TCP port {tcp_port}" if tcp_port is not None else "")
        raise FgamError(f"the server could not listen on {where} (in use?)")
