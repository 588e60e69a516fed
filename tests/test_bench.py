"""`fgam bench` measures what it says, on the bundled model."""

import json

import numpy as np
import pytest

from fgam.bench import (
    OPTIMIZATION_LEVELS,
    load_baseline,
    memory_profile,
    percentiles,
    resident_mb,
    sample_images,
    time_localize,
)
from fgam.cli import build_parser, main
from fgam.errors import InvalidModel
from fgam.modeldir import default_model_dir


def test_percentiles():
    p = percentiles(list(range(1, 101)))
    assert p["median"] == 50.5
    assert 90 <= p["p90"] <= 91 and 99 <= p["p99"] <= 100


def test_sample_images_take_the_models_camera_size():
    assert [im.shape for im in sample_images(2, size=(512, 960))] == [(512, 960)] * 2
    assert sample_images(1)[0].shape == (1024, 1280)
    assert sample_images(1, size=(64, 80))[0].shape == (1024, 1280)  # too small for a scene
    np.testing.assert_array_equal(sample_images(1)[0], sample_images(1, size=(1024, 1280))[0])


def test_bench_json_has_every_stage_the_baseline_and_a_torch_free_memory_figure(localizer, capsys):
    code = main(
        ["bench", "--runs", "5", "--pause-ms", "1", "--json", "--memory-calls", "20"]
        + ["--optimization", "basic"]
    )
    out = json.loads(capsys.readouterr().out)
    assert code == 0
    assert out["image_size"] == list(localizer.config.image_size)
    stages = set(localizer.localize(sample_images(1)[0]).timings_ms)
    # the 5 calls go over the first 5 sample images: the share of them the model finds ok
    ok_share = np.mean([localizer.localize(img).ok for img in sample_images()[:5]])
    for mode in ("warm", "paced"):
        assert set(out[mode]["stages_ms"]) == stages
        total = out[mode]["stages_ms"]["total"]
        assert 0 < total["median"] <= total["p99"]
        assert out[mode]["ok_share"] == pytest.approx(ok_share)
        assert out[f"ratio_{mode}"] > 0
    assert out["optimization"] == "basic"
    assert out["baseline_warm_ms"]["median"] > 0
    turn = out["in_turn"]
    assert 0 < turn["localize_ms"]["median"] and 0 < turn["forward_ms"]["median"]
    assert 0 < turn["ratio"]["median"] <= turn["ratio"]["p99"]
    memory = out["memory"]
    assert [n for n, _ in memory["samples"]] == [0, 20]
    assert memory["torch_loaded"] is False
    # A process holding onnxruntime, OpenCV, the model and 8 1024x1280 images: tens of MiB
    # at least, and far below what torch alone would add.
    assert all(40 < mb < 400 for _, mb in memory["samples"])


def test_bench_takes_every_optimization_level_the_localizer_takes(capsys):
    parser = build_parser(training=False)
    for level in OPTIMIZATION_LEVELS:
        assert parser.parse_args(["bench", "--optimization", level]).optimization == level
    with pytest.raises(SystemExit):
        parser.parse_args(["bench", "--optimization", "max"])
    assert str(OPTIMIZATION_LEVELS)[1:-1] in capsys.readouterr().err


@pytest.mark.parametrize("content", [None, b"", b"not an onnx file"])
def test_bad_baseline_is_one_line_and_exit_2_before_any_run(tmp_path, capsys, content):
    path = tmp_path / "base.onnx"
    if content is not None:
        path.write_bytes(content)
    code = main(["bench", "--runs", "100000", "--baseline", str(path)])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1
    assert "does not exist" in err[0] if content is None else "not an ONNX model" in err[0]


def test_baseline_must_have_a_static_float_input(tmp_path):
    with pytest.raises(InvalidModel, match="is a directory"):
        load_baseline(tmp_path, tmp_path, threads=1)
    session = load_baseline(default_model_dir() / "model.onnx", tmp_path, threads=1)
    assert session.get_inputs()[0].shape == [1, 1, 256, 320]


@pytest.mark.parametrize(
    "args, message",
    [
        (["--runs", "0"], "--runs: must be from 1 to 100000"),
        (["--runs", "100001"], "--runs: must be from 1 to 100000"),
        (["--pause-ms", "nan"], "--pause-ms: must be from 0 to 1000"),
        (["--pause-ms", "-1"], "--pause-ms: must be from 0 to 1000"),
        (["--memory-calls", "-1"], "--memory-calls: must be from 0 to 1000000"),
        (["--optimization", "max"], "invalid choice"),
    ],
)
def test_bench_counts_are_bounded(args, message, capsys):
    with pytest.raises(SystemExit) as exc:
        main(["bench", *args])
    assert exc.value.code == 2 and message in capsys.readouterr().err


def test_time_localize_and_memory_profile_reject_bad_counts(localizer):
    images = sample_images(1)
    for kwargs in ({"runs": 0}, {"runs": 1, "pause_s": -0.1}, {"runs": 1, "pause_s": np.inf}):
        with pytest.raises(ValueError):
            time_localize(localizer, images, **kwargs)
    with pytest.raises(ValueError, match="at least one image"):
        time_localize(localizer, [], 1)
    with pytest.raises(ValueError, match="calls"):
        memory_profile(localizer, images, calls=0)


def test_memory_profile_samples_grow_with_what_the_process_holds(localizer):
    images = sample_images(2)
    prof = memory_profile(localizer, images, calls=6, every=3)
    assert [n for n, _ in prof["samples"]] == [0, 3, 6]
    assert all(mb > 0 for _, mb in prof["samples"])
    before = resident_mb()
    block = np.ones(64 * 2**20, np.uint8)  # 64 MiB, touched
    assert resident_mb() - before > 60
    del block


def test_without_the_train_extra_the_bench_says_so(tmp_path):
    import os
    import subprocess
    import sys

    # A torch that cannot be imported, first on the path of the bench and of its children.
    (tmp_path / "torch").mkdir()
    (tmp_path / "torch" / "__init__.py").write_text(
        "raise ModuleNotFoundError(\"No module named 'torch'\", name='torch')\n"
    )
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(tmp_path), *sys.path])}
    out = subprocess.run(
        [sys.executable, "-m", "fgam.cli", "bench", "--runs", "2", "--pause-ms", "0"],
        capture_output=True,
        text=True,
        timeout=300,
        env=env,
    )
    assert out.returncode == 0, out.stderr
    assert "the baseline needs the train extra (torch missing)" in out.stdout
    assert "original Tiny-YOLOv3" not in out.stdout


def test_time_in_turn_pairs_each_localize_with_a_forward(localizer, tmp_path):
    import onnxruntime as ort

    from fgam.bench import time_in_turn

    session = ort.InferenceSession(str(default_model_dir() / "model.onnx"))
    out = time_in_turn(localizer, sample_images(2), session, 3)
    for key in ("localize_ms", "forward_ms", "ratio"):
        assert 0 < out[key]["median"] <= out[key]["p99"]
    with pytest.raises(ValueError, match="runs"):
        time_in_turn(localizer, sample_images(1), session, 0)
    with pytest.raises(ValueError, match="image"):
        time_in_turn(localizer, [], session, 1)
