"""darknet ``.weights`` files: read, write (for tests) and load into a :class:`YoloNet`.

Layout (little-endian): int32 ``major``, ``minor``, ``revision``; the ``seen`` counter,
int64 when ``major * 10 + minor >= 2`` (and both are below 1000) else int32; then per
convolution, in cfg order, the batch-norm beta, gamma, running mean and running variance
(or the bias where the layer has no batch norm), then the weights in OIHW order, all
float32. The file holds no shapes, so a reader needs the layer list of its cfg.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from fgam._atomic import atomic_write_bytes
from fgam.errors import InvalidModel

__all__ = [
    "YOLOV3_TINY_CONVS",
    "ConvSpec",
    "DarknetConv",
    "DarknetWeights",
    "read_darknet_weights",
    "write_darknet_weights",
    "load_pretrained",
]


@dataclass(frozen=True)
class ConvSpec:
    """One ``[convolutional]`` section: filters, input channels, kernel size, batch norm."""

    filters: int
    channels: int
    size: int
    batch_norm: bool


#: The 13 convolutions of darknet's ``yolov3-tiny.cfg`` (RGB input, 80 COCO classes).
YOLOV3_TINY_CONVS: tuple[ConvSpec, ...] = (
    ConvSpec(16, 3, 3, True),
    ConvSpec(32, 16, 3, True),
    ConvSpec(64, 32, 3, True),
    ConvSpec(128, 64, 3, True),
    ConvSpec(256, 128, 3, True),
    ConvSpec(512, 256, 3, True),
    ConvSpec(1024, 512, 3, True),
    ConvSpec(256, 1024, 1, True),
    ConvSpec(512, 256, 3, True),
    ConvSpec(255, 512, 1, False),
    ConvSpec(128, 256, 1, True),
    ConvSpec(256, 384, 3, True),
    ConvSpec(255, 256, 1, False),
)


@dataclass
class DarknetConv:
    """Parameters of one convolution; the batch-norm fields are None without batch norm.

    ``weight`` is float32 ``(filters, channels, size, size)``; ``bias`` is the convolution
    bias, or batch norm's beta where there is batch norm.
    """

    weight: np.ndarray
    bias: np.ndarray
    gamma: np.ndarray | None = None
    running_mean: np.ndarray | None = None
    running_var: np.ndarray | None = None


@dataclass
class DarknetWeights:
    """A parsed ``.weights`` file."""

    major: int
    minor: int
    revision: int
    seen: int
    convs: list[DarknetConv]


def _seen_is_64bit(major: int, minor: int) -> bool:
    return major * 10 + minor >= 2 and major < 1000 and minor < 1000


def read_darknet_weights(
    path: str | os.PathLike, specs: tuple[ConvSpec, ...] = YOLOV3_TINY_CONVS
) -> DarknetWeights:
    """Parse a darknet weights file whose convolutions are `specs`.

    Raises
    ------
    InvalidModel
        The file is missing, too short for `specs`, or longer than `specs` account for.
    """
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise InvalidModel(f"cannot read darknet weights {str(path)!r}: {exc}") from exc
    if len(data) < 16:
        raise InvalidModel(f"{path} is too short for a darknet weights header")
    major, minor, revision = (int(v) for v in np.frombuffer(data, "<i4", 3))
    if _seen_is_64bit(major, minor):
        seen, offset = int(np.frombuffer(data, "<i8", 1, 12)[0]), 20
    else:
        seen, offset = int(np.frombuffer(data, "<i4", 1, 12)[0]), 16
    floats = np.frombuffer(data, "<f4", (len(data) - offset) // 4, offset)
    need = sum(
        s.filters * (4 if s.batch_norm else 1) + s.filters * s.channels * s.size**2 for s in specs
    )
    if floats.size < need or (len(data) - offset) % 4:
        raise InvalidModel(
            f"{path} holds {floats.size} floats after the header; the cfg needs {need}"
        )
    if floats.size > need:
        raise InvalidModel(
            f"{path} holds {floats.size - need} more floats than the cfg's {len(specs)} "
            "convolutions need: it belongs to another architecture"
        )
    convs, i = [], 0

    def take(n: int) -> np.ndarray:
        nonlocal i
        out = floats[i : i + n].astype(np.float32)
        i += n
        return out

    for s in specs:
        if s.batch_norm:
            beta, gamma, mean, var = (take(s.filters) for _ in range(4))
        else:
            beta, gamma, mean, var = take(s.filters), None, None, None
        weight = take(s.filters * s.channels * s.size**2).reshape(
            s.filters, s.channels, s.size, s.size
        )
        convs.append(DarknetConv(weight, beta, gamma, mean, var))
    return DarknetWeights(major, minor, revision, seen, convs)


def write_darknet_weights(path: str | os.PathLike, weights: DarknetWeights) -> Path:
    """Write `weights` in darknet's layout (atomically); the inverse of the reader."""
    parts = [np.array([weights.major, weights.minor, weights.revision], "<i4").tobytes()]
    seen_type = "<i8" if _seen_is_64bit(weights.major, weights.minor) else "<i4"
    parts.append(np.array([weights.seen], seen_type).tobytes())
    for conv in weights.convs:
        fields = [conv.bias]
        if conv.gamma is not None:
            fields += [conv.gamma, conv.running_mean, conv.running_var]
        fields.append(conv.weight)
        parts.extend(np.ascontiguousarray(f, "<f4").tobytes() for f in fields)
    return atomic_write_bytes(path, b"".join(parts))


def load_pretrained(model, weights: DarknetWeights) -> int:
    """Copy the darknet layers into ``model.pretrained_layers``; returns how many were loaded.

    The first layer's RGB filters are summed into one grayscale channel (a gray image
    fed as R = G = B gives the same response). A model thinner than darknet's (width < 1)
    takes the leading filters and channels of each layer.

    Raises
    ------
    InvalidModel
        A layer of the model is larger than the file's, or kernel sizes differ.
    """
    import torch

    n = 0
    for index, block in model.pretrained_layers:
        conv, bn = block[0], block[1]
        src = weights.convs[index]
        w = src.weight
        if index == 0:
            w = w.sum(axis=1, keepdims=True)
        o, i, kh, kw = conv.weight.shape
        if w.shape[0] < o or w.shape[1] < i or w.shape[2:] != (kh, kw):
            raise InvalidModel(
                f"darknet convolution {index} has shape {w.shape}; the model's layer needs "
                f"{tuple(conv.weight.shape)}"
            )
        if src.gamma is None:
            raise InvalidModel(f"darknet convolution {index} has no batch norm; the model's has")
        with torch.no_grad():
            conv.weight.copy_(torch.from_numpy(np.ascontiguousarray(w[:o, :i])))
            bn.weight.copy_(torch.from_numpy(src.gamma[:o].copy()))
            bn.bias.copy_(torch.from_numpy(src.bias[:o].copy()))
            bn.running_mean.copy_(torch.from_numpy(src.running_mean[:o].copy()))
            bn.running_var.copy_(torch.from_numpy(src.running_var[:o].copy()))
        n += 1
    return n
