"""benchmarks/model_flops.py: the networks it profiles, and its errors."""

from __future__ import annotations

from pathlib import Path

import pytest
from _scripts import benchmark_script

pytest.importorskip("torch")

MODEL = Path(__file__).resolve().parents[1] / "models" / "default"


def _rows(out: str) -> list[list[str]]:
    return [line.split() for line in out.strip().splitlines()[1:]]


def test_it_profiles_given_inputs_and_a_model_directory_as_its_config_says(capsys):
    with benchmark_script("model_flops") as mf:
        assert mf.main(["--input-size", "128x160", "256x480", "--model", str(MODEL)]) == 0
    rows = _rows(capsys.readouterr().out)
    assert [r[:3] for r in rows[:2]] == [
        ["fgam", "0.5", "256x320"],
        ["yolov3-tiny", "1.0", "416x416"],
    ]
    small, wide, bundled = rows[2], rows[3], rows[4]
    assert small[2] == "128x160" and wide[2] == "256x480" and bundled[2] == "256x320"
    assert bundled[-1] == str(MODEL)
    # the same network at each input: the same parameters, FLOPs in proportion to the pixels
    assert small[3] == wide[3] == bundled[3] == rows[0][3]
    flops = {r[2]: float(r[4]) for r in (small, wide, bundled)}
    assert flops["256x320"] / flops["128x160"] == pytest.approx(4.0, rel=0.01)
    assert flops["256x480"] / flops["256x320"] == pytest.approx(1.5, rel=0.01)


@pytest.mark.parametrize(
    "argv, message",
    [
        (
            ["--input-size", "250x320"],
            "fgam needs input sides that are multiples of 8, got 250x320",
        ),
        (["--model", "/nonexistent/model"], "does not exist"),
    ],
)
def test_bad_inputs_and_models_are_one_line_errors(argv, message, capsys):
    with benchmark_script("model_flops") as mf:
        assert mf.main(argv) == 2
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1 and err.startswith("model_flops.py: error:")
