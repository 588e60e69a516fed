"""Reading and checking the images fgam localizes in."""

from __future__ import annotations

import logging
import os
import stat
import struct
import tempfile
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import cv2
import numpy as np

from fgam._atomic import atomic_write_bytes
from fgam.errors import InvalidArgument, InvalidImage, InvalidOutput

__all__ = [
    "ImageLike",
    "MAX_FILE_BYTES",
    "MAX_PIXELS",
    "CAMERA_DEPTHS",
    "as_gray",
    "camera_bit_depth",
    "gray_bmp",
    "header_size",
    "read_gray",
    "read_image",
    "to_uint8",
    "used_bit_depth",
    "write_image",
]

ImageLike = str | os.PathLike | np.ndarray

MAX_PIXELS = 64 * 1024 * 1024
"""Largest image file :func:`read_image` decodes, in pixels (64 Mpx: 8192x8192).

The size is read from the file's header before anything is decoded, so a small file
whose header claims a huge image is refused without allocating it."""

MAX_FILE_BYTES = 8 * MAX_PIXELS
"""Largest image file :func:`read_image` reads, in bytes (512 MiB: an uncompressed 16-bit
four-channel image of :data:`MAX_PIXELS`)."""

_log = logging.getLogger(__name__)

# OpenCV's log lines (libtiff's messages come through it too); a message of several lines
# goes on in lines that start with "> " or spaces.
_OPENCV_LOG_PREFIXES = ("[ERROR:", "[ WARN:")
# libjpeg's messages (libjpeg-turbo's jerror.h): first the warnings it prints on a file that
# it still decodes, then the errors a build with libjpeg's own error handler prints.
_LIBJPEG_PREFIXES = (
    "Corrupt JPEG data",
    "Premature end of JPEG file",
    "Warning: unknown JFIF revision number",
    "Warning: thumbnail image size does not match",
    "Invalid SOS parameters for sequential JPEG",
    "Inconsistent progression sequence",
    "Unknown Adobe color transform code",
    "Application transferred too",
    "Bogus ",
    "Invalid component ID",
    "Invalid JPEG file structure",
    "Invalid progressive",
    "Invalid scan script",
    "Invalid restart interval",
    "Invalid crop request",
    "Invalid memory pool code",
    "Invalid color quantization",
    "Unsupported JPEG",
    "Unsupported marker type",
    "Unsupported color conversion",
    "Not a JPEG file",
    "Improper call to JPEG library",
    "JPEG datastream contains no image",
    "JPEG parameter struct mismatch",
    "Wrong JPEG library version",
    "Empty JPEG image",
    "Empty input file",
    "Premature end of input file",
    "Huffman table 0x",
    "Huffman code size table overflow",
    "Missing Huffman code table entry",
    "Quantization table 0x",
    "Arithmetic table 0x",
    "Sorry, arithmetic coding",
    "DCT coefficient",
    "IDCT output block size",
    "Sampling factors too large",
    "Component index ",
    "Didn't expect more than one scan",
    "Scan script does not transmit",
    "Maximum supported image dimension",
    "Image too wide for this implementation",
    "Too many color components",
    "Insufficient memory (case",
    "Requested feature",
    "Fractional sampling not implemented",
    "CCIR601 sampling not implemented",
    "Suspension not allowed here",
    "Buffer passed to JPEG library",
    "Cannot quantize",
    "Cannot transcode",
)
# Lines the image libraries under OpenCV write to stderr: libpng's, libjpeg's, OpenCV's log.
_DECODER_PREFIXES = ("libpng ", *_LIBJPEG_PREFIXES, *_OPENCV_LOG_PREFIXES)
# Any depth and colour, turned as the file's EXIF orientation says (as labelling tools show
# it, and as the server's decoder reads it); IMREAD_UNCHANGED would ignore the orientation.
_READ_FLAGS = cv2.IMREAD_ANYDEPTH | cv2.IMREAD_ANYCOLOR
# Serialises the redirection of file descriptor 2 (process-wide) around a decode.
_STDERR_LOCK = threading.Lock()


def _jpeg_size(data: bytes) -> tuple[int, int] | None:
    # Walk the markers to the first start-of-frame; (width, height) or None.
    i, n = 2, len(data)
    while i + 4 <= n:
        if data[i] != 0xFF:  # stray bytes before a marker: skipped, as libjpeg does
            i = data.find(b"\xff", i)
            if i < 0:
                return None
            continue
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


