"""benchmarks/stress_fp.py: its binomial bound, its scores, a smoke run on the bundled model."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import pytest
from _scripts import benchmark_script

from fgam.localizer import Localizer

SCRIPT = Path(__file__).resolve().parents[1] / "benchmarks" / "stress_fp.py"


@pytest.fixture(scope="module")
def stress():
    with benchmark_script("stress_fp") as module:
        yield module


def _binom_cdf(x, n, p):
    return sum(math.comb(n, k) * p**k * (1 - p) ** (n - k) for k in range(x + 1))


@pytest.mark.parametrize("fp, n", [(0, 3000), (0, 118), (1, 1200), (3, 1200), (7, 600), (5, 5)])
def test_upper_bound_is_the_exact_clopper_pearson_one(stress, fp, n):
    p = stress.fp_upper_bound(fp, n)
    if fp == n:
        assert p == 1.0
        return
    # At the bound, seeing at most fp events has probability 5 %.
    assert _binom_cdf(fp, n, p) == pytest.approx(0.05, abs=1e-9)
    if fp == 0:
        assert p == pytest.approx(1 - 0.05 ** (1 / n), rel=1e-9)
        assert p == pytest.approx(3.0 / n, rel=0.01 if n > 1000 else 0.05)


def test_upper_bound_rejects_bad_counts(stress):
    with pytest.raises(ValueError):
        stress.fp_upper_bound(3, 2)
    with pytest.raises(ValueError):
        stress.fp_upper_bound(0, 0)


def test_summarize_counts_wrong_points_by_result(stress):
    w_ok = stress.Wrong(3, 10.0, 20.0, 16.0, 0.63, 0.9, True, None, None)
    w_alarm = stress.Wrong(4, 1.0, 2.0, 300.0, 0.7, 0.88, False, "1 of 2 points found", None)
    outcomes = [
        stress.SceneOutcome(
            3, 1, 1, 1, [0.5], True, 100.0, 30.0, [w_ok], 2, 3.1, 1.0, ["rule"], 0.7, -1.4
        ),
        stress.SceneOutcome(
            4, 1, 1, 1, [0.3], False, 120.0, 40.0, [w_alarm], 1, -0.5, -0.5, ["no_roi"], -1.9, -1.2
        ),
        stress.SceneOutcome(5, 2, 0, 0, [0.2, 0.6], True, 110.0, 35.0),
    ]
    for o, share in zip(outcomes[:2], (0.9, 0.3), strict=True):  # a record per miss
        o.missed = [{"scene": o.index, "clipped": share, "cause": o.miss_causes[0]}]
    # each scene's labelled tips by exposure: the missed one and the found ones
    outcomes[0].labels_by_exposure = {"0 %": 1, "over 80 %": 1}
    outcomes[1].labels_by_exposure = {"0 %": 1, "up to 50 %": 1}
    outcomes[2].labels_by_exposure = {"0 %": 2}
    # a wrong candidate above its ROI's threshold, turned down by another safeguard
    stopped = {"scene": 3, "x": 1.0, "y": 2.0, "distance_px": 7.04, "gap": 0.7}
    outcomes[0].stopped = [{**stopped, "checks": ["glare_shift"]}]
    s = stress.summarize("plate", "harsh", outcomes, 1.0, threshold=2.4)
    assert (s.tp, s.fp, s.fn, s.points) == (4, 2, 2, 6)
    assert (s.fp_ok, s.fp_alarmed) == (1, 1)
    assert s.recall == pytest.approx(4 / 6) and s.mean_error_px == pytest.approx(0.4)
    assert s.fp_per_1000 == pytest.approx(1000 * 2 / 6)
    assert s.fp_per_1000_upper95 == pytest.approx(1000 * stress.fp_upper_bound(2, 6))
    assert s.ok_share == pytest.approx(2 / 3)
    assert s.render_ms_per_scene == pytest.approx(110.0)
    text = stress.format_table([s], 7.0)
    assert "scene 3: (10.0, 20.0) 16.0 px from a label" in text and "alarm: 1 of 2" in text
    # The closest wrong candidate over the scenes, and how far below the threshold.
    assert (s.wrong_candidates, s.top_wrong_logit, s.threshold) == (3, 3.1, 2.4)
    assert "3 wrong candidates judged, the highest at logit 3.10, 0.70 ABOVE the threshold" in text
    # ... and among those the other safeguards let past.
    assert s.top_wrong_logit_past_checks == 1.0
    assert "of those the other safeguards let past, the highest at 1.00, 1.40 below" in text
    # ... and against the threshold of each candidate's own ROI (a fill ROI's is higher).
    assert (s.top_wrong_gap, s.top_wrong_gap_past_checks) == (0.7, -1.2)
    assert "the closest at 0.70 ABOVE; past the other safeguards 1.20 below" in text
    # The misses by the stage that lost them.
    assert s.misses["rule"] == 1 and s.misses["no_roi"] == 1 and sum(s.misses.values()) == 2
    assert "plate/harsh: 2 misses: 1 no ROI holds it, 1 its candidate turned down" in text
    # ... and by the clipped share of the tip's patch, each listed.
    assert s.misses_by_exposure == {"0 %": 0, "up to 50 %": 1, "50-80 %": 0, "over 80 %": 1}
    assert "misses by the tip's clipped share: 1 up to 50 %, 1 over 80 %" in text
    # ... and each class's by the stage that lost them
    assert "    up to 50 % clipped: 1 no ROI holds it\n" in text
    assert "    over 80 % clipped: 1 its candidate turned down by the accept rule\n" in text
    # ... and the recall of each class, over the tips it holds.
    assert s.labels_by_exposure == {"0 %": 4, "up to 50 %": 1, "50-80 %": 0, "over 80 %": 1}
    assert (
        "recall by the tip's clipped share: 0 % 4 of 4 (1.000), up to 50 % 0 of 1 (0.000), "
        "over 80 % 0 of 1 (0.000)"
    ) in text
    assert [m["scene"] for m in s.missed] == [3, 4]
    # What stopped each wrong candidate that the rule alone would accept.
    assert s.stopped == [{**stopped, "checks": ["glare_shift"]}]
    assert (
        "plate/harsh: 1 wrong candidate(s) the rule alone would accept: "
        "scene 3 (7.0 px off, 0.70 above): glare_shift"
    ) in text


def test_smoke_run_on_the_bundled_model(tmp_path):
    report = tmp_path / "report"
    args = ["--n", "2", "--family", "shelf", "plate", "--look", "standard"]
    out = subprocess.run(
        [sys.executable, str(SCRIPT), *args, "--seed", "77", "--report", str(report), "--json"],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert out.returncode == 0, out.stderr
    summary = json.loads(out.stdout)
    assert summary == json.loads((report / "summary.json").read_text())
    assert summary["model"] == "bundled" and summary["seed"] == 77 and summary["tol_px"] == 7.0
    rows = summary["results"]
    assert [(r["family"], r["look"], r["scenes"], r["points"]) for r in rows] == [
        ("shelf", "standard", 2, 4),
        ("plate", "standard", 2, 4),
    ]
    for r in rows:
        assert r["tp"] + r["fn"] == 4 and r["fp"] == len(r["wrong"])
        assert sum(r["misses"].values()) == r["fn"]
        assert sum(r["misses_by_exposure"].values()) == len(r["missed"]) == r["fn"]
        assert sum(r["labels_by_exposure"].values()) == r["points"]
        for k, n in r["misses_by_exposure"].items():
            assert n <= r["labels_by_exposure"][k]
        for m in r["missed"]:
            assert 0 <= m["scene"] < 2 and m["cause"] in r["misses"]
        assert r["fp_ok"] + r["fp_alarmed"] == r["fp"]
        assert r["fp_per_1000_upper95"] >= r["fp_per_1000"]
        assert r["render_ms_per_scene"] > 0 and r["localize_ms_per_scene"] > 0
        for w in r["wrong"]:
            assert w["distance_px"] > 7.0 and (report / w["gallery"]).is_file()
        assert r["threshold"] == Localizer.load().verifier.threshold
        if r["fp"]:  # a wrong point is a wrong candidate the rule accepted
            assert r["top_wrong_logit"] > r["threshold"] and r["top_wrong_gap"] > 0
        if r["top_wrong_logit"] is not None:  # its own ROI's threshold is at least the rule's
            assert r["top_wrong_gap"] <= r["top_wrong_logit"] - r["threshold"] + 1e-9
    # The bundled model was trained on the shelf family: it finds those points.
    assert rows[0]["recall"] >= 0.75 and rows[0]["fp"] == 0


@pytest.mark.parametrize(
    "bad",
    [
        ["--n", "0"],
        ["--glare", "2"],
        ["--scale", "9"],
        ["--size", "300x600"],
        ["--size", "wide"],
        ["--train", "--seed", "0", "--train-seed", "0"],
    ],
)
def test_bad_arguments_exit_2(stress, capsys, bad):
    with pytest.raises(SystemExit) as exc:
        stress.main(bad)
    assert exc.value.code == 2 and "error" in capsys.readouterr().err


def test_scale_shows_the_scenes_as_a_finer_camera(stress, capsys):
    """The labels move with the pixels: the bundled model, trained at scale 1, still finds
    the tips of a camera 1.1 times as fine (within its templates' reach) at them."""
    argv = ["--n", "2", "--family", "shelf", "--look", "standard", "--seed", "5"]
    assert stress.main([*argv, "--scale", "1.1", "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    (row,) = summary["results"]
    assert summary["scale"] == 1.1 and row["points"] == 4
    assert row["fp"] == 0 and row["tp"] >= 2


def test_size_renders_another_field_of_view(stress, capsys):
    argv = ["--n", "1", "--family", "shelf", "--look", "standard", "--seed", "5"]
    assert stress.main([*argv, "--size", "512x1024", "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    (row,) = summary["results"]
    assert summary["size"] == [512, 1024] and row["points"] == 2 and row["fp"] == 0
