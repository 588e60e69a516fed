"""``fgam train --resume`` goes on with the run's own schedule, as its advice promises."""

from __future__ import annotations

import argparse
import csv
import re
import shlex

import pytest

torch = pytest.importorskip("torch")

from fgam.modeldir import load_model_dir  # noqa: E402
from fgam.synth import write_synthetic_dataset  # noqa: E402
from fgam.train import cli  # noqa: E402
from fgam.train.checkpoint import load_checkpoint  # noqa: E402
from fgam.train.options import TrainOptions  # noqa: E402


def _options(argv: list[str]) -> TrainOptions:
    parser = argparse.ArgumentParser()
    cli.add_train_arguments(parser)
    return cli.options_from_args(parser.parse_args(argv))


def _train(argv: list[str]) -> int:
    parser = argparse.ArgumentParser()
    cli.add_train_arguments(parser)
    return cli.run_train(parser.parse_args(argv))


def _epochs(model_dir) -> list[dict]:
    with open(model_dir / "loss.csv", newline="") as f:
        return list(csv.DictReader(f))


def test_a_resumed_run_takes_the_schedule_not_given_from_the_run():
    base = ["--data", "d.json", "--out", "m"]
    fresh = _options(base)
    assert fresh.schedule() == TrainOptions(data="d.json", out="m").schedule()  # the defaults
    opts = _options([*base, "--resume", "--epochs", "40", "--lr", "0.01"])
    sampling = {"seed", "augment", "glare_rate", "crop"}
    assert set(opts.from_run) == {
        "epochs_frozen", "batch_size", "lr_finetune", *sampling, "tolerance"
    }  # fmt: skip
    run = {"epochs_frozen": 100, "epochs": 50, "batch_size": 4, "lr": 2e-3, "lr_finetune": 3e-4}
    resumed = opts.resumed(run)
    assert resumed.schedule() == {**run, "epochs": 40, "lr": 0.01}
    assert resumed.from_run == ()
    # a run recorded without one keeps the default
    assert opts.resumed({"epochs_frozen": 100}).batch_size == fresh.batch_size
    with pytest.raises(ValueError, match="from_run takes"):
        TrainOptions(data="d", out="m", from_run=("threads",)).validate()


def test_a_resumed_run_draws_its_batches_as_the_run_did():
    base = ["--data", "d.json", "--out", "m", "--resume"]
    run = {"seed": 7, "augment": False, "glare_rate": 0.0, "crop": None}
    resumed = _options(base).resumed(run, (256, 320))
    assert (resumed.seed, resumed.augment) == (7, False)
    assert resumed.crop == (256, 320) and resumed.resolved_crop((256, 320)) is None  # whole
    assert resumed.sampling((256, 320)) == run
    run = {"seed": 3, "augment": True, "glare_rate": 0.5, "crop": [96, 128]}
    assert _options(base).resumed(run, (256, 320)).sampling((256, 320)) == run
    # what the command line gives wins
    given = _options([*base, "--seed", "1", "--no-augment", "--crop", "64x64"])
    assert given.from_run == ("epochs_frozen", "epochs", "batch_size", "lr", "lr_finetune",
                              "glare_rate", "tolerance")  # fmt: skip
    mine = given.resumed(run, (256, 320))
    assert (mine.seed, mine.augment, mine.crop, mine.glare_rate) == (1, False, (64, 64), 0.5)
    # a run recorded before `augment`: a glare rate of 0 may mean no augmentation, so the
    # command line's (here the default) stays
    old = _options(base).resumed({"seed": 2, "glare_rate": 0.0, "crop": [96, 128]}, (256, 320))
    assert (old.seed, old.augment, old.glare_rate) == (2, True, 0.3)
    assert _options(base).resumed({"glare_rate": 0.2}).glare_rate == 0.2


def test_the_printed_resume_command_continues_the_run_as_it_says(tmp_path, monkeypatch, capsys):
    scenes = write_synthetic_dataset(tmp_path / "synth", 5, seed=11)
    out = tmp_path / "model"
    argv = ["--data", str(scenes), "--out", str(out), "--width", "0.25", "--input-size",
            "64x80", "--epochs-frozen", "2", "--epochs", "1", "--batch-size", "2",
            "--lr-finetune", "3e-4", "--seed", "5", "--no-augment", "--tol", "9",
            "--quiet"]  # fmt: skip
    # A second stage of one epoch, whose end is its best: late, once short ones count.
    monkeypatch.setattr(cli, "LATE_MIN_EPOCHS", 1)
    assert _train(argv) == 0
    err = capsys.readouterr().err
    assert "network input 64x80 (given)" in err  # with --quiet too
    found = re.search(r"Continue the run \(`fgam train ([^`]*)`: (\d+) more epoch", err)
    assert found, err
    command, more = shlex.split(found.group(1)), int(found.group(2))
    assert command[-3:] == ["--resume", "--epochs", "2"] and more == 1

    assert _train([*command, "--quiet"]) == 0
    epochs = _epochs(out)
    assert [int(e["stage"]) for e in epochs] == [1, 1, 2, 2]  # the run's 2 + 1, and 1 more
    assert float(epochs[-1]["lr"]) == pytest.approx(3e-4)  # the run's --lr-finetune
    training = load_model_dir(out).config.training
    assert (training["epochs_frozen"], training["epochs"]) == (2, 2)
    assert (training["batch_size"], training["lr_finetune"]) == (2, 3e-4)
    last = load_checkpoint(out / "last.pt")
    assert last["epoch"] == 4 and last["meta"]["training"]["epochs"] == 2

    # Resumed without --epochs, the finished run has nothing left to do.
    assert _train(["--data", str(scenes), "--out", str(out), "--resume", "--quiet"]) == 0
    assert len(_epochs(out)) == 4
    training = load_model_dir(out).config.training
    assert training["epochs"] == 2
    assert (training["seed"], training["augment"], training["glare_rate"]) == (5, False, 0.0)
    # The run's tolerance, kept, is what its accept rule was fitted by.
    assert training["tolerance"] == 9.0
    acceptance = load_model_dir(out).config.scores["acceptance"]
    assert acceptance["tolerance_px"] == 9.0
    assert all(n["label_distance_px"] > 9.0 for n in acceptance.get("limiting_negatives", []))
    # Another tolerance than the run's is refused (the run's templates were fitted by it).
    with pytest.raises(ValueError, match="tolerance of 9 px, which a resumed run keeps"):
        _train([*command, "--tol", "12", "--quiet"])
    # Fewer epochs than the run has done are refused.
    with pytest.raises(ValueError, match="has done 4 epochs, more than the 2 asked for"):
        _train([*command[:-1], "0", "--quiet"])
