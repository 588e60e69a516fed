import json

import cv2
import numpy as np
import pytest

from fgam.errors import InvalidModel
from fgam.modeldir import (
    CONFIG_NAME,
    FORMAT_VERSION,
    ModelConfig,
    Safeguards,
    check_template,
    load_model_dir,
    save_model_dir,
)


def _config():
    return ModelConfig(
        arch="fgam",
        input_size=(256, 320),
        strides=(8, 4),
        anchors=[
            [(30.0, 31.0), (33.0, 30.0), (35.0, 36.0)],
            [(20.0, 21.0), (24.0, 22.0), (26.0, 27.0)],
        ],
        templates=[],
        safeguards=Safeguards(ncc_floor=0.61, offset_mean=(0.01, -0.02)),
        training={"images": 3},
    )


def _templates():
    rng = np.random.default_rng(1)
    return [
        rng.integers(0, 256, (40, 30), dtype=np.uint8),
        rng.integers(0, 256, (30, 40), dtype=np.uint8),
    ]


def test_round_trip(tmp_path):
    out = save_model_dir(tmp_path / "m", b"onnx-bytes", _config(), _templates())
    m = load_model_dir(out)
    config, onnx_path, templates = m.config, m.onnx_path, m.templates
    assert config.templates == ["template_0.png", "template_1.png"]
    assert config.anchors[1][2] == (26.0, 27.0)
    assert config.safeguards.ncc_floor == 0.61
    assert config.safeguards.offset_mean == (0.01, -0.02)
    assert config.training == {"images": 3}
    assert (config.confidence, config.nms_iou, config.k, config.pool) == (0.85, 0.5, 2, 2)
    assert onnx_path.read_bytes() == b"onnx-bytes"
    for a, b in zip(templates, _templates(), strict=True):
        np.testing.assert_array_equal(a, b)
    data = json.loads((out / CONFIG_NAME).read_text())
    assert data["format_version"] == FORMAT_VERSION


def test_saving_leaves_other_files_and_no_temporaries(tmp_path):
    (tmp_path / "last.pt").write_bytes(b"checkpoint")
    save_model_dir(tmp_path, b"x", _config(), _templates())
    names = sorted(p.name for p in tmp_path.iterdir())
    assert names == ["fgam.json", "last.pt", "model.onnx", "template_0.png", "template_1.png"]


@pytest.mark.parametrize(
    "damage, match",
    [
        (lambda d: (d / CONFIG_NAME).unlink(), "fgam.json is missing"),
        (lambda d: (d / CONFIG_NAME).write_text("{not json"), "corrupt"),
        (lambda d: (d / "model.onnx").unlink(), "missing or empty"),
        (lambda d: (d / "template_1.png").write_bytes(b"junk"), "template"),
        (lambda d: _edit(d, format_version=99), "unknown model format version 99"),
        (lambda d: _edit(d, strides=[8]), "one list per stride"),
        (lambda d: _edit(d, input_size=[250, 320]), "not divisible"),
        (lambda d: _edit(d, anchors="x"), "anchors must be a list"),
    ],
)
def test_damaged_directories_raise_clear_errors(tmp_path, damage, match):
    out = save_model_dir(tmp_path / "m", b"x", _config(), _templates())
    damage(out)
    with pytest.raises(InvalidModel, match=match):
        load_model_dir(out)


def _edit(d, **fields):
    path = d / CONFIG_NAME
    data = json.loads(path.read_text())
    data.update(fields)
    path.write_text(json.dumps(data))


def test_missing_directory(tmp_path):
    with pytest.raises(InvalidModel, match="does not exist"):
        load_model_dir(tmp_path / "absent")


def test_bad_templates_are_refused(tmp_path):
    with pytest.raises(InvalidModel, match="uint8"):
        save_model_dir(tmp_path, b"x", _config(), [np.zeros((4, 4), np.float32)])
    assert not (tmp_path / CONFIG_NAME).exists()


def test_corrupt_onnx_is_an_invalid_model(tmp_path):
    from fgam.localizer import Localizer

    out = save_model_dir(tmp_path / "m", b"definitely not onnx", _config(), _templates())
    with pytest.raises(InvalidModel, match="onnxruntime"):
        Localizer.load(out)


def _refiner(shapes):
    from fgam.refine import Refiner

    rng = np.random.default_rng(5)
    stages = 2
    weights = tuple(
        tuple(rng.normal(0, 1e-3, (2, *s)).astype(np.float32) for s in shapes)
        for _ in range(stages)
    )
    biases = tuple(rng.normal(0, 0.1, (len(shapes), 2)).astype(np.float32) for _ in range(stages))
    return Refiner(weights, biases)


