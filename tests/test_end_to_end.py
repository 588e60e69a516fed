"""The whole user path on fresh synthetic data: synth -> split -> train -> evaluate -> localize."""

import json

import pytest

from fgam.cli import main
from fgam.evaluate import failure_overlay_names


@pytest.mark.slow
def test_synth_split_train_evaluate_localize(tmp_path, capsys):
    data = tmp_path / "synth"
    assert main(["synth", "--out", str(data), "--n", "64", "--seed", "77"]) == 0
    ann = data / "annotations.json"
    assert main(["split", str(ann), "--test", "20", "--seed", "1"]) == 0
    train_json, test_json = data / "annotations-train.json", data / "annotations-test.json"
    model = tmp_path / "model"
    code = main(
        [
            "train",
            "--data",
            str(train_json),
            "--out",
            str(model),
            "--epochs-frozen",
            "150",
            "--epochs",
            "60",
            "--quiet",
        ]
    )
    assert code == 0
    for name in ("fgam.json", "model.onnx", "template_0.png", "best.pt", "loss.csv", "loss.png"):
        assert (model / name).is_file(), name
    config = json.loads((model / "fgam.json").read_text())
    fit = config["scores"]["refine"]
    assert fit["used"] and (model / "refine.npz").is_file()
    assert fit["refined_error_px"] < fit["ncc_error_px"]
    # The network's points and the accept rule: fitted, with no false accept held out.
    assert config["keypoints"] == 1 and (model / "context.npz").is_file()
    cv = config["verifier"]["cv"]
    assert cv["false_accepts"] == 0 and cv["negatives"] > 0
    # Most right candidates kept on the images as labelled (what `fgam train` warns on);
    # their copies under a laid-over glare, harder, are counted apart.
    assert cv["as_labelled"]["recall"] > 0.9
    assert cv["under_glare"]["positives"] > 0 and cv["under_glare"]["recall"] > 0.5
    assert config["confidence"] == 0.85 and config["fill_confidence"] == 0.25
    fit = config["scores"]["acceptance"]
    # the agreement radius: 1.5 times the network's largest point error on its tips, + 2 px
    expected = max(4.0, 1.5 * fit["network_error_max_px"] + 2.0)
    assert config["verifier"]["point_radius"] == pytest.approx(expected, abs=2e-3)
    capsys.readouterr()

    report = tmp_path / "report"
    assert (
        main(
            [
                "evaluate",
                "--data",
                str(test_json),
                "--model",
                str(model),
                "--report",
                str(report),
                "--json",
            ]
        )
        == 0
    )
    rows = {r["model"]: r for r in json.loads(capsys.readouterr().out)}
    fgam_row = rows["FGAM"]
    box_row = rows["Modified Tiny-YOLOv3 (box centre)"]
    # Never a wrong point, most points found, and far closer than the box centres.
    assert fgam_row["fp"] == 0
    assert sum(fgam_row["misses"].values()) == fgam_row["fn"]
    assert fgam_row["recall"] >= 0.8
    assert fgam_row["mean_error_px"] < 1.5
    assert fgam_row["recall"] > box_row["recall"]
    # The learned sub-pixel refiner brings FGAM closer than template matching alone.
    assert fgam_row["mean_error_px"] < rows["Template matching (ITMM) alone"]["mean_error_px"]
    assert (report / "table.md").is_file() and (report / "table.json").is_file()
    overlays = failure_overlay_names(fgam_row["failures"])
    assert sorted(p.name for p in (report / "failures").glob("*")) == sorted(overlays.values())

    image = data / "images" / "0000.png"
    code = main(["localize", str(image), "--model", str(model), "--json"])
    out = json.loads(capsys.readouterr().out)
    assert out["k"] == 2
    # exit 0 with k points, or 3 with an alarm saying why
    assert (code, out["ok"]) in ((0, True), (3, False))
    assert len(out["points"]) == 2 if out["ok"] else out["alarm"]
