"""The training loop on tiny synthetic samples: checkpoints, curves, seed, resume, learning."""

from __future__ import annotations

import csv
from pathlib import Path

import cv2
import numpy as np
import pytest

torch = pytest.importorskip("torch")

from fgam.train.checkpoint import load_checkpoint  # noqa: E402
from fgam.train.data import Sample, make_batch, make_sample  # noqa: E402
from fgam.train.loss import YoloLoss  # noqa: E402
from fgam.train.metrics import detection_scores  # noqa: E402
from fgam.train.model import ArchConfig, build_model  # noqa: E402
from fgam.train.options import TrainOptions  # noqa: E402
from fgam.train.trainer import train_network  # noqa: E402

SIZE = (64, 80)
ANCHORS = [[(14.0, 14.0), (16.0, 16.0), (18.0, 18.0)], [(8.0, 8.0), (10.0, 10.0), (12.0, 12.0)]]


def _disc_samples(n, seed=0):
    """Images with one or two bright discs of radius ~6 px on a noisy background."""
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        img = rng.normal(60, 8, SIZE).clip(0, 255).astype(np.uint8)
        boxes, points = [], []
        for _ in range(1 + i % 2):
            r = rng.uniform(5, 7)
            c = rng.uniform([12, 12], [SIZE[1] - 12, SIZE[0] - 12])
            cv2.circle(img, (int(c[0]), int(c[1])), int(r), 230, -1)
            boxes.append([c[0] - r - 1, c[1] - r - 1, c[0] + r + 1, c[1] + r + 1])
            points.append(c)
        out.append(Sample(img, np.array(boxes), np.array(points), i))
    return out


def _options(out: Path, **kw) -> TrainOptions:
    base = dict(
        data=Path("unused.json"), out=out, width=0.25, input_size=SIZE, epochs_frozen=2,
        epochs=1, batch_size=4, seed=3, progress=False,
    )  # fmt: skip
    base.update(kw)
    return TrainOptions(**base)


def _run(out: Path, train, val, resume_state=None, **kw):
    opts = _options(out, **kw)
    torch.manual_seed(opts.seed)
    model = build_model(ArchConfig("fgam", 0.25, SIZE))
    res = train_network(
        model,
        train,
        val,
        YoloLoss(ANCHORS, (8, 4), keypoints=1),
        opts,
        {"note": 1},
        False,
        resume_state,
    )
    return model, res


def test_run_writes_checkpoints_and_curves(tmp_path):
    train, val = _disc_samples(8), _disc_samples(2, seed=9)
    _, res = _run(tmp_path, train, val)
    assert [r["epoch"] for r in res.history] == [1, 2, 3]
    assert [r["stage"] for r in res.history] == [1, 1, 2]
    assert [r["lr"] for r in res.history] == [1e-3, 1e-3, 1e-4]
    for name in ("best.pt", "last.pt", "loss.csv", "loss.png"):
        assert (tmp_path / name).is_file()
    with open(tmp_path / "loss.csv") as f:
        rows = list(csv.DictReader(f))
    # stage 1 is validated only at its end (and every VAL_EVERY epochs), stage 2 every epoch
    assert len(rows) == 3 and rows[0]["val_loss"] == ""
    assert float(rows[1]["val_loss"]) > 0 and float(rows[2]["val_loss"]) > 0
    best = load_checkpoint(tmp_path / "best.pt")
    assert best["meta"] == {"note": 1}
    # the best is chosen among the epochs of the last stage
    assert best["best_val"] == min(r["val_loss"] for r in res.history if r["stage"] == 2)
    assert best["epoch"] == 3
    assert cv2.imread(str(tmp_path / "loss.png")) is not None


