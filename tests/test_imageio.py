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
        (np.zeros((4, 4, 2), np.uint8), "shape"),
        (np.zeros((4, 4, 5), np.uint8), "shape"),
        (np.zeros((2, 4, 4, 1), np.uint8), "shape"),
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


@pytest.mark.parametrize("ext", [".png", ".bmp", ".tif", ".jpg", ".gif", ".webp"])
def test_header_size_reads_every_format(gray, ext):
    image = np.dstack([gray] * 3) if ext == ".gif" else gray  # OpenCV writes colour GIFs
    assert header_size(cv2.imencode(ext, image)[1].tobytes()) == (64, 48)
    assert header_size(cv2.imencode(".pgm", gray)[1].tobytes()) is None  # a format not read
    assert header_size(b"\x89PNG\r\n\x1a\n") is None  # too short to hold the size
    assert header_size(b"GIF89a\x40") is None
    assert header_size(b"RIFF\0\0\0\0WEBPVP8 " + bytes(10)) is None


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

    path = tmp_path / "big.pgm"
    path.write_bytes(cv2.imencode(".pgm", np.zeros((40, 50), np.uint8))[1].tobytes())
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


def _jpeg_libjpeg_warns_about(gray: np.ndarray, fault: str) -> bytes:
    """A JPEG of `gray` (one component) that libjpeg decodes with a warning on stderr."""
    data = bytearray(cv2.imencode(".jpg", gray, [cv2.IMWRITE_JPEG_QUALITY, 95])[1].tobytes())
    if fault == "jfif":  # "Warning: unknown JFIF revision number 7.01"
        data[data.find(b"JFIF\x00") + 5] = 7
    else:  # Ss=5 in the scan header: "Invalid SOS parameters for sequential JPEG"
        data[data.find(b"\xff\xda") + 7] = 5
    return bytes(data)


@pytest.mark.parametrize(
    "fault, said",
    [
        ("jfif", "Warning: unknown JFIF revision number 7.01"),
        ("sos", "Invalid SOS parameters for sequential JPEG"),
    ],
)
def test_libjpegs_warnings_stay_off_stderr(tmp_path, gray, capfd, caplog, fault, said):
    path = tmp_path / "warned.jpg"
    path.write_bytes(_jpeg_libjpeg_warns_about(gray, fault))
    with caplog.at_level("DEBUG", logger="fgam.imageio"):
        assert read_image(path).shape == gray.shape
    assert capfd.readouterr().err == ""
    assert said in caplog.text


def test_opencvs_messages_of_several_lines_stay_off_stderr(tmp_path, capfd):
    webp = cv2.imencode(".webp", np.zeros((40, 50), np.uint8))[1].tobytes()
    path = tmp_path / "cut.webp"
    path.write_bytes(webp[:29])  # OpenCV: "[ERROR: ...", then lines "> ..."
    with pytest.raises(InvalidImage, match="could not be decoded"):
        read_image(path)
    assert capfd.readouterr().err == ""


def test_the_decoders_messages_are_told_from_other_lines(capfd):
    from fgam.imageio import _decoder_messages

    said = (
        "[ERROR:0@0.1] global loadsave.cpp:1377 imdecode_ can't read header: error: in "
        "function 'readHeader'\n"
        "> Buffer is too small (expected: 'm_buf.total() >= WEBP_HEADER_SIZE'), where\n"
        ">     'm_buf.total()' is 29\n"
        "\n"
        "Warning: unknown JFIF revision number 7.01\n"
        "another thread\n"
        "    File 'x.py', line 1\n"  # indented, but after a line that is not OpenCV's
        "Corrupt JPEG data: 116 extraneous bytes before marker 0xd9\n"
        "Invalid value from another thread\n"
        "libpng error: PNG input buffer is incomplete\n"
    )
    with _decoder_messages() as messages:
        os.write(2, said.encode())
    assert messages == [
        "[ERROR:0@0.1] global loadsave.cpp:1377 imdecode_ can't read header: error: in "
        "function 'readHeader' > Buffer is too small (expected: 'm_buf.total() >= "
        "WEBP_HEADER_SIZE'), where > 'm_buf.total()' is 29",
        "Warning: unknown JFIF revision number 7.01",
        "Corrupt JPEG data: 116 extraneous bytes before marker 0xd9",
        "libpng error: PNG input buffer is incomplete",
    ]
    assert capfd.readouterr().err == (
        "another thread\n    File 'x.py', line 1\nInvalid value from another thread\n"
    )


