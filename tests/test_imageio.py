import os
import struct
import zlib

import cv2
import numpy as np
import pytest

from fgam.errors import InvalidImage
from fgam.imageio import MAX_PIXELS, as_gray, header_size, read_image, to_uint8


@pytest.fixture
def gray():
    rng = np.random.default_rng(0)
    return rng.integers(0, 256, (48, 64), dtype=np.uint8)


@pytest.mark.parametrize("suffix", [".png", ".bmp", ".tif", ".tiff"])
def test_lossless_formats_round_trip(tmp_path, gray, suffix):
    path = tmp_path / f"img{suffix}"
    assert cv2.imwrite(str(path), gray)
    np.testing.assert_array_equal(read_image(path), gray)
    np.testing.assert_array_equal(as_gray(path), gray)


def test_jpeg_is_read_close(tmp_path):
    img = np.tile(np.linspace(0, 255, 64, dtype=np.uint8), (48, 1))
    path = tmp_path / "img.jpg"
    assert cv2.imwrite(str(path), img, [cv2.IMWRITE_JPEG_QUALITY, 98])
    out = read_image(path)
    assert out.shape == img.shape and out.dtype == np.uint8
    assert np.abs(out.astype(int) - img).mean() < 2


def test_16_bit_png_is_scaled_by_its_bit_depth(tmp_path, gray):
    twelve_bit = gray.astype(np.uint16) << 4  # a 12-bit camera
    twelve_bit[0, 0] = 4095
    path = tmp_path / "img16.png"
    assert cv2.imwrite(str(path), twelve_bit)
    out = read_image(path)
    np.testing.assert_array_equal(out, np.rint(twelve_bit * (255 / 4095)).astype(np.uint8))
    assert out[0, 0] == 255
    assert np.abs(out.astype(int) - gray)[1:].max() <= 1


def test_colour_file_becomes_gray(tmp_path, gray):
    bgr = np.dstack([gray, gray, gray])
    path = tmp_path / "c.png"
    cv2.imwrite(str(path), bgr)
    np.testing.assert_array_equal(read_image(path), gray)


def test_bgr_array_becomes_gray(gray):
    bgr = np.dstack([gray, gray, gray])
    np.testing.assert_array_equal(as_gray(bgr), gray)


def test_non_contiguous_array_is_accepted(gray):
    view = gray[:, ::2]
    out = as_gray(view)
    assert out.flags.c_contiguous
    np.testing.assert_array_equal(out, view)


@pytest.mark.parametrize(
    "bad, match",
    [
        (np.zeros((4, 4), np.float32), "uint8"),
        (np.zeros((4, 4, 4), np.uint8), "shape"),
        (np.zeros((4,), np.uint8), "shape"),
        ([[1, 2], [3, 4]], "list"),
        (None, "NoneType"),
    ],
)
def test_bad_arrays_are_rejected(bad, match):
    with pytest.raises(InvalidImage, match=match):
        as_gray(bad)


def test_too_small_is_rejected(gray):
    with pytest.raises(InvalidImage, match="smaller than"):
        as_gray(gray, min_size=(100, 100))


def test_missing_and_corrupt_files(tmp_path):
    with pytest.raises(InvalidImage, match="does not exist"):
        read_image(tmp_path / "nope.png")
    bad = tmp_path / "bad.png"
    bad.write_bytes(b"not an image at all")
    with pytest.raises(InvalidImage, match="could not be decoded"):
        read_image(bad)
    txt = tmp_path / "notes.txt"
    txt.write_text("x")
    with pytest.raises(InvalidImage, match="could not be decoded"):
        read_image(txt)


def test_to_uint8_rejects_other_dtypes():
    with pytest.raises(InvalidImage, match="float64 is not supported"):
        to_uint8(np.zeros((2, 2)))


def test_a_directory_is_not_an_image(tmp_path):
    from fgam.errors import InvalidImage
    from fgam.imageio import as_gray

    with pytest.raises(InvalidImage, match="is a directory"):
        as_gray(tmp_path)


def _chunk(kind: bytes, data: bytes, crc: int | None = None) -> bytes:
    crc = zlib.crc32(kind + data) if crc is None else crc
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", crc)


def _with_chunk_after_ihdr(png: bytes, chunk: bytes) -> bytes:
    return png[:33] + chunk + png[33:]  # signature (8) + IHDR (25)


def test_a_header_claiming_a_huge_image_is_refused_before_decoding(tmp_path):
    ihdr = struct.pack(">IIBBBBB", 100_000, 100_000, 8, 0, 0, 0, 0)
    png = b"\x89PNG\r\n\x1a\n" + _chunk(b"IHDR", ihdr) + _chunk(b"IDAT", zlib.compress(b"\0" * 99))
    path = tmp_path / "huge.png"
    path.write_bytes(png + _chunk(b"IEND", b""))
    with pytest.raises(InvalidImage, match=r"declares 100000x100000 px, more than the"):
        read_image(path)
    assert MAX_PIXELS == 64 * 1024 * 1024


