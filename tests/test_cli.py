import subprocess
import sys

import pytest

from fgam import __version__
from fgam.cli import main


def run(*args, **kwargs):
    return subprocess.run(
        [sys.executable, "-m", "fgam.cli", *args],
        capture_output=True,
        text=True,
        timeout=300,
        **kwargs,
    )


def test_version():
    out = run("--version")
    assert out.returncode == 0
    assert out.stdout.strip() == f"fgam {__version__}"


def test_help_lists_every_command():
    out = run("--help")
    assert out.returncode == 0
    for cmd in ("localize", "demo", "synth", "split", "train", "export", "evaluate", "bench"):
        assert cmd in out.stdout


def test_missing_image_is_one_line_and_exit_2(tmp_path, capsys):
    code = main(["localize", str(tmp_path / "absent.png")])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2
    assert len(err) == 1 and "not found" in err[0]


def test_bad_model_dir_is_one_line_and_exit_2(tmp_path, capsys):
    import cv2
    import numpy as np

    image = tmp_path / "x.png"
    cv2.imwrite(str(image), np.zeros((64, 64), np.uint8))
    code = main(["localize", str(image), "--model", str(tmp_path)])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2
    assert len(err) == 1 and "fgam.json is missing" in err[0]


def test_usage_errors_exit_2():
    with pytest.raises(SystemExit) as exc:
        main(["synth", "--n", "0", "--out", "x"])
    assert exc.value.code == 2


def test_command_is_installed():
    from pathlib import Path
    from shutil import which

    beside = Path(sys.executable).parent / "fgam"
    exe = str(beside) if beside.exists() else which("fgam")
    assert exe is not None, "the fgam console script is not installed"
    out = subprocess.run([exe, "--version"], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0 and __version__ in out.stdout


def test_split_refuses_to_overwrite_its_own_files(tmp_path, capsys):
    data = tmp_path / "synth"
    assert main(["synth", "--out", str(data), "--n", "3", "--seed", "5"]) == 0
    ann = data / "annotations.json"
    before = ann.read_bytes()
    same = tmp_path / "both.json"
    code = main(
        ["split", str(ann), "--test", "1", "--out-train", str(same), "--out-test", str(same)]
    )
    assert code == 2 and "three different files" in capsys.readouterr().err
    assert not same.exists()
    code = main(["split", str(ann), "--test", "1", "--out-train", str(ann)])
    assert code == 2 and ann.read_bytes() == before


def test_bad_tolerance_and_a_directory_as_image_are_one_line_errors(tmp_path):
    out = run("evaluate", "--data", "x.json", "--tol", "-1")
    assert out.returncode == 2 and "positive number" in out.stderr
    out = run("localize", str(tmp_path))
    assert out.returncode == 2
    assert "not image files but directories" in out.stderr
    assert len(out.stderr.strip().splitlines()) == 1