def _gif_claiming(width: int, height: int) -> bytes:
    """A 1x1 GIF whose logical screen is `width` x `height`."""
    screen = b"GIF89a" + struct.pack("<HHBBB", width, height, 0x80, 0, 0) + bytes(6)
    frame = b"," + struct.pack("<HHHHB", 0, 0, 1, 1, 0) + b"\x02\x02D\x01\x00"
    return screen + frame + b";"


def _webp(chunk: bytes, payload: bytes) -> bytes:
    body = b"WEBP" + chunk + struct.pack("<I", len(payload)) + payload
    return b"RIFF" + struct.pack("<I", len(body)) + body


def _webp_claiming(chunk: bytes, width: int, height: int) -> bytes:
    """A WebP whose first chunk (VP8X, VP8L or VP8) declares `width` x `height`."""
    if chunk == b"VP8X":
        size = (width - 1).to_bytes(3, "little") + (height - 1).to_bytes(3, "little")
        return _webp(chunk, bytes(4) + size)
    if chunk == b"VP8L":
        bits = (width - 1) | (height - 1) << 14
        return _webp(chunk, b"\x2f" + struct.pack("<I", bits) + bytes(8))
    return _webp(chunk, bytes(3) + b"\x9d\x01\x2a" + struct.pack("<HH", width, height))


@pytest.mark.parametrize(
    "data, size",
    [
        (_gif_claiming(12000, 12000), (12000, 12000)),
        (_webp_claiming(b"VP8X", 16384, 16384), (16384, 16384)),
        (_webp_claiming(b"VP8L", 16384, 9000), (16384, 9000)),
        (_webp_claiming(b"VP8 ", 16383, 16383), (16383, 16383)),
    ],
    ids=["gif", "webp-vp8x", "webp-vp8l", "webp-vp8"],
)
def test_a_gif_or_webp_claiming_a_huge_image_is_refused_before_decoding(
    tmp_path, monkeypatch, data, size
):
    def no_decoding(*args, **kwargs):
        raise AssertionError("the file was handed to the decoder")

    path = tmp_path / "huge"
    path.write_bytes(data)
    assert header_size(data) == size
    monkeypatch.setattr(cv2, "imdecode", no_decoding)
    with pytest.raises(InvalidImage, match=rf"declares {size[0]}x{size[1]} px, more than the"):
        read_image(path)


def test_a_small_gif_or_webp_is_read(tmp_path, gray):
    path = tmp_path / "crafted.gif"
    path.write_bytes(_gif_claiming(3, 2))
    assert read_image(path).shape == (2, 3)
    path = tmp_path / "g.webp"
    path.write_bytes(cv2.imencode(".webp", gray, [cv2.IMWRITE_WEBP_QUALITY, 101])[1].tobytes())
    np.testing.assert_array_equal(read_image(path), gray)  # lossless
    ramp = np.tile(np.linspace(0, 255, 64).astype(np.uint8), (48, 1))
    path = tmp_path / "g.gif"  # OpenCV writes colour GIFs, of 256 colours at most
    path.write_bytes(cv2.imencode(".gif", np.dstack([ramp] * 3))[1].tobytes())
    out = read_image(path)
    assert out.shape == ramp.shape and np.abs(out.astype(int) - ramp).mean() < 16


@pytest.mark.parametrize("dtype", [np.uint8, np.uint16])
def test_one_and_four_channel_arrays_are_read_as_files_are(gray, dtype):
    image = gray.astype(dtype) * (257 if dtype == np.uint16 else 1)
    bgr = np.dstack([image, np.roll(image, 1), np.roll(image, 2)])
    bgra = np.dstack([bgr, np.full_like(image, 7)])  # the alpha plays no part
    np.testing.assert_array_equal(as_gray(image[:, :, None]), as_gray(image))
    np.testing.assert_array_equal(as_gray(bgra), as_gray(bgr))
    assert as_gray(bgra).flags.c_contiguous and as_gray(bgra).shape == gray.shape


def test_a_four_channel_array_is_bgra_as_opencv_reads_it(tmp_path, gray):
    bgra = np.dstack([gray, np.roll(gray, 1), np.roll(gray, 2), np.full_like(gray, 200)])
    path = tmp_path / "rgba.png"
    path.write_bytes(cv2.imencode(".png", bgra)[1].tobytes())
    np.testing.assert_array_equal(as_gray(bgra), read_image(path))


def test_an_empty_path_is_not_the_working_directory(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    for path in ("", b""):
        with pytest.raises(InvalidImage, match=r"^'' is an empty path, not an image file$"):
            read_image(path)
    with pytest.raises(InvalidImage, match="empty path"):
        as_gray("")
