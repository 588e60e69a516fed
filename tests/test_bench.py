"""`fgam bench` measures what it says, on the bundled model."""

import json

from fgam.bench import memory_profile, percentiles, sample_images
from fgam.cli import main


def test_percentiles():
    p = percentiles(list(range(1, 101)))
    assert p["median"] == 50.5
    assert 90 <= p["p90"] <= 91 and 99 <= p["p99"] <= 100


def test_bench_json_has_every_stage_and_the_baseline(capsys):
    code = main(["bench", "--runs", "5", "--pause-ms", "1", "--json", "--memory-calls", "20"])
    out = json.loads(capsys.readouterr().out)
    assert code == 0
    for mode in ("warm", "paced"):
        stages = out[mode]["stages_ms"]
        assert set(stages) == {"read", "attention", "decode", "match", "verify", "total"}
        assert 0 < stages["total"]["median"] <= stages["total"]["p99"]
        assert out[mode]["ok_share"] == 1.0
        assert out[f"ratio_{mode}"] > 0
    assert out["baseline_warm_ms"]["median"] > 0
    assert [n for n, _ in out["memory"]["samples"]] == [0, 20]


def test_memory_profile_samples(localizer):
    images = sample_images(2)
    prof = memory_profile(localizer, images, calls=6, every=3)
    assert [n for n, _ in prof["samples"]] == [0, 3, 6]
    assert all(mb >= 0 for _, mb in prof["samples"])
