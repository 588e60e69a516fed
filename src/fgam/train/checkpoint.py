"""Checkpoints: one file with everything export needs, and the training state to resume.

A checkpoint is a dict saved with :func:`torch.save` holding ``format`` (an int),
``arch`` (:meth:`ArchConfig.to_dict`), ``model`` (state dict), ``meta`` (anchors, image
size, templates as uint8 arrays, safeguards dict, training summary, scores) and, for
resuming, ``epoch`` (epochs done), ``optimizer``, ``stage``, ``history``, ``best_val``,
``elapsed`` (seconds of training so far).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import torch

from fgam._atomic import atomic_write_with
from fgam.errors import InvalidModel

__all__ = ["CHECKPOINT_FORMAT", "save_checkpoint", "load_checkpoint"]

CHECKPOINT_FORMAT = 1
_REQUIRED = ("format", "arch", "model", "meta")


def save_checkpoint(path: str | os.PathLike, state: dict[str, Any]) -> Path:
    """Write `state` atomically (a reader never sees half a checkpoint)."""
    state = {"format": CHECKPOINT_FORMAT, **state}
    return atomic_write_with(path, lambda p: torch.save(state, p))


def load_checkpoint(path: str | os.PathLike) -> dict[str, Any]:
    """Read a checkpoint written by :func:`save_checkpoint`.

    Raises
    ------
    InvalidModel
        The file is missing, unreadable, or not an fgam checkpoint.
    """
    path = Path(path)
    if not path.is_file():
        raise InvalidModel(f"checkpoint {str(path)!r} does not exist")
    try:
        # numpy arrays (templates) need the full unpickler; only load trusted checkpoints
        state = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as exc:  # torch raises many types for a corrupt file
        raise InvalidModel(f"checkpoint {path} is unreadable: {exc}") from exc
    if not isinstance(state, dict) or any(k not in state for k in _REQUIRED):
        raise InvalidModel(f"{path} is not an fgam checkpoint")
    if state["format"] != CHECKPOINT_FORMAT:
        raise InvalidModel(
            f"checkpoint format {state['format']!r} is unknown "
            f"(this fgam reads {CHECKPOINT_FORMAT})"
        )
    return state
