"""The ``fgam synth`` command's options."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from fgam.cli import build_parser, main
from fgam.synth import FAMILIES, LOOKS, default_glare, render_scene, scene_rng


@pytest.mark.parametrize(
    "args",
    [
        ["--glare", "1.5"],
        ["--glare", "-0.1"],
        ["--glare", "nan"],
        ["--glare", "lots"],
        ["--seed", "-1"],
    ],
)
def test_bad_values_are_usage_errors(tmp_path, capsys, args):
    with pytest.raises(SystemExit) as exc:
        main(["synth", "--out", str(tmp_path / "x"), "--n", "1", *args])
    assert exc.value.code == 2
    assert "fgam synth: error: argument " + args[0] in capsys.readouterr().err
    assert not (tmp_path / "x").exists()


def test_glare_option_reaches_the_dataset(tmp_path, capsys):
    assert main(["synth", "--out", str(tmp_path), "--n", "1", "--seed", "3", "--glare", "1"]) == 0
    info = json.loads((tmp_path / "annotations.json").read_text())["info"]
    assert info["glare"] == 1.0 and info["seed"] == 3


def test_help_states_the_default_glare_and_the_choices(capsys):
    with pytest.raises(SystemExit):
        build_parser().parse_args(["synth", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert f"{default_glare('shelf')} standard, {default_glare('shelf', 'harsh')} harsh" in text
    assert default_glare("plate") == default_glare("shelf")
    assert default_glare("plate", "harsh") == default_glare("shelf", "harsh")
    assert "{" + ",".join(FAMILIES) + "}" in text and "{" + ",".join(LOOKS) + "}" in text


@pytest.mark.parametrize("args", [["--family", "sleeve"], ["--look", "grim"]])
def test_unknown_family_or_look_is_a_usage_error(tmp_path, capsys, args):
    with pytest.raises(SystemExit) as exc:
        main(["synth", "--out", str(tmp_path / "x"), "--n", "1", *args])
    assert exc.value.code == 2
    assert "invalid choice" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()


def test_family_and_look_reach_the_dataset(tmp_path, capsys):
    out = tmp_path / "d"
    assert (
        main(["synth", "--out", str(out), "--n", "1", "--family", "plate", "--look", "harsh"]) == 0
    )
    info = json.loads((out / "annotations.json").read_text())["info"]
    assert info["family"] == "plate" and info["look"] == "harsh" and "glare" not in info
    scene = render_scene(scene_rng(0, 0), family="plate", look="harsh")
    assert np.array_equal(cv2.imread(str(out / "images" / "0000.png"), 0), scene.image)


def test_a_size_out_of_range_leaves_no_folder(tmp_path, capsys):
    for size in ("300x720", "50000x50000"):
        out = tmp_path / size
        assert main(["synth", "--out", str(out), "--n", "1", "--size", size]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and "at most (8192, 8192)" in err[0]
        assert not out.exists()


def test_an_interrupted_run_leaves_no_labels_out_of_step_with_its_images(
    tmp_path, capsys, monkeypatch
):
    import fgam.synth

    out = tmp_path / "d"
    assert main(["synth", "--out", str(out), "--n", "3", "--seed", "3"]) == 0
    rendered = []

    def render(*args, **kwargs):  # a run of another seed, stopped at its third image
        if len(rendered) == 2:
            raise KeyboardInterrupt
        rendered.append(1)
        return render_scene(*args, **kwargs)

    monkeypatch.setattr(fgam.synth, "render_scene", render)
    assert main(["synth", "--out", str(out), "--n", "3", "--seed", "4"]) == 130
    # seed 4's first two images over seed 3's, and no annotations.json claiming seed 3's labels
    assert np.array_equal(
        cv2.imread(str(out / "images" / "0000.png"), 0), render_scene(scene_rng(4, 0)).image
    )
    assert not (out / "annotations.json").exists()


def test_a_file_in_the_way_of_the_output_folder_is_named(tmp_path, capsys):
    (tmp_path / "f").write_text("x")
    assert main(["synth", "--out", str(tmp_path / "f"), "--n", "1"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "is a file, not a folder" in err[0]


def test_a_rerun_removes_the_split_files_of_the_labels_it_replaces(tmp_path, capsys):
    out = tmp_path / "d"
    assert main(["synth", "--out", str(out), "--n", "3", "--seed", "3"]) == 0
    assert main(["split", str(out / "annotations.json"), "--test", "1"]) == 0
    (out / "mine-train.json").write_text("{}")  # a split of the user's own naming stays
    capsys.readouterr()
    assert main(["synth", "--out", str(out), "--n", "3", "--seed", "4"]) == 0
    said = capsys.readouterr().out
    for part in ("train", "test"):
        assert not (out / f"annotations-{part}.json").exists()
        assert f"annotations-{part}.json" in said
    assert (out / "mine-train.json").exists()
    # nothing to remove, nothing said
    assert main(["synth", "--out", str(out), "--n", "1", "--seed", "4"]) == 0
    assert "removed" not in capsys.readouterr().out
