"""Reading and checking the images fgam localizes in."""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np

from fgam.errors import InvalidImage

__all__ = ["ImageLike", "as_gray", "read_image", "to_uint8"]

ImageLike = str | os.PathLike | np.ndarray


def to_uint8(image: np.ndarray) -> np.ndarray:
    """Convert a uint8 or uint16 gray image to uint8.

    16-bit images are scaled by their used bit depth ``b`` (the smallest ``b >= 8`` with
    ``max < 2**b``) as ``round(v * 255 / (2**b - 1))``, so 10-, 12- and 16-bit data all fill
    the 8-bit range and a dark 16-bit image is not crushed to black.
    """
    if image.dtype == np.uint8:
        return image
    if image.dtype == np.uint16:
        top = int(image.max()) if image.size else 0
        bits = max(8, top.bit_length())
        return np.rint(image * (255.0 / (2**bits - 1))).astype(np.uint8)
    raise InvalidImage(f"pixel type {image.dtype} is not supported (8 or 16 bit only)")


def read_image(path: str | os.PathLike) -> np.ndarray:
    """Read an image file (BMP, PNG, TIFF, JPEG; 8 or 16 bit; gray or colour) as uint8 gray.

    Raises
    ------
    InvalidImage
        The file is missing, is not an image OpenCV can decode, or has an unsupported format.
    """
    p = Path(path)
    if p.is_dir():
        raise InvalidImage(f"{str(p)!r} is a directory, not an image file")
    if not p.is_file():
        raise InvalidImage(f"image file {str(p)!r} does not exist (no such file)")
    data = np.fromfile(p, dtype=np.uint8)
    img = cv2.imdecode(data, cv2.IMREAD_UNCHANGED) if data.size else None
    if img is None:
        raise InvalidImage(f"{str(p)!r} could not be decoded: not an image OpenCV can read")
    if img.ndim == 3:
        if img.shape[2] == 4:
            img = cv2.cvtColor(img, cv2.COLOR_BGRA2GRAY)
        elif img.shape[2] == 3:
            img = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
        elif img.shape[2] == 1:
            img = img[:, :, 0]
        else:
            raise InvalidImage(f"{str(p)!r} has {img.shape[2]} channels")
    try:
        return np.ascontiguousarray(to_uint8(img))
    except InvalidImage as exc:
        raise InvalidImage(f"{str(p)!r}: {exc}") from None


def as_gray(image: ImageLike, min_size: tuple[int, int] = (1, 1)) -> np.ndarray:
    """Return `image` as a C-contiguous 2-D uint8 array.

    Parameters
    ----------
    image : path or ndarray
        A file path (see :func:`read_image`), a 2-D uint8 array, or an ``(H, W, 3)`` BGR uint8
        array (as OpenCV reads colour images).
    min_size : (int, int)
        Smallest accepted ``(height, width)``.

    Raises
    ------
    InvalidImage
        For any other type, dtype or shape, with the reason.
    """
    if isinstance(image, (str, os.PathLike)):
        gray = read_image(image)
    elif isinstance(image, np.ndarray):
        if image.dtype != np.uint8:
            raise InvalidImage(
                f"image arrays must be uint8, got {image.dtype} (read 16-bit files by path)"
            )
        if image.ndim == 2:
            gray = image
        elif image.ndim == 3 and image.shape[2] == 3:
            gray = cv2.cvtColor(np.ascontiguousarray(image), cv2.COLOR_BGR2GRAY)
        else:
            raise InvalidImage(
                f"image arrays must be 2-D gray or HxWx3 BGR, got shape {image.shape}"
            )
        gray = np.ascontiguousarray(gray)
    else:
        raise InvalidImage(f"expected an image path or a numpy array, got {type(image).__name__}")
    if gray.shape[0] < min_size[0] or gray.shape[1] < min_size[1]:
        raise InvalidImage(
            f"image of {gray.shape[0]}x{gray.shape[1]} px is smaller than "
            f"{min_size[0]}x{min_size[1]}"
        )
    return gray