def test_refiner_round_trip(tmp_path):
    templates = _templates()
    config = _config()
    config.safeguards.refine_max_step = 2.5
    refiner = _refiner([t.shape for t in templates])
    out = save_model_dir(tmp_path / "m", b"x", config, templates, refiner)
    assert (out / "refine.npz").is_file()
    m = load_model_dir(out)
    config, back = m.config, m.refiner
    assert config.refiner == "refine.npz" and config.safeguards.refine_max_step == 2.5
    image = np.random.default_rng(0).integers(0, 256, (90, 90), dtype=np.uint8)
    assert back.refine(image, (45.2, 44.7), 1) == refiner.refine(image, (45.2, 44.7), 1)


def test_refiner_must_fit_the_templates(tmp_path):
    with pytest.raises(InvalidModel, match="refiner"):
        save_model_dir(tmp_path, b"x", _config(), _templates(), _refiner([(40, 30)]))
    assert not (tmp_path / CONFIG_NAME).exists()
    refiner = _refiner([(40, 30), (30, 40)])
    out = save_model_dir(tmp_path / "m", b"x", _config(), _templates(), refiner)
    (out / "refine.npz").write_bytes(b"junk")
    with pytest.raises(InvalidModel, match="refine.npz"):
        load_model_dir(out)
    (out / "refine.npz").unlink()
    with pytest.raises(InvalidModel, match="refine.npz is missing"):
        load_model_dir(out)


def test_format_1_directories_still_load(tmp_path):
    out = save_model_dir(tmp_path / "m", b"x", _config(), _templates())
    data = json.loads((out / CONFIG_NAME).read_text())
    del data["refiner"]
    del data["safeguards"]["refine_max_step"]
    data["format_version"] = 1
    (out / CONFIG_NAME).write_text(json.dumps(data))
    m = load_model_dir(out)
    config, refiner = m.config, m.refiner
    assert refiner is None and config.refiner is None
    assert config.safeguards.refine_max_step is None


def _edit_safeguards(d, **fields):
    path = d / CONFIG_NAME
    data = json.loads(path.read_text())
    data["safeguards"].update(fields)
    path.write_text(json.dumps(data))


@pytest.mark.parametrize(
    "fields, match",
    [
        ({"k": "2"}, "k must be an integer >= 1, got '2'"),
        ({"k": 2.5}, "k must be an integer"),
        ({"k": True}, "k must be an integer"),
        ({"k": 0}, "k must be an integer >= 1"),
        ({"pool": "2"}, "pool must be an integer"),
        ({"pool": 0}, "pool must be an integer from 1 to 16"),
        ({"pool": 17}, "pool must be an integer from 1 to 16"),
        ({"pool": 31}, "pool must be an integer from 1 to 16"),
        ({"confidence": "0.85"}, "confidence must be a finite number in \\[0, 1\\]"),
        ({"confidence": 1.5}, "confidence must be"),
        ({"nms_iou": None}, "nms_iou must be"),
        ({"keypoints": 2}, "keypoints must be an integer from 0 to 1"),
        ({"preselect": -1}, "preselect must be an integer >= 0"),
        ({"preselect": True}, "preselect must be an integer"),
        ({"search_margin": -1}, "search_margin must be"),
        ({"search_margin": 1e9}, "search_margin must be a finite number in \\[0, 1000\\]"),
        ({"format_version": True}, "unknown model format version True"),
        ({"format_version": "3"}, "unknown model format version '3'"),
        ({"templates": [7]}, "templates must be a non-empty string"),
        ({"templates": []}, "at least one template"),
        ({"input_size": [256]}, "input_size must be a list of 2 values"),
        ({"strides": [8, "4"]}, "strides must be an integer"),
        ({"anchors": [[[30, 31]], [[20, "x"]]]}, "anchors must be a finite number"),
        ({"anchors": [[], [[20, 21]]]}, "anchors must be one non-empty list per stride"),
        ({"safeguards": "strict"}, "safeguards must be a JSON object"),
        ({"training": []}, "training must be a JSON object"),
        ({"verifier": [1]}, "verifier must be a JSON object or null"),
        ({"refiner": 3}, "refiner must be a non-empty string or null"),
        ({"colour": "red"}, "unknown field\\(s\\) colour"),
        ({"arch": None}, "arch must be a non-empty string"),
    ],
)
def test_fields_of_the_wrong_type_are_named_at_load_time(tmp_path, fields, match):
    out = save_model_dir(tmp_path / "m", b"x", _config(), _templates())
    _edit(out, **fields)
    with pytest.raises(InvalidModel, match=match):
        load_model_dir(out)


