"""``fgam train`` / ``fgam export`` end to end on a few synthetic scenes, and their CLI."""

from __future__ import annotations

import argparse
import dataclasses
import json

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from fgam.errors import DatasetError  # noqa: E402
from fgam.modeldir import load_model_dir  # noqa: E402
from fgam.synth import write_synthetic_dataset  # noqa: E402
from fgam.train.acceptance import FILL_CONFIDENCE  # noqa: E402
from fgam.train.cli import (  # noqa: E402
    add_export_arguments,
    add_train_arguments,
    options_from_args,
    run_export,
    run_train,
)
from fgam.train.options import TrainOptions  # noqa: E402


def _parse(add, argv):
    parser = argparse.ArgumentParser()
    add(parser)
    return parser.parse_args(argv)


@pytest.fixture(scope="module")
def scenes(tmp_path_factory):
    return write_synthetic_dataset(tmp_path_factory.mktemp("synth"), 5, seed=11)


def test_train_writes_a_complete_model_dir_and_export_rebuilds_it(tmp_path, scenes, capsys):
    out = tmp_path / "model"
    argv = ["--data", str(scenes), "--out", str(out), "--width", "0.25", "--input-size",
            "128x160", "--epochs-frozen", "1", "--epochs", "1", "--quiet",
            "--seed", "4"]  # fmt: skip
    assert run_train(_parse(add_train_arguments, argv)) == 0
    printed, err = capsys.readouterr()
    assert printed.strip() == str(out)
    # --quiet drops the progress bar, not the line on the sizes chosen
    assert "network input 128x160 (given), template 40x30 (HxW for tips from the left" in err
    m = load_model_dir(out)
    config, templates, refiner = m.config, m.templates, m.refiner
    assert config.arch == "fgam" and config.input_size == (128, 160)
    assert config.training["input_size"] == "given"
    assert config.image_size == (1024, 1280)
    assert config.bit_depth is None  # 8-bit images
    assert (config.confidence, config.nms_iou, config.k) == (0.85, 0.5, 2)
    # ROIs below the confidence are searched only where an accept rule judges them
    assert config.fill_confidence == (FILL_CONFIDENCE if m.verifier is not None else None)
    assert len(config.anchors) == 2 and all(len(a) == 3 for a in config.anchors)
    assert config.training["n_images"] == 5 and config.training["seed"] == 4
    assert config.training["n_train"] + config.training["n_val"] == 5
    assert config.training["data_file"] == scenes.name
    assert len(config.training["data_sha256"]) == 64
    assert "recall" in config.scores["val_detection"]
    timing = config.training
    assert 0 < timing["train_seconds"] <= timing["wall_seconds"]
    assert timing["train_seconds"] + timing["fit_seconds"] <= timing["wall_seconds"] + 0.1
    # plain matching by default, turning down points more than 80 % clipped
    assert config.training["match"] == "plain" and not config.safeguards.mask_clipped
    assert config.safeguards.saturation_fraction == 0.8
    # boxes of about the paper's 100 px: the paper's template and search margin
    assert templates and all(t.shape == (40, 30) for t in templates)
    assert config.template_size == (40, 30) and config.search_margin == 20
    scale = config.training["template_scale"]
    assert scale["chosen"] == 1.0 and [t["scale"] for t in scale["trials"]] == [1.0]
    fit = config.scores["refine"]
    assert fit["used"] == (refiner is not None) == (config.refiner is not None)
    assert fit["n_points"] > 0 and fit["ncc_error_px"] > 0
    if refiner is not None:
        assert fit["max_step_px"] == pytest.approx(config.safeguards.refine_max_step, abs=1e-4)
    for name in ("best.pt", "last.pt", "loss.csv", "loss.png"):
        assert (out / name).is_file()

    from fgam.localizer import Localizer

    Localizer.load(out)

    again = tmp_path / "again"
    args = _parse(add_export_arguments, ["--checkpoint", str(out / "best.pt"), "--out", str(again)])
    assert run_export(args) == 0
    a = json.loads((out / "fgam.json").read_text())
    b = json.loads((again / "fgam.json").read_text())
    assert a == b
    assert (out / "model.onnx").read_bytes() == (again / "model.onnx").read_bytes()
    if refiner is not None:
        rebuilt = load_model_dir(again).refiner
        for u, v in zip(refiner.weights[0], rebuilt.weights[0], strict=True):
            np.testing.assert_array_equal(u, v)


