"""The ``fgam synth`` command's options."""

from __future__ import annotations

import json

import pytest

from fgam.cli import build_parser, main
from fgam.synth import GLARE_DEFAULT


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


def test_help_states_the_default_glare(capsys):
    with pytest.raises(SystemExit):
        build_parser().parse_args(["synth", "--help"])
    assert f"(default {GLARE_DEFAULT})" in " ".join(capsys.readouterr().out.split())