@pytest.mark.parametrize(
    "fields, match",
    [
        ({"ncc_floor": "high"}, "safeguards.ncc_floor must be a finite number in \\[-1, 1\\]"),
        ({"offset_mean": [0.1]}, "safeguards.offset_mean must be a list of 2 values"),
        ({"offset_mean": [0.1, None]}, "safeguards.offset_mean must be a finite number"),
        ({"exclusion_px": -1.0}, "safeguards.exclusion_px must be a finite number >= 0"),
        ({"offset_radius": float("nan")}, "safeguards.offset_radius must be"),
        ({"saturation_level": 300}, "safeguards.saturation_level must be an integer from 1"),
        ({"saturation_fraction": 2}, "safeguards.saturation_fraction must be"),
        ({"mask_clipped": "yes"}, "safeguards.mask_clipped must be true or false"),
        ({"refine_max_step": 0}, "safeguards.refine_max_step must be a positive number"),
        ({"min_valid_share": [0.2]}, "safeguards.min_valid_share must be"),
        ({"glare": 1}, "unknown field\\(s\\) glare in safeguards"),
    ],
)
def test_safeguards_of_the_wrong_type_are_named_at_load_time(tmp_path, fields, match):
    out = save_model_dir(tmp_path / "m", b"x", _config(), _templates())
    _edit_safeguards(out, **fields)
    with pytest.raises(InvalidModel, match=match):
        load_model_dir(out)


def test_a_template_smaller_than_the_pooling_is_refused():
    small = np.arange(100, dtype=np.uint8).reshape(10, 10)
    check_template("t", small, 10)
    with pytest.raises(InvalidModel, match="smaller than the pooling"):
        check_template("t", small, 16)


def test_a_constant_template_is_refused_on_load_and_save(tmp_path):
    out = save_model_dir(tmp_path / "m", b"x", _config(), _templates())
    cv2.imwrite(str(out / "template_1.png"), np.full((30, 40), 128, np.uint8))
    with pytest.raises(InvalidModel, match="template_1.png is constant"):
        load_model_dir(out)
    flat = [_templates()[0], np.full((30, 40), 7, np.uint8)]
    with pytest.raises(InvalidModel, match="template_1.png is constant"):
        save_model_dir(tmp_path / "n", b"x", _config(), flat)
    assert not (tmp_path / "n").exists()  # nothing written


def test_an_invalid_config_is_refused_before_anything_is_written(tmp_path):
    config = _config()
    config.safeguards.exclusion_px = -3.0
    with pytest.raises(InvalidModel, match="safeguards.exclusion_px"):
        save_model_dir(tmp_path / "m", b"x", config, _templates())
    assert not (tmp_path / "m").exists()


def _verifier(shapes):
    from fgam.verify import FEATURES, Verifier

    n = len(FEATURES)
    contexts = [
        np.random.default_rng(2).random((2 * h, 2 * w)).astype(np.float32) for h, w in shapes
    ]
    return Verifier((0.0,) * n, (1.0,) * n, (0.5,) * (n + 1), -1.0, 0.0, 6.0, contexts)


def _truncate(path):
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])


def test_truncated_refiner_and_context_files_are_invalid_models(tmp_path):
    templates = _templates()
    shapes = [t.shape for t in templates]
    config = _config()
    config.keypoints = 1
    out = save_model_dir(
        tmp_path / "m", b"x", config, templates, _refiner(shapes), _verifier(shapes)
    )
    m = load_model_dir(out)
    assert m.refiner is not None and m.verifier is not None
    _truncate(out / "context.npz")
    with pytest.raises(InvalidModel, match="context"):
        load_model_dir(out)
    _truncate(out / "refine.npz")
    with pytest.raises(InvalidModel, match="refine.npz is not a readable refiner"):
        load_model_dir(out)
    (out / "refine.npz").write_text("not an archive")
    with pytest.raises(InvalidModel, match="refine.npz is not a readable refiner: not an .npz"):
        load_model_dir(out)