def _tiff_size(data: bytes) -> tuple[int, int] | None:
    # ImageWidth (256) and ImageLength (257) of the first directory; (width, height) or None.
    order = "<" if data[:2] == b"II" else ">"
    (ifd,) = struct.unpack(order + "I", data[4:8])
    if ifd + 2 > len(data):
        return None
    (count,) = struct.unpack(order + "H", data[ifd : ifd + 2])
    found: dict[int, int] = {}
    for k in range(count):
        at = ifd + 2 + 12 * k
        if at + 12 > len(data):
            return None
        tag, kind = struct.unpack(order + "HH", data[at : at + 4])
        if tag in (256, 257) and kind in (3, 4):
            fmt = order + ("H" if kind == 3 else "I")
            found[tag] = struct.unpack(fmt, data[at + 8 : at + 8 + struct.calcsize(fmt)])[0]
    return (found[256], found[257]) if len(found) == 2 else None


def _webp_size(data: bytes) -> tuple[int, int] | None:
    # The first chunk's size: the canvas (VP8X) or the one frame (VP8, VP8L); or None.
    chunk = data[12:16]
    if chunk == b"VP8X" and len(data) >= 30:
        w, h = int.from_bytes(data[24:27], "little"), int.from_bytes(data[27:30], "little")
        return w + 1, h + 1
    if chunk == b"VP8L" and len(data) >= 25 and data[20] == 0x2F:
        (bits,) = struct.unpack("<I", data[21:25])
        return (bits & 0x3FFF) + 1, ((bits >> 14) & 0x3FFF) + 1
    if chunk == b"VP8 " and len(data) >= 30 and data[23:26] == b"\x9d\x01\x2a":
        w, h = struct.unpack("<HH", data[26:30])
        return w & 0x3FFF, h & 0x3FFF  # the top 2 bits are a scale, not the size
    return None


def header_size(data: bytes) -> tuple[int, int] | None:
    """``(width, height)`` that a PNG, BMP, TIFF, JPEG, GIF or WebP file's header declares.

    Reads only the header (a GIF's logical screen, a WebP's canvas or frame); None for
    other formats and for headers too short or malformed to hold the size.
    """
    if data.startswith(b"\x89PNG\r\n\x1a\n") and len(data) >= 24:
        return struct.unpack(">II", data[16:24])
    if data.startswith(b"BM") and len(data) >= 26:
        w, h = struct.unpack("<ii", data[18:26])
        return abs(w), abs(h)
    if data[:4] in (b"II*\x00", b"MM\x00*") and len(data) >= 8:
        return _tiff_size(data)
    if data.startswith(b"\xff\xd8\xff"):
        return _jpeg_size(data)
    if data[:6] in (b"GIF87a", b"GIF89a") and len(data) >= 10:
        return struct.unpack("<HH", data[6:10])  # frames lie within this screen
    if data[:4] == b"RIFF" and data[8:12] == b"WEBP":
        return _webp_size(data)
    return None


# Info header sizes of the BMP versions :func:`gray_bmp` reads (Windows 3, V4, V5).
_BMP_INFO_SIZES = (40, 108, 124)


def gray_bmp(data: bytes | bytearray | memoryview) -> np.ndarray | None:
    """The pixels of an uncompressed 8-bit BMP with a gray palette, as the camera writes it.

    The paper's camera sends such BMPs. Their pixels are palette indices, row by row, so
    they are copied straight from the bytes (bottom-up rows turned, the palette applied):
    the result of ``cv2.imdecode``, without its decoder's pass over every pixel.

    Parameters
    ----------
    data : bytes-like
        The whole file.

    Returns
    -------
    numpy.ndarray or None
        ``(height, width)`` uint8, each pixel its palette entry's gray level; None for any
        other BMP (other depths, compression, a colour palette or one of fewer than 256
        entries, a pixel array the data does not hold whole): decode those with OpenCV.
    """
    if len(data) < 54 or bytes(data[:2]) != b"BM":
        return None
    (offset,) = struct.unpack_from("<I", data, 10)
    info, width, height, planes, bits, compression = struct.unpack_from("<IiiHHI", data, 14)
    (colours,) = struct.unpack_from("<I", data, 46)
    if info not in _BMP_INFO_SIZES or planes != 1 or bits != 8 or compression != 0:
        return None
    if width <= 0 or height == 0 or colours not in (0, 256):
        return None
    palette_at = 14 + info
    rows = abs(height)
    stride = (width + 3) // 4 * 4
    if palette_at + 1024 > offset or offset + stride * rows > len(data):
        return None
    palette = np.frombuffer(data, np.uint8, 1024, palette_at).reshape(256, 4)
    levels = palette[:, 0]
    if not (np.array_equal(levels, palette[:, 1]) and np.array_equal(levels, palette[:, 2])):
        return None
    pixels = np.frombuffer(data, np.uint8, stride * rows, offset).reshape(rows, stride)[:, :width]
    if height > 0:  # bottom-up, the usual order
        pixels = pixels[::-1]
    if np.array_equal(levels, np.arange(256, dtype=np.uint8)):
        return np.array(pixels, order="C")  # a copy: never a view of `data`
    return levels[pixels]


