import json
import re
import subprocess
import sys
from pathlib import Path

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
    # the package's metadata says the same (a newer build must install over an older one)
    pyproject = (Path(__file__).parents[1] / "pyproject.toml").read_text()
    assert re.search(r'^version = "([^"]+)"$', pyproject, re.M).group(1) == __version__


def test_help_lists_every_command():
    out = run("--help")
    assert out.returncode == 0
    for cmd in ("localize", "demo", "synth", "split", "train", "export", "evaluate", "bench"):
        assert cmd in out.stdout


def test_missing_image_is_one_line_and_exit_2(tmp_path, capsys):
    code = main(["localize", str(tmp_path / "absent.png")])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2
    assert len(err) == 1 and "does not exist" in err[0]


def test_a_missing_image_does_not_stop_the_others(tmp_path, capsys, scenes):
    import cv2

    good = tmp_path / "good.png"
    cv2.imwrite(str(good), scenes[0].image)
    code = main(["localize", str(tmp_path / "absent.png"), str(good), "--json"])
    out = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    assert code == 2  # one could not be read
    assert out[0]["image"].endswith("absent.png") and "does not exist" in out[0]["error"]
    assert out[1]["image"] == str(good) and out[1]["ok"]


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


def test_synth_size_renders_another_field_of_view(tmp_path, capsys):
    import cv2

    data = tmp_path / "wide"
    assert main(["synth", "--out", str(data), "--n", "1", "--seed", "5", "--size", "400x720"]) == 0
    record = json.loads((data / "annotations.json").read_text())["images"][0]
    assert (record["height"], record["width"]) == (400, 720)
    assert cv2.imread(str(data / record["file_name"]), cv2.IMREAD_UNCHANGED).shape == (400, 720)
    capsys.readouterr()
    assert main(["synth", "--out", str(tmp_path / "small"), "--n", "1", "--size", "300x720"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "at least (400, 400)" in err[0]
    assert not (tmp_path / "small" / "annotations.json").exists()
    with pytest.raises(SystemExit) as exc:
        main(["synth", "--out", str(tmp_path / "x"), "--size", "wide"])
    assert exc.value.code == 2 and "HEIGHTxWIDTH" in capsys.readouterr().err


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
    assert "is a directory, not an image file" in out.stderr
    assert len(out.stderr.strip().splitlines()) == 1


# Runs the fgam command in this interpreter, then prints the training-side modules loaded.
_GUARD = """
import json, sys
from fgam.cli import main
try:
    code = main(sys.argv[1:])
except SystemExit as exc:
    code = exc.code
loaded = sorted(m for m in sys.modules if m.split(".")[0] == "torch" or m.startswith("fgam.train"))
print("TRAINING-SIDE " + json.dumps(loaded))
sys.exit(code)
"""


def _training_side_loaded(*args):
    out = subprocess.run(
        [sys.executable, "-c", _GUARD, *args], capture_output=True, text=True, timeout=300
    )
    lines = [x for x in out.stdout.splitlines() if x.startswith("TRAINING-SIDE ")]
    assert lines, out.stderr
    line = lines[-1]
    return out, json.loads(line.split(" ", 1)[1])


def test_runtime_commands_never_import_torch_or_fgam_train(tmp_path):
    import cv2
    import numpy as np

    png = tmp_path / "blank.png"
    cv2.imwrite(str(png), np.full((1024, 1280), 80, np.uint8))
    for args, status in [
        (["--help"], 0),
        (["localize", str(png), "--json"], 3),
        # The default baseline is built by a child interpreter with torch, not by this one.
        (["bench", "--runs", "2", "--pause-ms", "0", "--memory-calls", "2"], 0),
    ]:
        out, loaded = _training_side_loaded(*args)
        assert out.returncode == status, out.stderr
        assert loaded == [], f"fgam {args[0]} imported {loaded}"


def test_training_commands_keep_their_options():
    out, loaded = _training_side_loaded("train", "--help")
    assert out.returncode == 0 and "--data" in out.stdout and "--epochs" in out.stdout
    assert "fgam.train.cli" in loaded
    out = run("export", "--help")
    assert out.returncode == 0 and "--checkpoint" in out.stdout
    out = run("train")
    assert out.returncode == 2 and "--data" in out.stderr


@pytest.mark.parametrize("name", ["overlay", "overlay.xyz"])
def test_overlay_without_a_known_extension_is_refused_before_the_work(tmp_path, capsys, name):
    import cv2
    import numpy as np

    image = tmp_path / "x.png"
    cv2.imwrite(str(image), np.zeros((64, 64), np.uint8))
    out = tmp_path / name
    # No model: were the overlay checked after localizing, the model's error would come first.
    for argv in (
        ["localize", str(image), "--draw", str(out), "--model", str(tmp_path)],
        ["demo", "--out", str(out), "--model", str(tmp_path)],
    ):
        code = main(argv)
        err = capsys.readouterr().err.strip().splitlines()
        assert code == 2 and len(err) == 1, err
        assert "cannot write an overlay" in err[0] and "name it .png" in err[0]
    assert list(tmp_path.iterdir()) == [image]


def test_overlay_api_raises_a_typed_error(tmp_path):
    from fgam.draw import write_overlay
    from fgam.errors import InvalidOutput

    with pytest.raises(InvalidOutput, match="the name has no extension"):
        write_overlay(tmp_path / "out", None, None)  # checked before anything is drawn
    blocker = tmp_path / "a-file"
    blocker.write_bytes(b"")
    with pytest.raises(InvalidOutput, match="is not a directory"):
        write_overlay(blocker / "out.png", None, None)


def test_unwritable_report_fails_before_the_evaluation(tmp_path, capsys):
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    # The dataset does not exist either: the report's error must come first.
    code = main(
        ["evaluate", "--data", str(tmp_path / "absent.json"), "--report", str(blocker / "r")]
    )
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "is not a directory" in err[0]
    code = main(["evaluate", "--data", str(tmp_path / "absent.json"), "--report", str(blocker)])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and "exists and is not a directory" in err[0]


def test_a_long_alarm_is_wrapped_within_the_overlay():
    import numpy as np

    from fgam.draw import draw_result
    from fgam.types import Result

    def red_rows(alarm: str) -> np.ndarray:
        result = Result((), False, alarm, (), (), {"total": 1.0}, (200, 400), 2)
        img = draw_result(np.full((200, 400), 128, np.uint8), result)
        red = (img[..., 2] > 150) & (img[..., 1] < 100)  # the banner's alarm text
        return np.flatnonzero(red.any(axis=1))

    assert red_rows("0 of 2 points found").max() < 26  # one line
    long = "1 of 2 points found; " + "ROI around (562, 430) rejected: overexposed; " * 6
    rows = red_rows(long)
    assert rows.max() > 26 + 3 * 20  # several lines, none cut off at the right edge
