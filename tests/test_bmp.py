"""The camera's BMPs read straight from their bytes: the same pixels as OpenCV, or None."""

import struct

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from fgam.imageio import gray_bmp, read_image
from fgam.serve import decode as decode_module
from fgam.serve.decode import decode_image


def bmp8(image: np.ndarray) -> bytearray:
    """`image` as OpenCV writes an 8-bit gray BMP (Windows 3 header, 256-entry gray palette)."""
    ok, data = cv2.imencode(".bmp", image)
    assert ok
    out = bytearray(data.tobytes())
    assert struct.unpack_from("<I", out, 14)[0] == 40  # the Windows 3 info header
    assert struct.unpack_from("<H", out, 28)[0] == 8
    return out


def set_palette(data: bytearray, levels: np.ndarray, blue: np.ndarray | None = None) -> None:
    """Rewrite the palette of a :func:`bmp8` file: entry i becomes gray level ``levels[i]``
    (its blue ``blue[i]`` where given: a colour palette)."""
    palette = np.zeros((256, 4), np.uint8)
    palette[:, 0] = levels if blue is None else blue
    palette[:, 1] = palette[:, 2] = levels
    data[54 : 54 + 1024] = palette.tobytes()


def opencv(data: bytes | bytearray) -> np.ndarray:
    return cv2.imdecode(np.frombuffer(bytes(data), np.uint8), cv2.IMREAD_GRAYSCALE)


@settings(max_examples=60, deadline=None)
@given(
    height=st.integers(1, 40),
    width=st.integers(1, 67),
    palette=st.sampled_from(["identity", "inverted", "shuffled"]),
    top_down=st.booleans(),
    seed=st.integers(0, 2**32 - 1),
)
def test_the_pixels_are_those_opencv_decodes(height, width, palette, top_down, seed):
    rng = np.random.default_rng(seed)
    image = rng.integers(0, 256, (height, width), dtype=np.uint8)
    data = bmp8(image)
    if palette == "inverted":
        set_palette(data, 255 - np.arange(256, dtype=np.uint8))
    elif palette == "shuffled":
        set_palette(data, rng.permutation(256).astype(np.uint8))
    if top_down:  # rows stored first to last, flagged by a negative height
        stride = (width + 3) // 4 * 4
        rows = np.frombuffer(bytes(data[1078:]), np.uint8).reshape(height, stride)
        data[1078:] = rows[::-1].tobytes()
        struct.pack_into("<i", data, 22, -height)
    out = gray_bmp(data)
    assert out is not None and out.dtype == np.uint8 and out.flags.c_contiguous
    assert out.flags.writeable  # its own pixels, never a view of the file's bytes
    assert not np.shares_memory(out, np.frombuffer(data, np.uint8))
    np.testing.assert_array_equal(out, opencv(data))
    if palette == "identity":
        np.testing.assert_array_equal(out, image)


def test_a_v5_header_is_read_as_opencv_reads_it():
    image = np.arange(35 * 9, dtype=np.uint32).reshape(9, 35).astype(np.uint8)
    old = bmp8(image)
    stride = (35 + 3) // 4 * 4
    offset = 14 + 124 + 1024
    info = struct.pack("<IiiHHIIiiII", 124, 35, 9, 1, 8, 0, stride * 9, 2835, 2835, 256, 0)
    info += bytes(124 - len(info))
    body = info + bytes(old[54 : 54 + 1024]) + bytes(old[1078:])
    data = b"BM" + struct.pack("<IHHI", 14 + len(body), 0, 0, offset) + body
    out = gray_bmp(data)
    np.testing.assert_array_equal(out, image)
    np.testing.assert_array_equal(out, opencv(data))


def _colour_palette(data: bytearray) -> bytearray:
    set_palette(data, np.arange(256, dtype=np.uint8), blue=np.zeros(256, np.uint8))
    return data


def _compressed(data: bytearray) -> bytearray:
    struct.pack_into("<I", data, 30, 1)  # BI_RLE8
    return data


def _sixteen_colours(data: bytearray) -> bytearray:
    struct.pack_into("<I", data, 46, 16)
    return data


@pytest.mark.parametrize(
    "make",
    [
        lambda img: bytearray(cv2.imencode(".bmp", np.dstack([img] * 3))[1].tobytes()),
        lambda img: _colour_palette(bmp8(img)),
        lambda img: _compressed(bmp8(img)),
        lambda img: _sixteen_colours(bmp8(img)),
        lambda img: bmp8(img)[:-3],
        lambda img: bytearray(cv2.imencode(".png", img)[1].tobytes()),
        lambda img: bmp8(img)[:40],
    ],
    ids=[
        "24-bit",
        "colour palette",
        "RLE8",
        "16 colours",
        "pixels cut short",
        "PNG",
        "header only",
    ],
)
def test_other_files_are_left_to_opencv(make):
    image = np.tile(np.arange(0, 240, 16, dtype=np.uint8), (6, 1))
    assert gray_bmp(make(image)) is None


def test_the_server_and_read_image_take_the_camera_bmp_without_opencv(tmp_path, monkeypatch):
    image = np.random.default_rng(3).integers(0, 256, (48, 61), dtype=np.uint8)
    data = bytes(bmp8(image))
    colour = bytes(_colour_palette(bmp8(image)))
    expected_colour = opencv(colour)
    (tmp_path / "a.bmp").write_bytes(data)

    def no_opencv(*args, **kwargs):
        raise AssertionError("handed to cv2.imdecode")

    with monkeypatch.context() as m:
        m.setattr(decode_module.cv2, "imdecode", no_opencv)
        np.testing.assert_array_equal(decode_image(data).gray, image)
        np.testing.assert_array_equal(read_image(tmp_path / "a.bmp"), image)
    # A BMP the fast path leaves is decoded by OpenCV, as before.
    np.testing.assert_array_equal(decode_image(colour).gray, expected_colour)
    (tmp_path / "c.bmp").write_bytes(colour)
    bgr = cv2.imdecode(np.frombuffer(colour, np.uint8), cv2.IMREAD_UNCHANGED)
    assert bgr.ndim == 3
    np.testing.assert_array_equal(
        read_image(tmp_path / "c.bmp"), cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY)
    )