def _split_messages(text: str, other: list[str]) -> list[str]:
    """The decoders' messages in `text`, one a message; its other lines go to `other`."""
    messages: list[str] = []
    in_log = False  # the last line was (part of) a message of OpenCV's log
    for line in text.splitlines():
        if not line.strip():  # the decoders' messages end in blank lines too
            continue
        if in_log and line.startswith((">", " ", "\t")):
            messages[-1] += " " + " ".join(line.split())
        elif line.startswith(_DECODER_PREFIXES):
            messages.append(line)
            in_log = line.startswith(_OPENCV_LOG_PREFIXES)
        else:
            other.append(line)
            in_log = False
    return messages


@contextmanager
def _decoder_messages() -> Iterator[list[str]]:
    """Collect what the decoders write to file descriptor 2 meanwhile, instead of showing it.

    libpng, libjpeg and OpenCV's log print warnings on a slightly corrupt file straight to
    stderr; they are gathered into the yielded list, for the caller to put in its error,
    one entry a message (the continuation lines of OpenCV's messages joined to their
    first line by spaces). Other lines written to stderr meanwhile (another thread's) are
    written back after.
    """
    lines: list[str] = []
    with _STDERR_LOCK, tempfile.TemporaryFile() as sink:
        try:
            saved = os.dup(2)
        except OSError:  # no stderr at all (a closed descriptor): nothing to keep clean
            yield lines
            return
        os.dup2(sink.fileno(), 2)
        try:
            yield lines
        finally:
            os.dup2(saved, 2)
            os.close(saved)
            sink.seek(0)
            other: list[str] = []
            lines.extend(_split_messages(sink.read().decode(errors="replace"), other))
            if other:
                os.write(2, ("\n".join(other) + "\n").encode())


def _decode(data: bytes, name: str) -> np.ndarray:
    """A file's bytes decoded (:func:`gray_bmp`, else ``cv2.imdecode``), its size checked
    first; InvalidImage on failure."""
    size = header_size(data)
    if size is not None and size[0] * size[1] > MAX_PIXELS:
        raise InvalidImage(
            f"{name} declares {size[0]}x{size[1]} px, more than the {MAX_PIXELS} px "
            "(fgam.imageio.MAX_PIXELS) accepted"
        )
    gray = gray_bmp(data)
    if gray is not None:
        return gray
    img = None
    with _decoder_messages() as messages:
        try:
            img = cv2.imdecode(np.frombuffer(data, np.uint8), _READ_FLAGS) if data else None
        except cv2.error as exc:
            messages.append(str(exc).strip().splitlines()[-1])
    if img is None or img.size == 0:
        why = f" ({messages[-1]})" if messages else ""
        raise InvalidImage(f"{name} could not be decoded: not an image OpenCV can read{why}")
    for line in messages:
        _log.debug("%s: %s", name, line)
    if img.shape[0] * img.shape[1] > MAX_PIXELS:  # a format whose header was not read
        raise InvalidImage(
            f"{name} is {img.shape[1]}x{img.shape[0]} px, more than the {MAX_PIXELS} px "
            "(fgam.imageio.MAX_PIXELS) accepted"
        )
    return img


def used_bit_depth(image: np.ndarray) -> int:
    """The bits that the values of a uint8 or uint16 image use.

    8 for uint8; for uint16 the smallest ``b >= 8`` with ``max < 2**b`` (a 12-bit camera's
    image that reaches 4095 uses 12, a dark one less).

    Examples
    --------
    >>> used_bit_depth(np.array([[0, 3000]], np.uint16))
    12
    >>> used_bit_depth(np.array([[0, 100]], np.uint16)), used_bit_depth(np.zeros(1, np.uint8))
    (8, 8)
    """
    if image.dtype == np.uint8:
        return 8
    return max(8, int(image.max()).bit_length() if image.size else 0)


#: The bits per pixel cameras of more than 8 bits give (stored in 16-bit files).
CAMERA_DEPTHS = (10, 12, 14, 16)


