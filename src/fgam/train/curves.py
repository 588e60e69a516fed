"""Loss curves of a training run, as CSV and as a PNG like the paper's Fig. 7."""

from __future__ import annotations

import csv
import io
import os
from pathlib import Path

from fgam._atomic import atomic_write_text, atomic_write_with

__all__ = ["CSV_FIELDS", "write_loss_csv", "write_loss_png"]

CSV_FIELDS = ("epoch", "stage", "lr", "train_loss", "val_loss", "seconds")


def write_loss_csv(path: str | os.PathLike, history: list[dict]) -> Path:
    """One row per epoch with the columns of :data:`CSV_FIELDS` (``val_loss`` empty where
    the epoch had no validation pass)."""
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=CSV_FIELDS, extrasaction="ignore", lineterminator="\n")
    writer.writeheader()
    for row in history:
        writer.writerow(row)
    return atomic_write_text(path, buf.getvalue())


def write_loss_png(path: str | os.PathLike, history: list[dict]) -> Path:
    """Training and validation loss against the epoch; a dotted line marks the stage change."""
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib import pyplot as plt

    epochs = [r["epoch"] for r in history]
    fig, ax = plt.subplots(figsize=(6, 4), dpi=100)
    ax.plot(epochs, [r["train_loss"] for r in history], label="training loss")
    val = [(r["epoch"], r["val_loss"]) for r in history if r["val_loss"] is not None]
    ax.plot([e for e, _ in val], [v for _, v in val], label="validation loss")
    change = [
        r["epoch"] for a, r in zip(history, history[1:], strict=False) if r["stage"] != a["stage"]
    ]
    for e in change:
        ax.axvline(e - 0.5, color="grey", linestyle=":", linewidth=1)
    ax.set_xlabel("epoch")
    ax.set_ylabel("YOLO loss per image")
    if history and min([r["train_loss"] for r in history] + [v for _, v in val]) > 0:
        ax.set_yscale("log")
    ax.legend()
    ax.grid(True, alpha=0.3)
    fig.tight_layout()
    try:
        return atomic_write_with(path, lambda p: fig.savefig(p))
    finally:
        plt.close(fig)
