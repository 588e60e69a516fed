"""benchmarks/synth_template_ceiling.py on a few small-count runs."""

from __future__ import annotations

import pytest
from _scripts import benchmark_script


@pytest.fixture(scope="module")
def script():
    with benchmark_script("synth_template_ceiling") as module:
        yield module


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
