"""The server's image decoder: a header's declared size is checked before anything is decoded."""

import struct

import numpy as np
import pytest
from _serve import encode, tiff_claiming

from fgam.errors import InvalidImage
from fgam.serve import decode as decode_module
from fgam.serve.decode import UnsupportedFormat, decode_image

SMALL = np.tile(np.arange(16, dtype=np.uint8) * 16, (8, 1))


def claiming(ext: str, width: int, height: int) -> bytes:
    """A small valid file of format `ext` whose header is rewritten to claim width x height."""
    data = bytearray(encode(SMALL, ext))
    if ext == ".png":
        data[16:24] = struct.pack(">II", width, height)
    elif ext == ".bmp":
        data[18:26] = struct.pack("<ii", width, height)
    elif ext == ".jpg":
        sof = data.index(b"\xff\xc0")
        data[sof + 5 : sof + 9] = struct.pack(">HH", height, width)
    elif ext == ".tif":
        return tiff_claiming(bytes(data), width, height)
    return bytes(data)


@pytest.mark.parametrize("ext", [".png", ".bmp", ".jpg", ".tif"])
def test_every_format_decodes_to_gray(ext):
    image = decode_image(encode(SMALL, ext))
    assert image.gray.shape == SMALL.shape and image.gray.dtype == np.uint8
    if ext != ".jpg":
        np.testing.assert_array_equal(image.gray, SMALL)


@pytest.mark.parametrize(
    "ext, size",
    [
        (".png", (100000, 100000)),
        (".bmp", (100000, 100000)),
        (".tif", (100000, 100000)),
        (".jpg", (60000, 60000)),  # JPEG stores 16-bit sizes
    ],
)
def test_a_header_claiming_a_huge_image_is_refused_before_decoding(ext, size, monkeypatch):
    body = claiming(ext, *size)

    def no_decoding(*args, **kwargs):
        raise AssertionError("the body was handed to the decoder")

    monkeypatch.setattr(decode_module.cv2, "imdecode", no_decoding)
    with pytest.raises(InvalidImage, match=rf"declares {size[0]}x{size[1]} px, more than"):
        decode_image(body)


def test_the_pixel_limit_is_the_callers(monkeypatch):
    body = encode(SMALL, ".tif")
    assert decode_image(body, max_pixels=SMALL.size).gray.shape == SMALL.shape
    with pytest.raises(InvalidImage, match=r"TIFF header declares 16x8 px, more than the 127"):
        decode_image(body, max_pixels=SMALL.size - 1)


def test_headers_without_a_size_are_refused():
    tif = encode(SMALL, ".tif")
    # The first directory's offset points past the end of the file.
    lost = tif[:4] + struct.pack("<I" if tif[:2] == b"II" else ">I", len(tif) + 100) + tif[8:]
    for body in (encode(SMALL, ".png")[:20], lost, b"BM" + bytes(10)):
        with pytest.raises(InvalidImage, match="header is truncated or malformed"):
            decode_image(body)
    with pytest.raises(InvalidImage, match=r"declares an empty image \(0x8\)"):
        decode_image(claiming(".png", 0, 8))
    with pytest.raises(UnsupportedFormat):
        decode_image(b"GIF89a" + bytes(40))
