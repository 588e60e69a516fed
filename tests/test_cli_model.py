"""The commands that use the bundled model."""

import json

import cv2

from fgam.cli import main


def test_localize_json_and_draw(tmp_path, scenes, capsys):
    png = tmp_path / "s.png"
    cv2.imwrite(str(png), scenes[0].image)
    overlay = tmp_path / "overlay.png"
    code = main(["localize", str(png), "--json", "--draw", str(overlay)])
    out = json.loads(capsys.readouterr().out)
    assert code == 0
    assert out["ok"] is True and len(out["points"]) == 2 and out["image"] == str(png)
    img = cv2.imread(str(overlay))
    assert img is not None and img.shape == (1024, 1280, 3)


def test_localize_json_gives_a_line_per_image_as_each_is_done(tmp_path, scenes, capsys):
    first, second, broken = tmp_path / "a.png", tmp_path / "b.png", tmp_path / "c.png"
    cv2.imwrite(str(first), scenes[0].image)
    cv2.imwrite(str(second), scenes[1].image)
    assert main(["localize", str(first), str(second), "--json"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert [json.loads(line)["image"] for line in lines] == [str(first), str(second)]
    assert all(json.loads(line)["ok"] for line in lines)
    # A file that turns out unreadable is named, with its line, and the others are done.
    broken.write_bytes(first.read_bytes()[:200])
    assert main(["localize", str(first), str(broken), str(second), "--json"]) == 2
    captured = capsys.readouterr()
    lines = [json.loads(line) for line in captured.out.splitlines()]
    assert [line["image"] for line in lines] == [str(first), str(broken), str(second)]
    assert lines[0]["ok"] and lines[2]["ok"] and "could not be decoded" in lines[1]["error"]
    err = captured.err.strip().splitlines()
    assert len(err) == 1 and str(broken) in err[0] and "Traceback" not in captured.err
    # and so in text
    assert main(["localize", str(broken), str(second)]) == 2
    captured = capsys.readouterr()
    assert f"{second}: ok" in captured.out and str(broken) in captured.err


def test_localize_alarm_exit_status(tmp_path, capsys):
    import numpy as np

    png = tmp_path / "blank.png"
    cv2.imwrite(str(png), np.full((1024, 1280), 80, np.uint8))
    code = main(["localize", str(png)])
    assert code == 3
    assert "ALARM" in capsys.readouterr().out


def test_demo_prints_points_and_writes_overlay(tmp_path, capsys):
    out_png = tmp_path / "demo.png"
    code = main(["demo", "--out", str(out_png)])
    text = capsys.readouterr().out
    assert code == 0, text
    assert "point 0" in text and "point 1" in text
    assert "median of 5 warm calls" in text and "first (cold) call: total=" in text
    assert cv2.imread(str(out_png)) is not None


def test_localize_warns_once_per_size_when_the_camera_is_not_the_models(tmp_path, capsys):
    import numpy as np

    from fgam.types import camera_mismatch

    same, small, other = tmp_path / "same.png", tmp_path / "small.png", tmp_path / "small2.png"
    cv2.imwrite(str(same), np.full((1024, 1280), 80, np.uint8))
    cv2.imwrite(str(small), np.full((512, 640), 80, np.uint8))
    cv2.imwrite(str(other), np.full((512, 640), 90, np.uint8))
    assert main(["localize", str(same)]) == 3
    assert capsys.readouterr().err == ""
    assert main(["localize", str(small), str(other), str(same)]) == 3
    err = capsys.readouterr().err.splitlines()
    assert err == [
        f"fgam localize: warning: {small}: the image is 512x640, the model was trained on "
        "1024x1280 images: expect alarms (train a model on this camera's images)"
    ]
    assert camera_mismatch((1024, 1280), (1024, 1280)) is None
    assert "1080x1920" in camera_mismatch((1080, 1920, 3), (1024, 1280))
    # an image smaller than the templates: the error alone, no warning before it
    tiny = tmp_path / "tiny.png"
    cv2.imwrite(str(tiny), np.full((20, 20), 80, np.uint8))
    assert main(["localize", str(tiny)]) == 2
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 1 and "smaller than 40x40" in err[0], err


def test_evaluate_warns_when_the_images_are_not_the_models_camera(tmp_path, capsys):
    from fgam.synth import write_synthetic_dataset

    data = write_synthetic_dataset(tmp_path / "s", 2, seed=3, size=(512, 640))
    assert main(["evaluate", "--data", str(data), "--no-references"]) == 0
    err = [line for line in capsys.readouterr().err.splitlines() if "warning" in line]
    assert err == [
        "fgam evaluate: warning: 2 of the 2 images are 512x640, the model was trained on "
        "1024x1280 images: expect alarms (train a model on this camera's images)"
    ]


def test_localize_names_an_empty_path(capsys):
    assert main(["localize", ""]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["fgam localize: error: '' is an empty path, not an image file"]
