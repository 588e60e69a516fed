"""benchmarks/synth_template_ceiling.py on a few small-count runs."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import pytest

SCRIPT = Path(__file__).resolve().parents[1] / "benchmarks" / "synth_template_ceiling.py"


@pytest.fixture(scope="module")
def script():
    spec = importlib.util.spec_from_file_location("synth_template_ceiling", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    sys.modules["synth_template_ceiling"] = module
    try:
        spec.loader.exec_module(module)
        yield module
    finally:
        del sys.modules["synth_template_ceiling"]


def test_the_shelf_tips_are_found_by_their_own_templates(script):
    r = script.ceiling("shelf", "standard", n_train=40, n_test=2)  # 40: every orientation
    assert r["points"] == 4 and r["templates"] >= 1
    assert r["share_off"] == 0.0 and r["mean_error_px"] < 2.0


def test_main_prints_a_row_per_family(script, capsys):
    assert script.main(["--family", "plate", "--train", "3", "--test", "1"]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert len(lines) == 2 and lines[1].startswith("plate   standard")
    with pytest.raises(SystemExit):
        script.main(["--train", "0"])
