"""Typed request and response bodies of the HTTP API (they make the OpenAPI schema)."""

from __future__ import annotations

from typing import Any

from pydantic import BaseModel, Field

__all__ = [
    "PointOut",
    "ImageInfo",
    "LocalizeResponse",
    "ErrorResponse",
    "ResultRow",
    "StatsResponse",
    "HealthResponse",
]


class PointOut(BaseModel):
    """One accepted point: pixels (OpenCV convention) and, with a calibration, robot mm."""

    x: float
    y: float
    score: float = Field(description="pooled NCC score at the peak")
    confidence: float = Field(description="the detector's confidence of the ROI")
    box: list[float] = Field(description="the ROI (x0, y0, x1, y1) in pixels")
    X_mm: float | None = None
    Y_mm: float | None = None


class ImageInfo(BaseModel):
    """The image received."""

    format: str
    width: int
    height: int
    bytes: int
    sha256: str
    kept: bool


class LocalizeResponse(BaseModel):
    """The answer to ``POST /v1/localize``."""

    id: int = Field(description="the record id in the results log")
    ok: bool
    alarm: str | None
    station: str | None
    points: list[PointOut]
    points_px: list[list[float]]
    points_mm: list[list[float | None]] | None  # null past the calibration's horizon
    scores: list[float]
    timings_ms: dict[str, Any] = Field(
        description="body (its arrival), queue (waiting for a worker), image_decode, "
        "localize (the localizer's stages), calibration, hash_wait (the SHA-256: waited "
        "for where it ran beside localizing, else computed then), keep, log (the row "
        "built and committed) and server (arrival to reply)"
    )
    image: ImageInfo
    result: dict[str, Any] = Field(description="the localizer's full Result.to_dict()")


class ErrorResponse(BaseModel):
    """A refused request."""

    detail: str = Field(description="what is wrong, for a person")
    code: str = Field(description="short reason: auth, image, station, too_large, overload, ...")
    id: int | None = Field(None, description="the record id of the refusal in the log")


class ResultRow(BaseModel):
    """One row of the results log."""

    id: int
    time: float
    station: str | None
    client: str | None
    protocol: str
    status: str
    http_status: int
    reason: str | None
    message: str | None
    sha256: str | None
    image_format: str | None
    image_bytes: int | None
    points_px: list[list[float]] | None
    points_mm: list[list[float | None]] | None  # null past the calibration's horizon
    scores: list[float] | None
    timings: dict[str, Any] | None
    latency_ms: float | None
    result: dict[str, Any] | None
    kept: str | None


class LatencyOut(BaseModel):
    n: int
    p50: float | None
    p90: float | None
    p99: float | None


class StatsResponse(BaseModel):
    """Production statistics (see :func:`fgam.serve.stats.compute_stats`)."""

    requests: int
    ok: int
    alarm: int
    refused: int
    ok_rate: float | None
    alarms_by_reason: dict[str, int]
    refused_by_reason: dict[str, int]
    stations: dict[str, int]
    latency_ms: LatencyOut
    window: int
    first: float | None
    last: float | None
    last_id: int | None = Field(description="the last request answered by this process")
    in_flight: int
    capacity: int
    uptime_s: float


class HealthResponse(BaseModel):
    """Liveness, for load balancers and the robot's PLC (no token needed)."""

    status: str
    version: str
    k: int
    stations: list[str]
