"""Image bodies -> gray uint8 arrays, with the checks a server needs before decoding.

Only PNG, BMP, TIFF and JPEG are accepted, told apart by their first bytes. Before OpenCV
decodes anything, the header's width and height are checked against a pixel limit (a small
file must not make the server allocate gigabytes), and a BMP or JPEG cut short is refused
(OpenCV would decode what is there and fill the rest).
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

import cv2
import numpy as np

from fgam.errors import InvalidImage
from fgam.imageio import to_uint8

__all__ = ["DecodedImage", "UnsupportedFormat", "decode_image", "sniff_format", "MAX_PIXELS"]

MAX_PIXELS = 64 * 1024 * 1024
"""Default largest image accepted, in pixels (64 Mpx)."""

_EXT = {"png": "png", "bmp": "bmp", "tiff": "tif", "jpeg": "jpg"}


class UnsupportedFormat(InvalidImage):
    """A body that is none of PNG, BMP, TIFF and JPEG (HTTP 415)."""


@dataclass(frozen=True)
class DecodedImage:
    """A decoded image body: the gray pixels, its format and the file extension to keep it."""

    gray: np.ndarray
    format: str
    ext: str


def sniff_format(data: bytes) -> str | None:
    """``"png"``, ``"bmp"``, ``"tiff"``, ``"jpeg"`` from the first bytes, or None."""
    if data.startswith(b"\x89PNG\r\n\x1a\n"):
        return "png"
    if data.startswith(b"BM"):
        return "bmp"
    if data[:4] in (b"II*\x00", b"MM\x00*"):
        return "tiff"
    if data.startswith(b"\xff\xd8\xff"):
        return "jpeg"
    return None


def _jpeg_size(data: bytes) -> tuple[int, int] | None:
    # Walk the markers to the first start-of-frame; (width, height) or None.
    i, n = 2, len(data)
    while i + 4 <= n:
        if data[i] != 0xFF:
            return None
        marker = data[i + 1]
        if marker == 0xFF:
            i += 1
            continue
        if marker in (0xD8, 0x01) or 0xD0 <= marker <= 0xD7:
            i += 2
            continue
        (length,) = struct.unpack(">H", data[i + 2 : i + 4])
        if 0xC0 <= marker <= 0xCF and marker not in (0xC4, 0xC8, 0xCC):
            if i + 9 > n:
                return None
            h, w = struct.unpack(">HH", data[i + 5 : i + 9])
            return w, h
        i += 2 + length
    return None


def _header_size(data: bytes, fmt: str) -> tuple[int, int] | None:
    """(width, height) from the header, or None where it cannot be read cheaply."""
    if fmt == "png" and len(data) >= 24:
        return struct.unpack(">II", data[16:24])
    if fmt == "bmp" and len(data) >= 26:
        w, h = struct.unpack("<ii", data[18:26])
        return abs(w), abs(h)
    if fmt == "jpeg":
        return _jpeg_size(data)
    return None


def decode_image(data: bytes, max_pixels: int = MAX_PIXELS) -> DecodedImage:
    """Decode an image body (PNG, BMP, TIFF or JPEG; 8 or 16 bit; gray or colour) to gray uint8.

    Raises
    ------
    InvalidImage
        Empty, not one of the four formats, truncated, too large or undecodable, with the
        reason in one line.
    """
    if not data:
        raise InvalidImage("the body is empty: send the image's bytes")
    fmt = sniff_format(data)
    if fmt is None:
        raise UnsupportedFormat("the body is not a PNG, BMP, TIFF or JPEG image")
    size = _header_size(data, fmt)
    if fmt in ("png", "bmp", "jpeg") and size is None:
        raise InvalidImage(f"the {fmt.upper()} header is truncated or malformed")
    if size is not None and size[0] * size[1] > max_pixels:
        raise InvalidImage(
            f"the image is {size[0]}x{size[1]} px, more than the {max_pixels} px accepted"
        )
    if fmt == "bmp" and len(data) < struct.unpack("<I", data[2:6])[0]:
        raise InvalidImage(
            f"the BMP is truncated: {len(data)} of {struct.unpack('<I', data[2:6])[0]} bytes"
        )
    if fmt == "jpeg" and b"\xff\xd9" not in data[-64:]:
        raise InvalidImage("the JPEG is truncated: no end-of-image marker")
    try:
        img = cv2.imdecode(
            np.frombuffer(data, np.uint8), cv2.IMREAD_GRAYSCALE | cv2.IMREAD_ANYDEPTH
        )
    except cv2.error as exc:
        raise InvalidImage(f"the {fmt.upper()} could not be decoded: {str(exc).strip()}") from None
    if img is None or img.ndim != 2 or img.size == 0:
        raise InvalidImage(f"the {fmt.upper()} could not be decoded (truncated or corrupt)")
    if size is None and img.size > max_pixels:
        raise InvalidImage(f"the image has {img.size} px, more than the {max_pixels} accepted")
    return DecodedImage(np.ascontiguousarray(to_uint8(img)), fmt, _EXT[fmt])
