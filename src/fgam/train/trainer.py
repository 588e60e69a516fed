"""The two-stage training loop of the paper (section IV-B), with checkpoints and resume.

Stage 1 trains for ``epochs_frozen`` epochs at ``lr`` with the pretrained front frozen
(its batch-norm statistics too); stage 2 trains everything for ``epochs`` epochs at
``lr_finetune``. Without a pretrained front both stages train everything. Each stage
starts a fresh Adam (0.9, 0.999, 1e-8). After every epoch ``last.pt`` is written, and
``best.pt`` when the validation loss is the lowest so far among the epochs of the last
stage (stage 2, or stage 1 when there is no stage 2: the weights of the large-lr stage
jitter too much from epoch to epoch for a small validation set to rank them). So the
validation loss is computed every epoch of that last stage, and in a stage 1 followed by
a stage 2 only every :data:`VAL_EVERY` epochs and at its end, for the curves.
``loss.csv`` follows along and ``loss.png`` is drawn at the end. Batches and weights are
kept channels-last, the layout the CPU convolutions run fastest in.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from fgam._progress import progress
from fgam.errors import FgamError, InvalidArgument
from fgam.train.augment import AugmentParams
from fgam.train.checkpoint import save_checkpoint
from fgam.train.curves import write_loss_csv, write_loss_png
from fgam.train.data import Sample, make_batch
from fgam.train.loss import YoloLoss
from fgam.train.model import YoloNet
from fgam.train.options import TrainOptions

__all__ = ["TrainResult", "train_network", "evaluate_loss"]

LAST, BEST, CSV, PNG = "last.pt", "best.pt", "loss.csv", "loss.png"
#: Epochs between validation passes in a stage 1 that a stage 2 follows.
VAL_EVERY = 10


@dataclass
class TrainResult:
    """Outcome of :func:`train_network`."""

    best_path: Path
    last_path: Path
    history: list[dict]
    best_epoch: int
    best_val: float
    elapsed: float


def evaluate_loss(
    model: YoloNet, samples: Sequence[Sample], loss_fn: YoloLoss, batch_size: int
) -> float:
    """Mean loss per image over `samples`, without augmentation, in eval mode."""
    model.eval()
    total = 0.0
    with torch.no_grad():
        for i in range(0, len(samples), batch_size):
            chunk = samples[i : i + batch_size]
            x, boxes, points = make_batch(chunk)
            x = x.contiguous(memory_format=torch.channels_last)
            loss, _ = loss_fn(model(x), boxes, points=points)
            total += float(loss) * len(chunk)
    return total / max(len(samples), 1)


def _set_stage(model: YoloNet, frozen: bool) -> None:
    front = {id(p) for p in model.front_parameters()}
    for p in model.parameters():
        p.requires_grad_(not (frozen and id(p) in front))


def _train_mode(model: YoloNet, frozen: bool) -> None:
    model.train()
    if frozen:
        for _, block in model.pretrained_layers:
            block.eval()


def _check_resumable(done: int, options: TrainOptions) -> None:
    """Raise ValueError when a run that has done `done` epochs is asked for fewer."""
    total = options.epochs_frozen + options.epochs
    if done > total:
        raise InvalidArgument(
            f"the run in {options.out} has done {done} epochs, more than the {total} asked "
            f"for ({options.epochs_frozen} of stage 1 and {options.epochs} of stage 2): "
            f"continue it with --epochs {done - options.epochs_frozen} or more"
        )


def train_network(
    model: YoloNet,
    train: Sequence[Sample],
    val: Sequence[Sample],
    loss_fn: YoloLoss,
    options: TrainOptions,
    meta: dict[str, Any],
    pretrained: bool,
    resume_state: dict[str, Any] | None = None,
) -> TrainResult:
    """Train `model` in place and keep its best and last checkpoints in ``options.out``.

    Parameters
    ----------
    model : YoloNet
        Initialised (He, or pretrained front); on resume its weights are replaced.
    train, val : sequence of Sample
        Training and validation samples at network-input size.
    loss_fn : YoloLoss
    options : TrainOptions
        Epochs, learning rates, batch size, seed, crop, augmentation, progress.
    meta : dict
        Stored in every checkpoint (anchors, templates, safeguards, summary, ...).
    pretrained : bool
        Whether the front holds pretrained weights (then stage 1 freezes it).
    resume_state : dict, optional
        A checkpoint from :func:`fgam.train.checkpoint.load_checkpoint` to continue, for
        the schedule of `options` (its epochs count from the start of the run).

    Raises
    ------
    ValueError
        The checkpoint has done more epochs than `options` ask for in all.
    """
    out = Path(options.out)
    out.mkdir(parents=True, exist_ok=True)
    model.to(memory_format=torch.channels_last)
    total_epochs = options.epochs_frozen + options.epochs
    history: list[dict] = []
    start_epoch, best_val, best_epoch, elapsed = 0, math.inf, -1, 0.0
    opt_state, opt_stage = None, None
    if resume_state is not None:
        model.load_state_dict(resume_state["model"])
        start_epoch = int(resume_state["epoch"])
        history = list(resume_state["history"])
        best_val = float(resume_state["best_val"])
        best_epoch = int(resume_state.get("best_epoch", -1))
        elapsed = float(resume_state["elapsed"])
        opt_state, opt_stage = resume_state["optimizer"], resume_state["stage"]
    _check_resumable(start_epoch, options)
    optimizer, stage = None, None
    augment_params = AugmentParams(glare_rate=options.glare_rate)
    crop = options.resolved_crop(model.config.input_size) if options.augment else None
    postfix: dict[str, float] = {}
    epochs = progress(
        range(start_epoch, total_epochs),
        total=total_epochs - start_epoch,
        desc="train",
        enabled=options.progress,
        postfix=postfix,
    )
    for epoch in epochs:
        t0 = time.perf_counter()
        new_stage = 1 if epoch < options.epochs_frozen else 2
        frozen = pretrained and new_stage == 1
        if new_stage != stage:
            stage = new_stage
            _set_stage(model, frozen)
            lr = options.lr if stage == 1 else options.lr_finetune
            params = [p for p in model.parameters() if p.requires_grad]
            optimizer = torch.optim.Adam(params, lr=lr, betas=(0.9, 0.999), eps=1e-8)
            if opt_state is not None and opt_stage == stage:
                optimizer.load_state_dict(opt_state)
            opt_state = None
        rng = np.random.default_rng([options.seed, epoch])
        order = rng.permutation(len(train))
        batches = [
            order[i : i + options.batch_size] for i in range(0, len(order), options.batch_size)
        ]
        _train_mode(model, frozen)
        run_loss, seen = 0.0, 0
        for idx in batches:
            x, boxes, points = make_batch(
                [train[i] for i in idx],
                rng if options.augment else None,
                params=augment_params,
                crop=crop,
            )
            x = x.contiguous(memory_format=torch.channels_last)
            loss, _ = loss_fn(model(x), boxes, points=points)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
            run_loss += float(loss.detach()) * len(idx)
            seen += len(idx)
        candidate = stage == 2 or options.epochs == 0
        validate = candidate or (epoch + 1) % VAL_EVERY == 0 or epoch + 1 == options.epochs_frozen
        val_loss = evaluate_loss(model, val, loss_fn, options.batch_size) if validate else None
        postfix.update(stage=stage, loss=run_loss / max(seen, 1))
        if val_loss is not None:
            postfix.update(val=val_loss)
        seconds = time.perf_counter() - t0
        elapsed += seconds
        history.append(
            {
                "epoch": epoch + 1,
                "stage": stage,
                "lr": optimizer.param_groups[0]["lr"],
                "train_loss": run_loss / max(seen, 1),
                "val_loss": val_loss,
                "seconds": round(seconds, 3),
            }
        )
        state = {
            "arch": model.config.to_dict(),
            "model": model.state_dict(),
            "meta": meta,
            "epoch": epoch + 1,
            "stage": stage,
            "optimizer": optimizer.state_dict(),
            "history": history,
            "elapsed": elapsed,
        }
        if candidate and val_loss < best_val:
            best_val, best_epoch = val_loss, epoch + 1
            save_checkpoint(out / BEST, {**state, "best_val": best_val, "best_epoch": best_epoch})
        save_checkpoint(out / LAST, {**state, "best_val": best_val, "best_epoch": best_epoch})
        write_loss_csv(out / CSV, history)
    if not (out / BEST).is_file():
        raise FgamError(f"{out / BEST} is missing: the run has no finished epoch")
    write_loss_png(out / PNG, history)
    return TrainResult(out / BEST, out / LAST, history, best_epoch, best_val, elapsed)