def test_same_seed_same_run_and_resume_continues_it(tmp_path):
    train, val = _disc_samples(8), _disc_samples(2, seed=9)
    full, res_full = _run(tmp_path / "a", train, val, epochs_frozen=3, epochs=1)
    twin, res_twin = _run(tmp_path / "b", train, val, epochs_frozen=3, epochs=1)
    assert [r["train_loss"] for r in res_full.history] == [
        r["train_loss"] for r in res_twin.history
    ]
    # interrupted after 2 epochs (mid stage 1), then resumed to the end
    _run(tmp_path / "c", train, val, epochs_frozen=2, epochs=0)
    state = load_checkpoint(tmp_path / "c" / "last.pt")
    resumed, res = _run(tmp_path / "c", train, val, state, epochs_frozen=3, epochs=1)
    assert len(res.history) == 4
    # the interrupted run validated every epoch (its stage 1 was its last); the full run
    # only at the end of stage 1 and in stage 2: they agree wherever both validated
    assert [r["val_loss"] is None for r in res.history] == [False] * 4
    assert [r["val_loss"] is None for r in res_full.history] == [True, True, False, False]
    np.testing.assert_allclose(
        [r["val_loss"] for r in res.history[2:]],
        [r["val_loss"] for r in res_full.history[2:]],
        rtol=1e-5,
    )
    for (k, a), b in zip(full.state_dict().items(), resumed.state_dict().values(), strict=True):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-5, msg=k)


def test_frozen_front_stays_fixed_in_stage_one(tmp_path):
    train, val = _disc_samples(4), _disc_samples(2, seed=9)
    opts = _options(tmp_path, epochs_frozen=1, epochs=0)
    torch.manual_seed(0)
    model = build_model(ArchConfig("fgam", 0.25, SIZE))
    before = {k: v.clone() for k, v in model.state_dict().items()}
    train_network(model, train, val, YoloLoss(ANCHORS, (8, 4), keypoints=1), opts, {}, True)
    after = model.state_dict()
    front = model.pretrained_layers[0][1]
    assert torch.equal(front[0].weight, before["front4.0.0.weight"])
    assert torch.equal(after["front4.0.1.running_mean"], before["front4.0.1.running_mean"])
    assert not torch.equal(after["head_shallow.weight"], before["head_shallow.weight"])


def test_a_short_run_learns_to_find_discs(tmp_path):
    train, val = _disc_samples(32), _disc_samples(8, seed=9)
    model, res = _run(tmp_path, train, val, epochs_frozen=25, epochs=0, batch_size=8)
    assert res.history[-1]["train_loss"] < 0.5 * res.history[0]["train_loss"]
    model.load_state_dict(load_checkpoint(res.best_path)["model"])
    scores = detection_scores(model, val, ANCHORS, confidence=0.5)
    assert scores["recall"] >= 0.75 and scores["precision"] >= 0.75


def test_make_sample_scales_boxes_and_uses_the_runtime_resize():
    from fgam.attention import preprocess

    rng = np.random.default_rng(0)
    gray = rng.integers(0, 256, (256, 320), dtype=np.uint8)
    s = make_sample(gray, np.array([[40.0, 20.0, 16.0, 8.0]]), np.array([[48.0, 24.0]]), SIZE)
    np.testing.assert_allclose(s.boxes, [[10.0, 5.0, 14.0, 7.0]])
    x, boxes, points = make_batch([s])
    np.testing.assert_allclose(x.numpy(), preprocess(gray, SIZE), atol=1e-6)
    assert boxes[0] is s.boxes
    assert points[0] is s.points


def test_the_glare_rate_reaches_the_augmentation(tmp_path):
    train, val = _disc_samples(8), _disc_samples(2, seed=9)
    runs = {}
    for rate in (0.0, 0.0, 1.0):
        _, res = _run(
            tmp_path / f"g{rate}-{len(runs)}",
            train,
            val,
            glare_rate=rate,
            epochs_frozen=1,
            epochs=0,
        )
        runs.setdefault(rate, []).append(res.history[0]["train_loss"])
    assert runs[0.0][0] == runs[0.0][1]  # deterministic
    assert runs[1.0][0] != runs[0.0][0]  # glare on every image changes what it trains on