def camera_bit_depth(used: int) -> int:
    """The camera depth that images using `used` bits come from: 8 for data of 8 bits
    (an 8-bit camera's, stored in 16-bit files), else the smallest of
    :data:`CAMERA_DEPTHS` that holds them (a 12-bit camera's images that stay below 2048
    use 11 bits).

    Examples
    --------
    >>> camera_bit_depth(8), camera_bit_depth(11), camera_bit_depth(12), camera_bit_depth(13)
    (8, 12, 12, 14)
    """
    if used <= 8:
        return 8
    return next(d for d in CAMERA_DEPTHS if d >= used)


def to_uint8(image: np.ndarray, bit_depth: int | None = None) -> np.ndarray:
    """Convert a uint8 or uint16 gray image to uint8.

    A 16-bit image is scaled as ``round(v * 255 / (2**b - 1))``, where ``b`` is the
    camera's `bit_depth`: so 10-, 12- and 16-bit data fill the 8-bit range, and one
    camera's images keep one gain. A value above ``2**b - 1`` (a hot pixel, or a camera
    of more bits than the model was trained on) is clipped to 255, as the camera clips.
    Without `bit_depth`, ``b`` is the image's own used depth (:func:`used_bit_depth`),
    which makes a dark image brighter than a bright one of the same camera; the localizer
    reads at its model's depth, :class:`fgam.dataset.Dataset` at its images'.

    Parameters
    ----------
    image : ndarray
        uint8 or uint16, any shape.
    bit_depth : int, optional
        The camera's bits per pixel (8 to 16) for 16-bit images; uint8 images are returned
        as they are.

    Raises
    ------
    InvalidImage
        Another pixel type.
    ValueError
        A `bit_depth` outside 8 to 16.

    Examples
    --------
    >>> dark = np.array([[0, 1000, 2000]], np.uint16)
    >>> to_uint8(dark).tolist(), to_uint8(dark, bit_depth=12).tolist()
    ([[0, 125, 249]], [[0, 62, 125]])
    >>> to_uint8(np.array([[4095, 9000]], np.uint16), bit_depth=12).tolist()
    [[255, 255]]
    """
    if bit_depth is not None and not 8 <= bit_depth <= 16:
        raise InvalidArgument(f"bit_depth must be 8 to 16, got {bit_depth!r}")
    if image.dtype == np.uint8:
        return image
    if image.dtype == np.uint16:
        bits = used_bit_depth(image) if bit_depth is None else bit_depth
        scaled = image * (255.0 / (2**bits - 1))
        if bit_depth is not None and bits < 16:
            np.minimum(scaled, 255.0, out=scaled)
        return np.rint(scaled).astype(np.uint8)
    raise InvalidImage(f"pixel type {image.dtype} is not supported (8 or 16 bit only)")


def read_gray(path: str | os.PathLike) -> np.ndarray:
    """Read an image file (BMP, PNG, TIFF, JPEG; 8 or 16 bit; gray or colour) as gray pixels
    of the file's own depth, uint8 or uint16 (:func:`read_image` gives uint8).

    A JPEG's EXIF orientation is applied, as labelling tools and the cell server apply it.
    The size that the header declares (:func:`header_size`: also a GIF's or WebP's) is
    checked against :data:`MAX_PIXELS` before decoding, other formats' once decoded. What the
    decoders say of a slightly corrupt file is kept off stderr (and logged at debug level):
    file descriptor 2 is redirected while OpenCV decodes, under a process-wide lock, so
    threads decode files one at a time.

    Raises
    ------
    InvalidImage
        The path is empty, the file is missing or unreadable, is larger than
        :data:`MAX_FILE_BYTES`, is not an image OpenCV can decode, has more than
        :data:`MAX_PIXELS` pixels, or has an unsupported format or pixel type.
    """
    if not os.fspath(path):  # Path("") would be the working directory
        raise InvalidImage("'' is an empty path, not an image file")
    p = Path(path)
    try:
        st = p.stat()
    except (FileNotFoundError, NotADirectoryError):
        raise InvalidImage(f"image file {str(p)!r} does not exist (no such file)") from None
    except (OSError, ValueError) as exc:  # a name too long, a NUL in it, ...
        raise InvalidImage(
            f"image file {str(p)[:200]!r}: {getattr(exc, 'strerror', None) or exc}"
        ) from None
    if stat.S_ISDIR(st.st_mode):
        raise InvalidImage(f"{str(p)!r} is a directory, not an image file")
    if not stat.S_ISREG(st.st_mode):
        raise InvalidImage(f"{str(p)!r} is not a regular file")
    if st.st_size > MAX_FILE_BYTES:
        raise InvalidImage(
            f"{str(p)!r} is {st.st_size} bytes, more than the {MAX_FILE_BYTES} "
            "(fgam.imageio.MAX_FILE_BYTES) an image file may have"
        )
    try:
        data = p.read_bytes()
    except OSError as exc:
        raise InvalidImage(f"{str(p)!r} cannot be read: {exc.strerror or exc}") from None
    img = _decode(data, repr(str(p)))
    if img.ndim == 3:
        if img.shape[2] == 4:
            img = cv2.cvtColor(img, cv2.COLOR_BGRA2GRAY)
        elif img.shape[2] == 3:
            img = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
        elif img.shape[2] == 1:
            img = img[:, :, 0]
        else:
            raise InvalidImage(f"{str(p)!r} has {img.shape[2]} channels")
    if img.dtype not in (np.uint8, np.uint16):
        raise InvalidImage(
            f"{str(p)!r}: pixel type {img.dtype} is not supported (8 or 16 bit only)"
        )
    return np.ascontiguousarray(img)


