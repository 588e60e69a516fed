"""The attention networks: the modified Tiny-YOLOv3 of the paper and the original.

``fgam``
    Tiny-YOLOv3's front (3x3 convolutions and max pools down to stride 8), detection heads
    at strides 8 and 4 instead of 32 and 16, and 1x1 convolutions added before the
    upsample, before the concat (on the stride-4 skip) and before each detection layer
    (paper section IV-A, Fig. 2).
``yolov3-tiny``
    darknet's ``yolov3-tiny.cfg`` with heads at strides 32 and 16.

Both take one grayscale channel, predict 3 anchors per head, ``num_classes`` classes and,
per anchor, ``keypoints`` points (the labelled weld point of the box, as keypoint variants
of YOLO predict it), and return the raw head tensors in the order of
:attr:`YoloNet.strides` (the layout of :mod:`fgam.modeldir`).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import torch
from torch import nn
from torch.nn import functional as F

from fgam.errors import InvalidArgument
from fgam.train.options import ARCHS, SIZE_MULTIPLE

__all__ = ["ArchConfig", "ConvBlock", "YoloNet", "build_model", "profile_model"]

#: Strides of the heads, in output order.
STRIDES = {"fgam": (8, 4), "yolov3-tiny": (32, 16)}


@dataclass(frozen=True)
class ArchConfig:
    """What :func:`build_model` builds.

    Attributes
    ----------
    arch : str
        ``"fgam"`` or ``"yolov3-tiny"``.
    width : float
        Channel multiplier applied to every layer (each keeps at least 4 channels).
    input_size : tuple of int
        Network input ``(height, width)``; multiples of the architecture's deepest pooling.
    num_anchors : int
        Anchors per head.
    num_classes : int
        Object classes.
    keypoints : int
        Points predicted per anchor (0: boxes only, as in checkpoints before format 3).
    """

    arch: str = "fgam"
    width: float = 0.5
    input_size: tuple[int, int] = (256, 320)
    num_anchors: int = 3
    num_classes: int = 1
    keypoints: int = 1

    def __post_init__(self) -> None:
        if self.arch not in ARCHS:
            raise InvalidArgument(f"unknown architecture {self.arch!r}; choose one of {ARCHS}")
        if not self.width > 0:
            raise InvalidArgument(f"width must be positive, got {self.width}")
        m = SIZE_MULTIPLE[self.arch]
        h, w = self.input_size
        if h <= 0 or w <= 0 or h % m or w % m:
            raise InvalidArgument(
                f"{self.arch} needs input sides that are multiples of {m}, got {h}x{w}"
            )
        if self.num_anchors < 1 or self.num_classes < 1:
            raise InvalidArgument("num_anchors and num_classes must be >= 1")
        if self.keypoints not in (0, 1):
            raise InvalidArgument(f"keypoints must be 0 or 1, got {self.keypoints}")

    @property
    def strides(self) -> tuple[int, ...]:
        """Head strides in output order."""
        return STRIDES[self.arch]

    @property
    def values_per_anchor(self) -> int:
        """Channels per anchor: box (4), objectness, classes, then 2 per keypoint."""
        return 5 + self.num_classes + 2 * self.keypoints

    def to_dict(self) -> dict:
        """Plain-JSON form (the checkpoint stores it)."""
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict) -> ArchConfig:
        """Inverse of :meth:`to_dict`."""
        d = dict(data)
        d["input_size"] = tuple(int(v) for v in d["input_size"])
        d.setdefault("keypoints", 0)  # checkpoints written before the keypoint head
        return cls(**d)


class ConvBlock(nn.Sequential):
    """Convolution (no bias), batch norm and leaky ReLU (0.1), as darknet's ``[convolutional]``."""

    def __init__(self, c_in: int, c_out: int, k: int):
        super().__init__(
            nn.Conv2d(c_in, c_out, k, stride=1, padding=k // 2, bias=False),
            nn.BatchNorm2d(c_out, eps=1e-5, momentum=0.1),
            nn.LeakyReLU(0.1),
        )


class MaxPoolSame(nn.Module):
    """darknet's ``size=2 stride=1`` max pool: pad right and bottom by one edge pixel."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.max_pool2d(F.pad(x, (0, 1, 0, 1), mode="replicate"), 2, 1)


def _ch(n: int, width: float) -> int:
    return max(4, int(round(n * width)))


class YoloNet(nn.Module):
    """A two-head YOLO network built from an :class:`ArchConfig`.

    Attributes
    ----------
    config : ArchConfig
    strides : tuple of int
        Head strides in output order.
    pretrained_layers : list of (int, ConvBlock)
        ``(darknet convolution index, block)`` of the layers shared with
        ``yolov3-tiny.cfg``, which ``--init`` loads and the first stage freezes.
    """

    def __init__(self, config: ArchConfig):
        super().__init__()
        self.config = config
        self.strides = config.strides
        c = lambda n: _ch(n, config.width)  # noqa: E731
        n_out = config.num_anchors * config.values_per_anchor
        pool = nn.MaxPool2d(2, 2)
        if config.arch == "fgam":
            # front of yolov3-tiny down to stride 8, then its 256-filter layer at stride 8
            self.front4 = nn.Sequential(
                ConvBlock(1, c(16), 3), pool, ConvBlock(c(16), c(32), 3), pool,
                ConvBlock(c(32), c(64), 3),
            )  # fmt: skip
            self.front8 = nn.Sequential(
                pool, ConvBlock(c(64), c(128), 3), MaxPoolSame(), ConvBlock(c(128), c(256), 3)
            )
            self.neck = ConvBlock(c(256), c(128), 1)
            self.deep = nn.Sequential(ConvBlock(c(128), c(256), 3), ConvBlock(c(256), c(128), 1))
            self.head_deep = nn.Conv2d(c(128), n_out, 1)
            self.pre_upsample = ConvBlock(c(128), c(64), 1)
            self.pre_concat = ConvBlock(c(64), c(64), 1)
            self.shallow = nn.Sequential(ConvBlock(c(128), c(64), 3), ConvBlock(c(64), c(64), 1))
            self.head_shallow = nn.Conv2d(c(64), n_out, 1)
            blocks = [self.front4[0], self.front4[2], self.front4[4], self.front8[1]]
            blocks.append(self.front8[3])
            self.pretrained_layers = list(enumerate(blocks))
        else:
            self.front4 = nn.Sequential(
                ConvBlock(1, c(16), 3), pool, ConvBlock(c(16), c(32), 3), pool,
                ConvBlock(c(32), c(64), 3), pool, ConvBlock(c(64), c(128), 3), pool,
                ConvBlock(c(128), c(256), 3),
            )  # fmt: skip
            self.front8 = nn.Sequential(
                pool, ConvBlock(c(256), c(512), 3), MaxPoolSame(), ConvBlock(c(512), c(1024), 3)
            )
            self.neck = ConvBlock(c(1024), c(256), 1)
            self.deep = ConvBlock(c(256), c(512), 3)
            self.head_deep = nn.Conv2d(c(512), n_out, 1)
            self.pre_upsample = ConvBlock(c(256), c(128), 1)
            self.pre_concat = nn.Identity()
            self.shallow = ConvBlock(c(384), c(256), 3)
            self.head_shallow = nn.Conv2d(c(256), n_out, 1)
            blocks = [self.front4[i] for i in (0, 2, 4, 6, 8)]
            blocks += [self.front8[1], self.front8[3], self.neck, self.deep]
            # darknet order: ..., conv14 (8), head conv15 (9), conv18 (10), conv21 (11), head (12)
            self.pretrained_layers = list(enumerate(blocks)) + [
                (10, self.pre_upsample),
                (11, self.shallow),
            ]
        self.upsample = nn.Upsample(scale_factor=2, mode="nearest")
        self.reset_parameters()

    def reset_parameters(self) -> None:
        """He initialisation of every convolution; heads start with a low objectness prior."""
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, a=0.1, mode="fan_in", nonlinearity="leaky_relu")
                if m.bias is not None:
                    nn.init.zeros_(m.bias)
            elif isinstance(m, nn.BatchNorm2d):
                nn.init.ones_(m.weight)
                nn.init.zeros_(m.bias)
        k = self.config.values_per_anchor
        for head in (self.head_deep, self.head_shallow):
            nn.init.normal_(head.weight, std=0.01)
            with torch.no_grad():
                prior = -math.log((1 - 0.01) / 0.01)
                for a in range(self.config.num_anchors):
                    head.bias[a * k + 4] = prior

    def front_parameters(self) -> list[nn.Parameter]:
        """Parameters of :attr:`pretrained_layers`."""
        return [p for _, block in self.pretrained_layers for p in block.parameters()]

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        skip = self.front4(x)
        route = self.neck(self.front8(skip))
        deep = self.head_deep(self.deep(route))
        up = self.upsample(self.pre_upsample(route))
        shallow = self.shallow(torch.cat([up, self.pre_concat(skip)], dim=1))
        return deep, self.head_shallow(shallow)


def build_model(config: ArchConfig) -> YoloNet:
    """The network of `config`, He-initialised."""
    return YoloNet(config)


def profile_model(model: nn.Module, input_size: tuple[int, int]) -> tuple[int, int]:
    """Parameters and multiply-accumulates of one forward pass on a 1-channel image.

    Counts convolutions only (batch norm folds into them at inference; pools, activations
    and upsampling are negligible). FLOPs are twice the MACs.

    Returns
    -------
    params : int
    macs : int
    """
    macs = 0

    def hook(m: nn.Conv2d, _inp: tuple, out: torch.Tensor) -> None:
        nonlocal macs
        k = m.kernel_size[0] * m.kernel_size[1] * (m.in_channels // m.groups)
        macs += int(out.numel()) * k

    handles = [m.register_forward_hook(hook) for m in model.modules() if isinstance(m, nn.Conv2d)]
    was_training = model.training
    model.eval()
    try:
        with torch.no_grad():
            model(torch.zeros(1, 1, *input_size))
    finally:
        for h in handles:
            h.remove()
        model.train(was_training)
    params = sum(p.numel() for p in model.parameters())
    return params, macs
