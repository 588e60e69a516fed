"""Image bodies -> gray uint8 arrays, with the checks a server needs before decoding.

Only PNG, BMP, TIFF and JPEG are accepted, told apart by their first bytes. Before OpenCV
decodes anything, the width and height that the header declares
(:func:`fgam.imageio.header_size`: PNG's IHDR, BMP's info header, TIFF's first directory,
JPEG's start of frame) are checked against a pixel limit, so that a small file cannot make
the server allocate gigabytes; a header without them is refused too. A BMP or JPEG cut
short is refused (OpenCV would decode what is there and fill the rest). An uncompressed
8-bit BMP with a gray palette, as the camera sends, is read straight from its bytes
(:func:`fgam.imageio.gray_bmp`); every other image is decoded by OpenCV.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

import cv2
import numpy as np

from fgam.errors import InvalidImage
from fgam.imageio import MAX_PIXELS, gray_bmp, header_size, to_uint8

__all__ = ["DecodedImage", "UnsupportedFormat", "decode_image", "sniff_format", "MAX_PIXELS"]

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


def decode_image(
    data: bytes, max_pixels: int = MAX_PIXELS, bit_depth: int | None = None
) -> DecodedImage:
    """Decode an image body (PNG, BMP, TIFF or JPEG; 8 or 16 bit; gray or colour) to gray uint8.

    A 16-bit image is scaled at `bit_depth`, the camera's bits per pixel (the model's
    ``bit_depth``; None: the image's own, see :func:`fgam.imageio.to_uint8`).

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
    size = header_size(data)
    if size is None:
        raise InvalidImage(
            f"the {fmt.upper()} header is truncated or malformed (no width and height in it)"
        )
    if size[0] == 0 or size[1] == 0:
        raise InvalidImage(
            f"the {fmt.upper()} header declares an empty image ({size[0]}x{size[1]})"
        )
    if size[0] * size[1] > max_pixels:
        raise InvalidImage(
            f"the {fmt.upper()} header declares {size[0]}x{size[1]} px, more than the "
            f"{max_pixels} px accepted"
        )
    if fmt == "bmp" and len(data) < struct.unpack("<I", data[2:6])[0]:
        raise InvalidImage(
            f"the BMP is truncated: {len(data)} of {struct.unpack('<I', data[2:6])[0]} bytes"
        )
    if fmt == "jpeg" and b"\xff\xd9" not in data[-64:]:
        raise InvalidImage("the JPEG is truncated: no end-of-image marker")
    if fmt == "bmp":
        gray = gray_bmp(data)
        if gray is not None:
            return DecodedImage(gray, fmt, _EXT[fmt])
    try:
        img = cv2.imdecode(
            np.frombuffer(data, np.uint8), cv2.IMREAD_GRAYSCALE | cv2.IMREAD_ANYDEPTH
        )
    except cv2.error as exc:
        raise InvalidImage(f"the {fmt.upper()} could not be decoded: {str(exc).strip()}") from None
    if img is None or img.ndim != 2 or img.size == 0:
        raise InvalidImage(f"the {fmt.upper()} could not be decoded (truncated or corrupt)")
    if img.shape[0] * img.shape[1] > max_pixels:  # e.g. an orientation or page the header hid
        raise InvalidImage(f"the image has {img.size} px, more than the {max_pixels} accepted")
    return DecodedImage(np.ascontiguousarray(to_uint8(img, bit_depth)), fmt, _EXT[fmt])