def test_train_keeps_the_bit_depth_of_16_bit_images(tmp_path, capsys):
    import cv2

    data = write_synthetic_dataset(tmp_path / "s", 4, seed=11)
    for img in json.loads(data.read_text())["images"]:
        path = data.parent / img["file_name"]
        twelve = cv2.imread(str(path), cv2.IMREAD_UNCHANGED).astype(np.uint16) * 16
        assert cv2.imwrite(str(path), twelve)  # a 12-bit camera's PNGs
    out = tmp_path / "model"
    argv = ["--data", str(data), "--out", str(out), "--width", "0.25", "--input-size",
            "64x80", "--epochs-frozen", "1", "--epochs", "0"]  # fmt: skip
    assert run_train(_parse(add_train_arguments, argv)) == 0
    assert load_model_dir(out).config.bit_depth == 12
    assert "16-bit images read as 12-bit" in capsys.readouterr().err


def test_resume_adds_epochs_to_a_finished_run(tmp_path, scenes):
    out = tmp_path / "model"
    argv = ["--data", str(scenes), "--out", str(out), "--width", "0.25", "--input-size",
            "64x80", "--epochs-frozen", "1", "--epochs", "0", "--quiet"]  # fmt: skip
    run_train(_parse(add_train_arguments, argv))
    first = (out / "loss.csv").read_text()
    run_train(_parse(add_train_arguments, [*argv[:-2], "1", "--resume", "--quiet"]))
    assert (out / "loss.csv").read_text().splitlines()[:2] == first.splitlines()[:2]
    assert len((out / "loss.csv").read_text().splitlines()) == 3  # header + 2 epochs


def test_help_of_glare_check_and_checkpoint():
    train = argparse.ArgumentParser()
    add_train_arguments(train)
    text = " ".join(train.format_help().split())
    assert "NCC floor" not in text  # models set no glare floor
    assert "turned down unless the two agree; the accept rule weighs that match's score" in text
    export = argparse.ArgumentParser()
    add_export_arguments(export)
    text = " ".join(export.format_help().split())
    assert "best.pt or last.pt" not in text
    assert "its last.pt is refused unless it holds that same network" in text


