"""File names that are not valid UTF-8 (a file system allows any bytes but '/' and NUL).

OpenCV's own file functions crash the process on such a name, so fgam reads and writes
image files itself; these run the commands in a subprocess, where a crash is a signal.
"""

import os
import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from fgam import Localizer
from fgam.modeldir import default_model_dir

pytestmark = pytest.mark.skipif(
    sys.platform != "linux", reason="names that are not UTF-8 need a Linux file system"
)


def odd(folder: Path, name: bytes) -> bytes:
    """The path `folder` / `name` as bytes (the name holds a byte UTF-8 never starts)."""
    return os.fsencode(folder) + b"/" + name


def fgam(*args: bytes | str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "fgam.cli", *args],
        capture_output=True,
        encoding="utf-8",
        errors="replace",  # the commands print the names as they are
        timeout=300,
    )


def test_synth_localize_and_draw_with_such_names(tmp_path):
    data, model, overlay = (
        odd(tmp_path, b"data\xff"),
        odd(tmp_path, b"model\xff"),
        odd(tmp_path, b"overlay\xff.png"),
    )
    out = fgam("synth", "--out", data, "--n", "1", "--seed", "3")
    assert out.returncode == 0, out.stderr
    shutil.copytree(default_model_dir(), os.fsdecode(model))
    image = data + b"/images/0000.png"
    out = fgam("localize", image, "--model", model, "--draw", overlay)
    assert out.returncode == 0, out.stderr
    assert "point 1:" in out.stdout
    drawn = cv2.imdecode(np.fromfile(os.fsdecode(overlay), np.uint8), cv2.IMREAD_COLOR)
    assert drawn.shape == (1024, 1280, 3)
    # the same model, loaded from that name in the API
    assert Localizer.load(os.fsdecode(model)).k == 2


def test_an_extension_that_is_not_ascii_is_a_one_line_error(tmp_path):
    fgam("synth", "--out", str(tmp_path / "d"), "--n", "1")
    out = fgam("localize", str(tmp_path / "d/images/0000.png"), "--draw", odd(tmp_path, b"o.\xff"))
    assert out.returncode == 2
    assert out.stderr.startswith("fgam localize: error: cannot write an overlay to ")
    assert len(out.stderr.strip().splitlines()) == 1
    assert os.listdir(tmp_path) == ["d"]


def test_localize_keeps_libjpegs_warnings_off_stderr(tmp_path):
    fgam("synth", "--out", str(tmp_path / "d"), "--n", "1", "--seed", "3")
    gray = cv2.imdecode(np.fromfile(tmp_path / "d/images/0000.png", np.uint8), 0)
    jpeg = bytearray(cv2.imencode(".jpg", gray, [cv2.IMWRITE_JPEG_QUALITY, 95])[1].tobytes())
    jpeg[jpeg.find(b"JFIF\x00") + 5] = 7  # libjpeg: "Warning: unknown JFIF revision number 7.01"
    image = odd(tmp_path, b"warned\xff.jpg")
    with open(image, "wb") as f:
        f.write(jpeg)
    out = fgam("localize", image)
    assert out.returncode in (0, 3), out.stderr  # 3: an alarm
    assert "point 1:" in out.stdout
    assert out.stderr == ""