def test_fill_confidence_round_trips_and_needs_a_rule_and_a_lower_level(tmp_path):
    templates = _templates()
    shapes = [t.shape for t in templates]
    config = _config()
    config.keypoints, config.fill_confidence = 1, 0.25
    out = save_model_dir(tmp_path / "m", b"x", config, templates, None, _verifier(shapes))
    loaded = load_model_dir(out).config
    assert (loaded.fill_confidence, loaded.roi_confidence) == (0.25, 0.25)
    for fields, match in (
        ({"fill_confidence": 0.9}, "fill_confidence 0.9 is above confidence 0.85"),
        ({"fill_confidence": 0}, "fill_confidence must be a finite number in"),
        ({"fill_confidence": "0.3"}, "fill_confidence must be a finite number in"),
        ({"verifier": None, "context": None}, "fill_confidence needs an accept rule"),
    ):
        bad = save_model_dir(tmp_path / "b", b"x", config, templates, None, _verifier(shapes))
        _edit(bad, **fields)
        with pytest.raises(InvalidModel, match=match):
            load_model_dir(bad)
    # without it (every model written before it) the localizer searches at `confidence`
    plain = _config()
    assert plain.fill_confidence is None and plain.roi_confidence == plain.confidence


def test_format_5_rules_weigh_the_first_five_features_alone(tmp_path):
    from fgam.verify import FEATURES, LEGACY_FEATURES, Verifier

    templates = _templates()
    shapes = [t.shape for t in templates]
    config = _config()
    config.keypoints = 1
    v = _verifier(shapes)
    n = len(LEGACY_FEATURES)
    legacy = Verifier(
        v.mean[:n],
        v.scale[:n],
        v.weights[:n] + v.weights[-1:],
        -1.0,
        0.0,
        6.0,
        v.contexts,
        features=LEGACY_FEATURES,
    )
    out = save_model_dir(tmp_path / "m", b"x", config, templates, None, legacy)
    _edit(out, format_version=5)
    loaded = load_model_dir(out).verifier
    assert loaded.features == LEGACY_FEATURES
    x = np.random.default_rng(0).random((3, len(FEATURES)))
    np.testing.assert_allclose(loaded.logit(x), legacy.logit(x))
    # the glare features' columns are not read
    x[:, n:] = np.nan
    np.testing.assert_allclose(loaded.logit(x), legacy.logit(x))
    # a format-5 file whose rule names the glare features was not written by fgam
    new = save_model_dir(tmp_path / "n", b"x", config, templates, None, _verifier(shapes))
    _edit(new, format_version=5)
    with pytest.raises(InvalidModel, match="format-5 fgam.json's verifier weighs"):
        load_model_dir(new)
    # a rule of seven features cannot score a candidate described without its templates
    with pytest.raises(ValueError, match="lacks a feature"):
        _verifier(shapes).logit(x)


def test_the_bundled_model_passes_every_check():
    from fgam.modeldir import default_model_dir

    m = load_model_dir(default_model_dir())
    assert m.refiner is not None and m.verifier is not None
    assert m.config.format_version == FORMAT_VERSION


def test_the_cli_says_what_is_wrong_in_one_line(tmp_path):
    import shutil
    import subprocess
    import sys

    from fgam.modeldir import default_model_dir

    out = tmp_path / "bad"
    shutil.copytree(default_model_dir(), out)
    _edit(out, pool="2")
    image = tmp_path / "img.png"
    cv2.imwrite(str(image), np.zeros((64, 64), np.uint8))
    run = subprocess.run(
        [sys.executable, "-m", "fgam.cli", "localize", "--model", str(out), str(image)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert run.returncode == 2
    assert run.stderr.count("\n") == 1 and "pool must be an integer" in run.stderr
    assert run.stdout == ""


def test_a_file_or_an_impossible_name_is_not_a_model_directory(tmp_path):
    afile = tmp_path / "model"
    afile.write_text("not a model")
    with pytest.raises(InvalidModel, match="is not a directory"):
        load_model_dir(afile)
    with pytest.raises(InvalidModel, match="File name too long"):
        load_model_dir(tmp_path / ("m" * 5000))


@pytest.mark.parametrize(
    ("change", "match"),
    [
        (lambda c: c["anchors"][0].pop(), r"output head_8 has shape \[1, 24, 32, 40\], the "),
        (lambda c: c.update(num_classes=2), r"asks \[1, 27, 32, 40\] \(3 anchors x 9 values"),
    ],
    ids=["anchors", "classes"],
)
def test_heads_that_do_not_fit_the_configuration_are_refused_at_load(tmp_path, change, match):
    import shutil

    from fgam import Localizer
    from fgam.modeldir import default_model_dir

    model = tmp_path / "model"
    shutil.copytree(default_model_dir(), model)
    config = json.loads((model / "fgam.json").read_text())
    change(config)
    (model / "fgam.json").write_text(json.dumps(config))
    with pytest.raises(InvalidModel, match=match):
        Localizer.load(model)