def test_export_of_last_pt_keeps_the_runs_fit_or_is_refused(tmp_path, scenes, capsys):
    from fgam.cli import main
    from fgam.train.checkpoint import load_checkpoint, save_checkpoint

    out = tmp_path / "model"
    argv = ["--data", str(scenes), "--out", str(out), "--width", "0.25", "--input-size",
            "64x80", "--epochs-frozen", "1", "--epochs", "0", "--quiet"]  # fmt: skip
    assert run_train(_parse(add_train_arguments, argv)) == 0
    capsys.readouterr()
    model = json.loads((out / "fgam.json").read_text())
    best, last = load_checkpoint(out / "best.pt"), load_checkpoint(out / "last.pt")
    assert "verifier" in best["meta"] and "verifier" not in last["meta"]  # fitted in best.pt
    # One epoch: last.pt holds the best network, so best.pt's fit comes with it.
    again = tmp_path / "again"
    assert main(["export", "--checkpoint", str(out / "last.pt"), "--out", str(again)]) == 0
    assert f"holds the network of {out / 'best.pt'} (epoch 1)" in capsys.readouterr().err
    assert json.loads((again / "fgam.json").read_text()) == model
    # Another network in last.pt (a later, worse epoch): refused in one line.
    weight = next(k for k, v in last["model"].items() if v.is_floating_point())
    last["model"][weight] = last["model"][weight] + 0.01
    save_checkpoint(out / "last.pt", {k: v for k, v in last.items() if k != "format"})
    refused = tmp_path / "refused"
    assert main(["export", "--checkpoint", str(out / "last.pt"), "--out", str(refused)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("fgam export: error: ")
    assert "not the one the run fitted its accept rule and safeguards for" in err
    assert f"export {out / 'best.pt'} (epoch 1) instead" in err
    assert not refused.exists()
    # best.pt itself exports as ever
    assert main(["export", "--checkpoint", str(out / "best.pt"), "--out", str(refused)]) == 0
    assert json.loads((refused / "fgam.json").read_text()) == model


def test_cli_options_and_errors(tmp_path, capsys):
    args = _parse(
        add_train_arguments,
        ["--data", "d.json", "--out", "m", "--arch", "yolov3-tiny", "--crop", "128x160"],
    )
    opts = options_from_args(args)
    assert opts.arch == "yolov3-tiny" and opts.crop == (128, 160)
    assert opts.resolved_input() == (416, 416) and opts.batch_size == 8
    with pytest.raises(SystemExit):
        _parse(add_train_arguments, ["--data", "d", "--out", "m", "--input-size", "big"])
    assert "e.g. 256x320, or auto, got 'big'" in capsys.readouterr().err
    for text, size in (("auto", None), ("192x480", (192, 480))):
        argv = ["--data", "d.json", "--out", "m", "--input-size", text]
        assert options_from_args(_parse(add_train_arguments, argv)).input_size == size
    with pytest.raises(ValueError, match="multiples of 32"):
        TrainOptions(data="d", out="m", arch="yolov3-tiny", input_size=(256, 336)).validate()
    with pytest.raises(ValueError, match="crop"):
        TrainOptions(data="d", out="m", crop=(512, 160)).validate(auto=(256, 320))
    TrainOptions(data="d", out="m", crop=(512, 160)).validate()  # the input is not known yet
    with pytest.raises(ValueError, match="crop"):
        TrainOptions(data="d", out="m", crop=(512, 160), input_size=(256, 320)).validate()
    with pytest.raises(ValueError, match="template sides"):
        TrainOptions(data="d", out="m", template_size=(40, 4)).validate()
    with pytest.raises(ValueError, match="preselect"):
        TrainOptions(data="d", out="m", preselect=-1).validate()
    args = _parse(add_train_arguments, ["--data", "d.json", "--out", "m", "--preselect", "0"])
    assert options_from_args(args).preselect == 0
    assert options_from_args(args).template_size is None  # auto: from the boxes
    for text, size in (("auto", None), ("AUTO", None), ("64x48", (64, 48))):
        argv = ["--data", "d.json", "--out", "m", "--template-size", text]
        assert options_from_args(_parse(add_train_arguments, argv)).template_size == size
    with pytest.raises(SystemExit):
        _parse(add_train_arguments, ["--data", "d", "--out", "m", "--template-size", "big"])
    assert "e.g. 64x48, or auto, got 'big'" in capsys.readouterr().err
    assert options_from_args(args).match == "plain"
    with pytest.raises(ValueError, match="match must be one of plain, masked"):
        TrainOptions(data="d", out="m", match="fuzzy").validate()
    with pytest.raises(SystemExit):
        _parse(add_train_arguments, ["--data", "d", "--out", "m", "--match", "fuzzy"])
    bad = tmp_path / "bad.json"
    bad.write_text("{}")
    with pytest.raises(DatasetError):
        run_train(_parse(add_train_arguments, ["--data", str(bad), "--out", str(tmp_path / "m")]))


def test_crop_defaults_per_architecture():
    assert TrainOptions(data="d", out="m").resolved_crop() == (128, 160)
    assert TrainOptions(data="d", out="m", arch="yolov3-tiny").resolved_crop() is None
    # a crop larger than the input is clipped to it: whole images
    assert TrainOptions(data="d", out="m", input_size=(64, 80)).resolved_crop() is None
    assert TrainOptions(data="d", out="m", crop=(256, 320)).resolved_crop() is None


def test_init_loads_darknet_weights_and_stage_one_keeps_them(tmp_path, scenes):
    import numpy as np

    from fgam.train.checkpoint import load_checkpoint
    from fgam.train.darknet import (
        YOLOV3_TINY_CONVS,
        DarknetConv,
        DarknetWeights,
        write_darknet_weights,
    )

    rng = np.random.default_rng(0)
    convs = []
    for s in YOLOV3_TINY_CONVS:
        w = rng.normal(0, 0.1, (s.filters, s.channels, s.size, s.size)).astype(np.float32)
        bn = (
            [rng.random(s.filters).astype(np.float32) + 0.5 for _ in range(3)]
            if s.batch_norm
            else [None] * 3
        )
        convs.append(DarknetConv(w, rng.normal(size=s.filters).astype(np.float32), *bn))
    weights = tmp_path / "yolov3-tiny.weights"
    write_darknet_weights(weights, DarknetWeights(0, 2, 0, 1000, convs))
    out = tmp_path / "model"
    argv = ["--data", str(scenes), "--out", str(out), "--input-size", "64x80", "--init",
            str(weights), "--epochs-frozen", "1", "--epochs", "0", "--quiet"]  # fmt: skip
    run_train(_parse(add_train_arguments, argv))
    state = load_checkpoint(out / "best.pt")
    np.testing.assert_allclose(
        state["model"]["front4.0.0.weight"].numpy(),
        convs[0].weight.sum(axis=1, keepdims=True)[:8],
        rtol=1e-6,
    )
    np.testing.assert_array_equal(
        state["model"]["front8.3.1.running_var"].numpy(), convs[4].running_var[:128]
    )
    assert state["meta"]["training"]["init"] == "yolov3-tiny.weights"
    # resumed without --init, stage 1 goes on with the front frozen, as the run began
    argv = ["--data", str(scenes), "--out", str(out), "--resume", "--epochs-frozen", "2",
            "--epochs", "0", "--quiet"]  # fmt: skip
    run_train(_parse(add_train_arguments, argv))
    again = load_checkpoint(out / "last.pt")
    assert again["epoch"] == 2
    np.testing.assert_array_equal(
        again["model"]["front4.0.0.weight"].numpy(), state["model"]["front4.0.0.weight"].numpy()
    )


def test_auto_input_follows_the_images_aspect_and_the_boxes_scale(tmp_path, capsys):
    from fgam.dataset import load_coco
    from fgam.train.scale import box_scale, network_input

    wide = write_synthetic_dataset(tmp_path / "wide", 4, seed=3, size=(512, 1280))
    boxes = [a.bbox for r in load_coco(wide).images for a in r.annotations]
    out = tmp_path / "model"
    argv = ["--data", str(wide), "--out", str(out), "--width", "0.25", "--epochs-frozen",
            "1", "--epochs", "0"]  # fmt: skip
    assert run_train(_parse(add_train_arguments, argv)) == 0
    config = load_model_dir(out).config
    assert config.input_size == network_input((512, 1280), box_scale(boxes))
    h, w = config.input_size
    assert w / h == pytest.approx(1280 / 512, rel=0.15)  # not the paper's 4:5
    assert config.training["input_size"] == "auto"
    assert config.training["crop"] == [min(128, h), 160]  # the default crop, within it
    # without --quiet, the sizes chosen for the camera are named on stderr
    out_text, err = capsys.readouterr()
    assert out_text.strip() == str(out)
    summary = f"512x1280 images, boxes' scale {box_scale(boxes):.2f}: network input {h}x{w} (auto)"
    assert summary in err and "template 40x30 (HxW for tips from the left" in err


def test_k_is_the_number_of_points_the_images_show(tmp_path, scenes):
    from fgam.dataset import load_coco, save_coco

    data = load_coco(scenes)
    one = [
        type(rec)(rec.id, rec.file_name, rec.height, rec.width, rec.annotations[:1])
        for rec in data.images
    ]
    path = save_coco(type(data)(data.root, one, data.categories), tmp_path / "one.json")
    out = tmp_path / "model"
    argv = ["--data", str(path), "--out", str(out), "--width", "0.25", "--input-size",
            "128x160", "--epochs-frozen", "1", "--epochs", "1", "--quiet"]  # fmt: skip
    assert run_train(_parse(add_train_arguments, argv)) == 0
    config = load_model_dir(out).config
    assert config.k == 1
    assert config.scores["val_detection"]["k"] == 1


def test_train_names_the_images_holding_fewer_labels_than_most(tmp_path, scenes, capsys):
    from fgam.dataset import (
        CATEGORY,
        Annotation,
        Dataset,
        ImageRecord,
        load_coco,
        save_coco,
    )
    from fgam.train.cli import label_count_note

    assert label_count_note(scenes) is None  # every scene holds its 2
    data = load_coco(scenes)
    recs = list(data.images)
    recs[1] = dataclasses.replace(recs[1], annotations=recs[1].annotations[:1])
    recs[2] = dataclasses.replace(recs[2], annotations=())  # a scene without a joint
    path = save_coco(dataclasses.replace(data, images=recs), tmp_path / "short.json")
    named = load_coco(path, check_files=False).images[1].file_name  # as the file holds it
    expected = (
        f"fgam train: note: 1 of the 4 labelled images holds fewer labels than most (2): "
        f"{named} (1). A joint left unlabelled counts as a wrong candidate"
    )
    out = tmp_path / "model"
    argv = ["--data", str(path), "--out", str(out), "--width", "0.25", "--input-size",
            "128x160", "--epochs-frozen", "1", "--epochs", "1", "--quiet"]  # fmt: skip
    assert run_train(_parse(add_train_arguments, argv)) == 0
    assert expected in capsys.readouterr().err

    # many: the first five are named; k is the most common count, so a third label is
    # not a shortage
    def rec(i, n):
        anns = tuple(
            Annotation(10 * i + j, i, 1, (0.0, 0.0, 10.0, 10.0), (2.0 + 3 * j, 5.0))
            for j in range(n)
        )
        return ImageRecord(i, f"images/{i}.png", 64, 64, anns)

    many = [rec(i, 1) for i in range(7)] + [rec(i, 2) for i in range(7, 15)] + [rec(15, 3)]
    path = save_coco(Dataset(tmp_path, many, [CATEGORY]), tmp_path / "many.json")
    note = label_count_note(path)
    assert note.startswith(
        "7 of the 16 labelled images hold fewer labels than most (2): images/0.png (1), "
        "images/1.png (1), images/2.png (1), images/3.png (1), images/4.png (1) and 2 more. "
    )


def test_template_size_and_match_options_set_the_templates_and_matching(tmp_path, scenes):
    out = tmp_path / "model"
    argv = ["--data", str(scenes), "--out", str(out), "--width", "0.25", "--input-size",
            "64x80", "--epochs-frozen", "1", "--epochs", "0", "--quiet",
            "--template-size", "24x18", "--match", "masked"]  # fmt: skip
    assert run_train(_parse(add_train_arguments, argv)) == 0
    m = load_model_dir(out)
    config, templates, refiner = m.config, m.templates, m.refiner
    assert config.template_size == (24, 18)
    assert config.training["template_size"] == [24, 18]
    # the search margin follows the template's scale, 0.6 of the paper's 40x30
    assert config.search_margin == 12
    assert config.training["template_scale"]["chosen"] == pytest.approx(0.6)
    assert config.preselect == 2 and config.training["preselect"] == 2  # the default
    assert config.training["match"] == "masked" and config.safeguards.mask_clipped
    assert config.safeguards.saturation_fraction == 0.5  # not the plain rule's
    assert all(t.shape in ((24, 18), (18, 24)) for t in templates)
    if refiner is not None:
        assert refiner.shapes == tuple(t.shape for t in templates)


def test_train_warns_when_the_accept_rule_keeps_few_right_points(tmp_path):
    import shutil

    from fgam.modeldir import default_model_dir
    from fgam.train.cli import acceptance_warning

    model = tmp_path / "m"
    shutil.copytree(default_model_dir(), model)
    assert acceptance_warning(model) is None  # the bundled rule keeps nearly every right one
    data = json.loads((model / "fgam.json").read_text())
    # a rule that keeps them all, but saw few wrong candidates: said too
    few = json.loads(json.dumps(data))
    few["verifier"]["cv"]["negatives"] = 12
    (model / "fgam.json").write_text(json.dumps(few))
    assert "the accept rule saw only 12 wrong candidates" in acceptance_warning(model)
    (model / "fgam.json").write_text(json.dumps(data))
    # The warning reads the recall on the images as labelled, not on their glare copies,
    # which are harder than the line's images.
    assert data["verifier"]["cv"]["recall"] < 0.9 <= data["verifier"]["cv"]["as_labelled"]["recall"]
    data["verifier"]["cv"]["as_labelled"]["recall"] = 0.4
    (model / "fgam.json").write_text(json.dumps(data))
    assert "keeps only 40% of the right candidates" in acceptance_warning(model)
    assert "expect many alarms" in acceptance_warning(model)
    assert "a joint left unlabelled counts as a wrong one" in acceptance_warning(model)
    assert "train again with another --seed" in acceptance_warning(model)
    # rules fitted before the glare copies have one recall
    del data["verifier"]["cv"]["as_labelled"]
    data["verifier"]["cv"]["recall"] = 0.05
    (model / "fgam.json").write_text(json.dumps(data))
    assert "keeps only 5% of the right candidates" in acceptance_warning(model)
    assert "expect an alarm on nearly every image" in acceptance_warning(model)
    data["verifier"]["cv"]["recall"] = 0.5
    (model / "fgam.json").write_text(json.dumps(data))
    assert "keeps only 50% of the right candidates" in acceptance_warning(model)
    keys = ("image", "glare_copy", "point", "logit", "detector_confidence", "label_distance_px")
    data["scores"]["acceptance"]["limiting_negatives"] = [
        dict(zip(keys, row, strict=True))
        for row in (
            ("images/0055.png", 1, [1111.84, 352.3], 4.59, 0.48, 600.1),
            ("images/0003.png", 0, [20.0, 30.0], 4.0, 0.3, None),
        )
    ]
    (model / "fgam.json").write_text(json.dumps(data))
    warning = acceptance_warning(model)
    assert (
        "images/0055.png under a laid-over glare (1112, 352), detector confidence 0.48, "
        "600 px from a label; "
        "images/0003.png (20, 30), detector confidence 0.30, in an image without labels"
    ) in warning
    # the highest in a glare copy: --glare-rate 0 is named for a line without glare
    assert "The highest lies in a copy of its image with a glare laid over it" in warning
    assert "train with --glare-rate 0" in warning
    data["scores"]["acceptance"]["limiting_negatives"][0]["glare_copy"] = 0
    (model / "fgam.json").write_text(json.dumps(data))
    assert "--glare-rate 0" not in acceptance_warning(model)
    data["scores"]["acceptance"]["limiting_negatives"][0]["glare_copy"] = 1
    # with the images' label counts (fgam train writes them since), an image holding
    # fewer labels than most (k = 2 here) is pointed out; one without labels is not
    assert data["k"] == 2
    limiting = data["scores"]["acceptance"]["limiting_negatives"]
    for negative, held in zip(limiting, (1, 0), strict=True):
        negative["image_labels"] = held
    (model / "fgam.json").write_text(json.dumps(data))
    warning = acceptance_warning(model)
    assert (
        "600 px from a label, in an image with 1 of the 2 labels most hold: one left "
        "unlabelled?; images/0003.png (20, 30), detector confidence 0.30, in an image "
        "without labels ("
    ) in warning
    assert "just beyond the tolerance" not in warning
    # wrong candidates that lie on labelled tips, just beyond the tolerance: --tol is named
    for negative, dist in zip(limiting, (10.4, 11.8), strict=True):
        negative["label_distance_px"] = dist
    (model / "fgam.json").write_text(json.dumps(data))
    warning = acceptance_warning(model)
    assert "They lie on labelled tips, just beyond the tolerance of 7 px" in warning
    assert "train with --tol at your tolerance" in warning
    assert "down to which `fgam localize` searches" not in warning  # boxes of 0.48, 0.3
    # boxes the runtime never searches: the warning says why they count
    for negative in limiting:
        negative["detector_confidence"] = 0.06
    (model / "fgam.json").write_text(json.dumps(data))
    warning = acceptance_warning(model)
    assert (
        "Their boxes are below the confidence of 0.25 down to which `fgam localize` searches"
    ) in warning
    data["verifier"], data["context"], data["fill_confidence"] = None, None, None
    data["scores"]["acceptance"] = {"verifier": "not fitted: the detector found no ROI"}
    (model / "fgam.json").write_text(json.dumps(data))
    assert "no accept rule (not fitted: the detector found no ROI)" in acceptance_warning(model)


def test_train_warns_when_the_best_epoch_comes_late(tmp_path):
    import shutil

    from fgam.modeldir import default_model_dir
    from fgam.train.cli import schedule_warning

    model = tmp_path / "m"
    shutil.copytree(default_model_dir(), model)
    data = json.loads((model / "fgam.json").read_text())
    training = data["training"]
    assert training["epochs_frozen"] + training["epochs"] - training["best_epoch"] > 20
    assert schedule_warning(model, "ann.json") is None  # its best came 60 epochs early

    def warning_with(**changes):
        (model / "fgam.json").write_text(json.dumps({**data, "training": {**training, **changes}}))
        return schedule_warning(model, "ann.json")

    total = training["epochs_frozen"] + training["epochs"]
    late = warning_with(best_epoch=total - 5)
    assert f"(epoch {total - 5} of {total})" in late
    assert f"--data ann.json --out {model} --resume --epochs {2 * training['epochs']}`" in late
    # the last fifth of the second stage counts as late; a short second stage never warns
    assert warning_with(best_epoch=total - training["epochs"] // 5) is None
    assert warning_with(best_epoch=total - training["epochs"] // 5 + 1) is not None
    assert warning_with(best_epoch=9, epochs=9, epochs_frozen=0) is None
    assert warning_with(best_epoch=None) is None


def test_dataset_warnings_name_images_with_extra_labels_or_another_size(tmp_path, scenes):
    from fgam.dataset import CATEGORY, Annotation, Dataset, ImageRecord, save_coco
    from fgam.train.cli import dataset_warnings

    assert dataset_warnings(scenes) == []

    def rec(i, n, size=(64, 64)):
        anns = tuple(
            Annotation(10 * i + j, i, 1, (0.0, 0.0, 10.0, 10.0), (2.0 + 3 * j, 5.0))
            for j in range(n)
        )
        return ImageRecord(i, f"images/{i}.png", *size, anns)

    recs = [rec(i, 2) for i in range(8)] + [rec(8, 3), rec(9, 2, (48, 64)), rec(10, 0, (64, 48))]
    path = save_coco(Dataset(tmp_path, recs, [CATEGORY]), tmp_path / "mixed.json")
    extra, sizes = dataset_warnings(path)
    assert extra.startswith(
        "1 of 11 images holds more labels than most (2): images/8.png (3). The model gives "
        "at most 2 points per image"
    )
    assert sizes.startswith(
        "2 of 11 images are not 64x64 px like the rest: images/9.png (48x64), "
        "images/10.png (64x48). The network sees every image resized"
    )
    # Several categories in use are pooled into the one class: named, with their counts.
    nut = {"id": 2, "name": "nut", "keypoints": ["tip"], "skeleton": []}
    bolt = {"id": 3, "name": "bolt", "keypoints": ["tip"], "skeleton": []}  # declared, unused
    recs = [rec(i, 2) for i in range(4)]
    recs[3] = dataclasses.replace(
        recs[3], annotations=(dataclasses.replace(recs[3].annotations[0], category_id=2),)
    )
    path = save_coco(Dataset(tmp_path, recs, [CATEGORY, nut, bolt]), tmp_path / "cats.json")
    (pooled,) = dataset_warnings(path)
    assert pooled.startswith(
        "the labels use 2 categories, joint (id 1): 6 labels, nut (id 2): 1 label. fgam "
        "trains one class of points with one keypoint, so they are trained as one class"
    )
    one = save_coco(Dataset(tmp_path, recs[:3], [CATEGORY, nut]), tmp_path / "one.json")
    assert dataset_warnings(one) == []  # nut declared but unused


@pytest.mark.parametrize(
    ("field", "value", "match"),
    [
        ("lr", float("nan"), "lr must be a positive learning rate, got nan"),
        ("lr_finetune", float("inf"), "lr_finetune must be a positive learning rate, got inf"),
        ("lr", 0.0, "lr must be a positive learning rate"),
        ("width", float("nan"), "width must be positive and at most 4"),
        ("width", 1e6, "width must be positive and at most 4"),
    ],
)
def test_options_refuse_rates_and_widths_that_are_not_finite(field, value, match):
    with pytest.raises(ValueError, match=match):
        TrainOptions(data="d", out="m", **{field: value}).validate()


def test_the_tips_look_is_learned_from_visible_labels_alone(scenes):
    from fgam.dataset import load_coco
    from fgam.train.model import ArchConfig
    from fgam.train.pipeline import _prepare_meta

    data = load_coco(scenes)
    hidden = data.images[0].annotations[0]
    occluded = dataclasses.replace(
        data,
        images=[
            dataclasses.replace(r, annotations=tuple(
                dataclasses.replace(a, visibility=1) if a is hidden else a for a in r.annotations
            ))
            for r in data.images
        ],
    )  # fmt: skip
    dropped = dataclasses.replace(
        data,
        images=[
            dataclasses.replace(r, annotations=tuple(a for a in r.annotations if a is not hidden))
            for r in data.images
        ],
    )
    options = TrainOptions(data=scenes, out="m")
    arch = ArchConfig("fgam", 0.25, (128, 160))
    meta_occluded = _prepare_meta(occluded, options, arch)
    meta_dropped = _prepare_meta(dropped, options, arch)
    meta_all = _prepare_meta(data, options, arch)
    for a, b in zip(meta_occluded["templates"], meta_dropped["templates"], strict=True):
        assert np.array_equal(a, b)
    assert meta_occluded["safeguards"] == meta_dropped["safeguards"]
    assert meta_occluded["refine_fit"] == meta_dropped["refine_fit"]
    # the occluded label still counts as a point of the training set
    assert meta_occluded["training"]["n_points"] == meta_all["training"]["n_points"]
    assert not all(
        np.array_equal(a, b)
        for a, b in zip(meta_all["templates"], meta_dropped["templates"], strict=True)
    )


def test_an_out_that_is_a_file_is_refused_before_training(tmp_path, scenes, capsys):
    from fgam.cli import main

    out = tmp_path / "run.log"
    out.write_text("a log, not a model folder")
    code = main(["train", "--data", str(scenes), "--out", str(out), "--epochs-frozen", "1",
                 "--epochs", "0", "--quiet"])  # fmt: skip
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and err == [f"fgam train: error: {str(out)!r} exists and is not a directory"]
    assert out.read_text() == "a log, not a model folder"


def test_the_sizes_are_named_before_the_network_trains(scenes, tmp_path, capsys, monkeypatch):
    import fgam.train.pipeline as pipeline

    def stop(*args, **kwargs):
        raise KeyboardInterrupt  # the engineer, having read the sizes

    monkeypatch.setattr(pipeline, "train_network", stop)
    argv = ["--data", str(scenes), "--out", str(tmp_path / "m"), "--input-size", "128x160",
            "--quiet"]  # fmt: skip
    with pytest.raises(KeyboardInterrupt):
        run_train(_parse(add_train_arguments, argv))
    err = capsys.readouterr().err
    assert "fgam train: " in err and "network input 128x160 (given), template 40x30" in err