@pytest.mark.parametrize("ext", [".png", ".bmp", ".tif", ".jpg"])
def test_header_size_reads_every_format(gray, ext):
    assert header_size(cv2.imencode(ext, gray)[1].tobytes()) == (64, 48)
    assert header_size(b"GIF89a" + bytes(20)) is None
    assert header_size(b"\x89PNG\r\n\x1a\n") is None  # too short to hold the size


@pytest.mark.parametrize("shape", [(0, 0, 3), (0, 0), (0, 7), (7, 0), (0, 5, 3)])
def test_empty_arrays_are_invalid_images(shape):
    with pytest.raises(InvalidImage, match="empty"):
        as_gray(np.zeros(shape, np.uint8))


def test_decoder_warnings_stay_off_stderr(tmp_path, gray, capfd):
    png = cv2.imencode(".png", gray)[1].tobytes()
    warned = tmp_path / "bad-text-crc.png"  # libpng: "tEXt: CRC error", and decodes
    warned.write_bytes(_with_chunk_after_ihdr(png, _chunk(b"tEXt", b"k\0v", crc=1)))
    np.testing.assert_array_equal(read_image(warned), gray)
    broken = bytearray(png)
    at = png.find(b"IDAT")
    broken[at + 4 + struct.unpack(">I", png[at - 4 : at])[0]] ^= 0xFF  # the IDAT's CRC
    path = tmp_path / "bad-idat-crc.png"
    path.write_bytes(bytes(broken))
    with pytest.raises(InvalidImage, match="libpng error: IDAT: CRC error"):
        read_image(path)
    assert capfd.readouterr().err == ""


def test_other_writers_lines_are_written_back(capfd):
    from fgam.imageio import _decoder_messages

    with _decoder_messages() as messages:
        os.write(2, b"libpng warning: iCCP: known incorrect sRGB profile\nanother thread\n")
    assert messages == ["libpng warning: iCCP: known incorrect sRGB profile"]
    assert capfd.readouterr().err == "another thread\n"


def test_a_jpeg_with_stray_bytes_before_a_marker_still_gives_its_size(gray):
    data = cv2.imencode(".jpg", gray)[1].tobytes()
    app0_end = 4 + struct.unpack(">H", data[4:6])[0]  # SOI, then APP0 and its length
    stray = data[:app0_end] + b"\x00" + data[app0_end:]  # libjpeg skips the byte
    assert header_size(stray) == header_size(data) == (64, 48)
    assert cv2.imdecode(np.frombuffer(stray, np.uint8), 0).shape == (48, 64)


def test_a_format_without_a_size_in_its_header_is_held_to_max_pixels(tmp_path, monkeypatch):
    import fgam.imageio

    path = tmp_path / "big.webp"
    path.write_bytes(cv2.imencode(".webp", np.zeros((40, 50), np.uint8))[1].tobytes())
    assert header_size(path.read_bytes()) is None
    assert read_image(path).shape == (40, 50)
    monkeypatch.setattr(fgam.imageio, "MAX_PIXELS", 1999)
    with pytest.raises(InvalidImage, match="is 50x40 px, more than the 1999 px"):
        read_image(path)


def test_files_that_are_not_readable_images_are_invalid_images(tmp_path):
    import fgam.imageio

    huge = tmp_path / "huge.png"
    with open(huge, "wb") as f:  # sparse: no disk used
        f.truncate(fgam.imageio.MAX_FILE_BYTES + 1)
    with pytest.raises(InvalidImage, match="more than the 536870912"):
        read_image(huge)
    with pytest.raises(InvalidImage, match="File name too long"):
        read_image(tmp_path / ("x" * 5000))
    with pytest.raises(InvalidImage, match="embedded null"):
        read_image("a\x00b.png")
    if hasattr(os, "mkfifo"):
        fifo = tmp_path / "pipe.png"
        os.mkfifo(fifo)
        with pytest.raises(InvalidImage, match="is not a regular file"):
            read_image(fifo)


def _with_orientation(jpeg: bytes, orientation: int) -> bytes:
    """`jpeg` with an EXIF segment holding one tag: Orientation (0x0112)."""
    ifd = struct.pack("<H", 1) + struct.pack("<HHIHH", 0x0112, 3, 1, orientation, 0)
    tiff = b"II*\x00" + struct.pack("<I", 8) + ifd + struct.pack("<I", 0)
    app1 = b"Exif\x00\x00" + tiff
    return jpeg[:2] + b"\xff\xe1" + struct.pack(">H", len(app1) + 2) + app1 + jpeg[2:]


def test_a_jpegs_exif_orientation_is_applied_as_the_server_applies_it(tmp_path):
    from fgam.serve.decode import decode_image

    gray = np.zeros((48, 64), np.uint8)
    gray[:8, :16] = 255  # a bright block in the top-left corner
    plain = cv2.imencode(".jpg", gray, [cv2.IMWRITE_JPEG_QUALITY, 100])[1].tobytes()
    for orientation, expected in ((3, np.rot90(gray, 2)), (6, np.rot90(gray, -1))):
        path = tmp_path / f"o{orientation}.jpg"
        path.write_bytes(_with_orientation(plain, orientation))
        img = read_image(path)
        assert img.shape == expected.shape
        assert np.abs(img.astype(int) - expected).max() < 40
        assert np.array_equal(img, decode_image(path.read_bytes()).gray)