def read_image(path: str | os.PathLike, bit_depth: int | None = None) -> np.ndarray:
    """Read an image file (BMP, PNG, TIFF, JPEG; 8 or 16 bit; gray or colour) as uint8 gray.

    :func:`read_gray`, then :func:`to_uint8` with `bit_depth` (16-bit files: the camera's
    bits per pixel; None: each file's own used depth).

    Raises
    ------
    InvalidImage
        As :func:`read_gray`.
    """
    return np.ascontiguousarray(to_uint8(read_gray(path), bit_depth))


def as_gray(
    image: ImageLike, min_size: tuple[int, int] = (1, 1), bit_depth: int | None = None
) -> np.ndarray:
    """Return `image` as a C-contiguous 2-D uint8 array.

    Parameters
    ----------
    image : path or ndarray
        A file path (see :func:`read_image`), a 2-D or ``(H, W, 1)`` gray array, an
        ``(H, W, 3)`` BGR array or an ``(H, W, 4)`` BGRA array whose alpha is dropped
        (channels in the order OpenCV reads colour images in: an RGB array's red and blue
        would be weighed as blue and red); arrays of uint8, or of uint16 as a camera of
        more than 8 bits gives them.
    min_size : (int, int)
        Smallest accepted ``(height, width)``.
    bit_depth : int, optional
        For 16-bit pixels: the camera's bits per pixel (see :func:`to_uint8`).

    Raises
    ------
    InvalidImage
        For any other type, dtype or shape, with the reason.
    """
    if isinstance(image, (str, os.PathLike)):
        gray = read_image(image, bit_depth)
    elif isinstance(image, np.ndarray):
        if not image.dtype.isnative:  # the same numbers in this machine's byte order
            image = image.astype(image.dtype.newbyteorder("="))
        if image.dtype not in (np.uint8, np.uint16):
            raise InvalidImage(f"image arrays must be uint8 or uint16, got {image.dtype}")
        if image.size == 0:
            raise InvalidImage(f"the image array is empty (shape {image.shape})")
        if image.ndim == 2:
            gray = image
        elif image.ndim == 3 and image.shape[2] == 1:
            gray = image[:, :, 0]
        elif image.ndim == 3 and image.shape[2] in (3, 4):
            code = cv2.COLOR_BGR2GRAY if image.shape[2] == 3 else cv2.COLOR_BGRA2GRAY
            gray = cv2.cvtColor(np.ascontiguousarray(image), code)
        else:
            raise InvalidImage(
                "image arrays must be 2-D or HxWx1 gray, HxWx3 BGR or HxWx4 BGRA, "
                f"got shape {image.shape}"
            )
        gray = np.ascontiguousarray(to_uint8(gray, bit_depth))
    else:
        raise InvalidImage(f"expected an image path or a numpy array, got {type(image).__name__}")
    if gray.shape[0] < min_size[0] or gray.shape[1] < min_size[1]:
        raise InvalidImage(
            f"image of {gray.shape[0]}x{gray.shape[1]} px is smaller than "
            f"{min_size[0]}x{min_size[1]}"
        )
    return gray


def write_image(path: str | os.PathLike, image: np.ndarray, params: tuple[int, ...] = ()) -> Path:
    """Write `image` to `path` atomically, in the format its extension names.

    Encoded in memory and written by Python (OpenCV's own file functions crash on a name
    that is not valid UTF-8).

    Raises
    ------
    InvalidOutput
        OpenCV cannot encode `image` in that format.
    """
    p = Path(path)
    ok = False
    if p.suffix.isascii():  # OpenCV is given the extension alone
        try:
            ok, data = cv2.imencode(p.suffix, image, list(params))
        except cv2.error:
            ok = False
    if not ok:
        raise InvalidOutput(f"cannot encode an image as {p.suffix!r} for {str(p)!r}")
    return atomic_write_bytes(p, data.tobytes())
