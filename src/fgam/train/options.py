"""Options of ``fgam train`` and ``fgam export`` as plain dataclasses (no torch needed)."""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from fgam.errors import InvalidArgument
from fgam.glare import GLARE_SHARE

__all__ = [
    "ARCHS",
    "DEFAULT_CROP",
    "DEFAULT_INPUT",
    "DEFAULT_WIDTH",
    "SIZE_MULTIPLE",
    "RUN_OPTIONS",
    "TrainOptions",
    "ExportOptions",
]

#: Architectures ``fgam train --arch`` accepts.
ARCHS = ("fgam", "yolov3-tiny")
#: Network input ``(height, width)`` per architecture for the paper's camera: the FGAM
#: model sees its 1024 x 1280 images at a quarter of their resolution (for other cameras
#: ``fgam train`` scales it, :func:`fgam.train.scale.network_input`), the original
#: Tiny-YOLOv3 uses darknet's 416 x 416 for every camera.
DEFAULT_INPUT = {"fgam": (256, 320), "yolov3-tiny": (416, 416)}
#: How ``fgam train --match`` lets NCC treat clipped pixels (see :class:`TrainOptions`).
MATCH_MODES = ("plain", "masked")
#: With plain matching, a point whose template patch is more than this share clipped is
#: turned down as overexposed (stated, the upper bound of the 50-80 % exposure class).
PLAIN_CLIPPED_LIMIT = 0.8
#: Default width multiplier per architecture.
DEFAULT_WIDTH = {"fgam": 0.5, "yolov3-tiny": 1.0}
#: Default training crop per architecture (the whole input for yolov3-tiny).
DEFAULT_CROP = {"fgam": (128, 160), "yolov3-tiny": (416, 416)}
#: Input sides must be multiples of this (the deepest pooling of the architecture).
SIZE_MULTIPLE = {"fgam": 8, "yolov3-tiny": 32}
#: The schedule of a run, recorded in its checkpoints (``meta["training"]``), which a
#: resumed run can take from there (:attr:`TrainOptions.from_run`).
RUN_OPTIONS = ("epochs_frozen", "epochs", "batch_size", "lr", "lr_finetune")
#: How a run draws its training batches, recorded in its checkpoints too (the crop as the
#: network saw it, the glare rate as applied), which a resumed run takes from there in the
#: same way.
SAMPLING_OPTIONS = ("seed", "augment", "glare_rate", "crop")
#: The distance (px) within which a candidate counts as right, recorded in the checkpoint;
#: a resumed run keeps the run's (its templates and safeguards were fitted by it).
TOLERANCE = 7.0


@dataclass
class TrainOptions:
    """Everything ``fgam train`` needs.

    Attributes
    ----------
    data : Path
        COCO keypoints JSON of the training images.
    out : Path
        Model directory to write (checkpoints and logs go beside the model files).
    arch : str
        One of :data:`ARCHS`.
    width : float or None
        Channel width multiplier; None takes :data:`DEFAULT_WIDTH`.
    input_size : tuple of int or None
        Network input ``(height, width)``. None (the default): for ``fgam``, the input that
        shows the training images' ROIs at the size :data:`DEFAULT_INPUT` shows the
        paper's, with the images' own aspect ratio (:func:`fgam.train.scale.network_input`;
        256 x 320 for the paper's camera); for ``yolov3-tiny``, :data:`DEFAULT_INPUT`.
    init : Path or None
        Darknet ``yolov3-tiny.weights`` for a pretrained front; None trains from scratch.
    epochs_frozen : int
        Epochs of the first stage (lr `lr`; pretrained front frozen when `init` is given).
    epochs : int
        Epochs of the second stage (lr `lr_finetune`, everything trainable).
    batch_size, lr, lr_finetune : int, float, float
        Mini-batch size and the learning rates of the two stages (Adam 0.9, 0.999, 1e-8).
        The paper's 32 suits a front pretrained on COCO; from scratch on about 100 images
        it gives 3 steps an epoch, and 8 (four times the steps, less time an epoch on a
        CPU) trains a detector that keeps more tips, glare-washed ones above all.
    val_fraction : float
        Fraction of the images held out for validation (at least one image).
    seed : int
        Seeds the split, the initialisation, the augmentation and the batch order.
    resume : bool
        Continue from ``out/last.pt`` if it exists.
    from_run : tuple of str
        Names of :data:`RUN_OPTIONS` and :data:`SAMPLING_OPTIONS` that a resumed run takes
        from its checkpoint instead of this object (:meth:`resumed`); ``fgam train`` names
        those its command line leaves out, so ``--resume --epochs N`` keeps the run's
        first stage, learning rates, batch size, seed, crop and augmentation. A fresh run
        uses the values here.
    threads : int or None
        Torch CPU threads; None means 2.
    lambda_coord, lambda_noobj : float
        Weights of the coordinate and no-object confidence terms of the YOLO loss.
    assign_iou : float
        A box is also a positive for every anchor whose shape IoU with it is at least
        this (1.0: the best anchor only).
    gradient : str
        How the loss's squared errors of sigmoid outputs are differentiated:
        ``"darknet"`` (darknet's delta ``2 (sigmoid - target)`` per logit, without the
        sigmoid's derivative, which learns the confidences many times faster) or
        ``"squared"`` (the plain derivative).
    augment : bool
        Random shear, zoom, flips, brightness and noise on training batches.
    glare_rate : float
        Share of the augmented training images that also get glare, clipped at the
        white level (:func:`fgam.train.augment.add_glare`); 0 turns it off.
    crop : tuple of int or None
        Train on random crops of this ``(height, width)`` of the (augmented) network
        input, centred near a box 4 times in 5: cheaper steps, so more of them in the
        same time. None takes :data:`DEFAULT_CROP` (clipped to the input); the input
        size itself trains on whole images. Validation and export always see the
        whole input.
    template_size : tuple of int or None
        ``(height, width)`` of the tip templates for rods arriving from the left or right
        (quarter-turned orientations get ``(width, height)``), with the search margin and
        refiner steps scaled by its area over the paper's 40 x 30. None (the default)
        takes the scale from the labelled boxes (:mod:`fgam.train.scale`): the paper's
        sizes for ROIs of about 100 px, which suit tips about 32 px across.
    preselect : int
        Templates per ROI that the model's matcher keeps, after a half-resolution pass
        over all of them, for the full match (default 2; 0: every template in full);
        stored in ``fgam.json``. The accept rule is fitted on the candidates of this
        search and of the full one, since on new images the pass may keep any template.
    match : str
        How NCC treats clipped pixels: ``"plain"`` (default) correlates every pixel, so a
        tip that is itself washed out is still matched by its outline against what
        surrounds it, and a point is turned down as overexposed when more than
        :data:`PLAIN_CLIPPED_LIMIT` of its patch is clipped; ``"masked"`` leaves clipped
        pixels out of the sums (masked NCC) and judges a point by the share of the
        template's pixels and variance left unclipped.
    glare_check : float
        With plain matching, the clipped share of a point's patch from which it must agree
        with the template clipped alike (:mod:`fgam.glare`; default
        :data:`fgam.glare.GLARE_SHARE`; 0: never). Stored in ``fgam.json``.
    tolerance : float
        A candidate within this many px of its label is right, and any other wrong, when
        the scale, the safeguards and the accept rule are fitted (default
        :data:`TOLERANCE`, the paper's 1 mm at its camera). A camera that sees the parts
        finer needs more px for the same mm, and a point as far off counts as right on
        its line; ``fgam evaluate --tol`` judges by the same.
    progress : bool
        Draw a progress bar on stderr.
    """

    data: Path
    out: Path
    arch: str = "fgam"
    width: float | None = None
    input_size: tuple[int, int] | None = None
    init: Path | None = None
    epochs_frozen: int = 150
    epochs: int = 100
    batch_size: int = 8
    lr: float = 1e-3
    lr_finetune: float = 1e-4
    val_fraction: float = 0.15
    seed: int = 0
    resume: bool = False
    from_run: tuple[str, ...] = ()
    threads: int | None = None
    lambda_coord: float = 5.0
    lambda_noobj: float = 0.5
    assign_iou: float = 0.5
    gradient: str = "darknet"
    augment: bool = True
    glare_rate: float = 0.3
    crop: tuple[int, int] | None = None
    template_size: tuple[int, int] | None = None
    preselect: int = 2
    match: str = "plain"
    glare_check: float = GLARE_SHARE
    tolerance: float = TOLERANCE
    progress: bool = True

    def schedule(self) -> dict[str, Any]:
        """The :data:`RUN_OPTIONS` of these options, as a checkpoint records them."""
        return {name: getattr(self, name) for name in RUN_OPTIONS}

    def sampling(self, input_size: tuple[int, int]) -> dict[str, Any]:
        """The :data:`SAMPLING_OPTIONS` as a checkpoint records them, for a network input of
        `input_size`: the crop the batches get (None: whole images), and the glare rate
        applied (0 without augmentation)."""
        crop = self.resolved_crop(input_size)
        return {
            "seed": self.seed,
            "augment": self.augment,
            "glare_rate": self.glare_rate if self.augment else 0.0,
            "crop": list(crop) if crop else None,
        }

    def resumed(
        self, training: dict[str, Any], input_size: tuple[int, int] | None = None
    ) -> TrainOptions:
        """These options for continuing the run whose summary is `training`.

        Each option named in :attr:`from_run` takes the value the run recorded
        (``meta["training"]`` of its checkpoint; kept here where it records none). A crop
        recorded as None (whole images) becomes `input_size`, the run's network input. A
        run recorded before ``augment`` was gives its glare rate only where it is above 0
        (0 also stood for no augmentation).
        """
        taken = {n: training[n] for n in self.from_run if training.get(n) is not None}
        if "crop" in taken:
            taken["crop"] = tuple(int(v) for v in taken["crop"])
        elif "crop" in self.from_run and "crop" in training and input_size is not None:
            taken["crop"] = tuple(input_size)  # whole images
        if "augment" not in training and not taken.get("glare_rate", 1.0):
            del taken["glare_rate"]
        return replace(self, **taken, from_run=())

    def resolved_glare_check(self) -> float | None:
        """The model's ``glare_check``: None with masked matching or a share of 0."""
        if self.match == "masked" or self.glare_check == 0:
            return None
        return float(self.glare_check)

    def resolved_width(self) -> float:
        """The width multiplier, with the architecture's default filled in."""
        return float(self.width if self.width is not None else DEFAULT_WIDTH[self.arch])

    def resolved_input(self, auto: tuple[int, int] | None = None) -> tuple[int, int]:
        """The network input size: the option, else `auto` for ``fgam``, else the default.

        `auto` is the input the training data asks for (``fgam train`` passes
        :func:`fgam.train.scale.network_input`).
        """
        if self.input_size is not None:
            size = self.input_size
        elif auto is not None and self.arch == "fgam":
            size = auto
        else:
            size = DEFAULT_INPUT[self.arch]
        return (int(size[0]), int(size[1]))

    def resolved_crop(self, input_size: tuple[int, int] | None = None) -> tuple[int, int] | None:
        """The training crop within `input_size`, or None for whole images.

        `input_size` is the network's (default: :meth:`resolved_input`).
        """
        h, w = input_size if input_size is not None else self.resolved_input()
        crop = self.crop if self.crop is not None else DEFAULT_CROP[self.arch]
        crop = (min(int(crop[0]), h), min(int(crop[1]), w))
        return None if crop == (h, w) else crop

    def validate(self, auto: tuple[int, int] | None = None) -> None:
        """Raise ValueError naming the first bad option.

        `auto` is the input the data asks for (:meth:`resolved_input`); until it is known,
        an automatic input cannot judge whether a crop fits it.
        """
        known = (*RUN_OPTIONS, *SAMPLING_OPTIONS, "tolerance")
        unknown = sorted(set(self.from_run) - set(known))
        if unknown:
            names = ", ".join(known)
            raise InvalidArgument(f"from_run takes {names}, got {unknown}")
        if self.arch not in ARCHS:
            raise InvalidArgument(f"unknown architecture {self.arch!r}; choose one of {ARCHS}")
        if not (0 < self.resolved_width() <= 4):
            raise InvalidArgument(f"width must be positive and at most 4, got {self.width}")
        m = SIZE_MULTIPLE[self.arch]
        h, w = self.resolved_input(auto)
        if h <= 0 or w <= 0 or h % m or w % m:
            raise InvalidArgument(
                f"input size of {self.arch} must be positive multiples of {m}, got {h}x{w}"
            )
        if self.crop is not None:
            ch, cw = self.crop
            known = self.input_size is not None or auto is not None or self.arch != "fgam"
            inside = not known or (ch <= h and cw <= w)
            if ch <= 0 or cw <= 0 or ch % m or cw % m or not inside:
                raise InvalidArgument(
                    f"crop must be positive multiples of {m} within the input {h}x{w}, "
                    f"got {ch}x{cw}"
                )
        if self.epochs_frozen < 0 or self.epochs < 0 or self.epochs_frozen + self.epochs == 0:
            raise InvalidArgument("epoch counts must be >= 0 and not both 0")
        if self.batch_size < 1:
            raise InvalidArgument(f"batch size must be >= 1, got {self.batch_size}")
        for name, lr in (("lr", self.lr), ("lr_finetune", self.lr_finetune)):
            if not (0 < lr < 1e3):  # NaN and infinities too
                raise InvalidArgument(f"{name} must be a positive learning rate, got {lr}")
        if not 0.0 < self.val_fraction < 1.0:
            raise InvalidArgument(f"val_fraction must lie in (0, 1), got {self.val_fraction}")
        if self.gradient not in ("darknet", "squared"):
            raise InvalidArgument(f"gradient must be 'darknet' or 'squared', got {self.gradient!r}")
        if not 0.0 <= self.glare_rate <= 1.0:
            raise InvalidArgument(f"glare rate must lie in [0, 1], got {self.glare_rate}")
        if self.threads is not None and self.threads < 1:
            raise InvalidArgument(f"threads must be >= 1, got {self.threads}")
        if self.preselect < 0:
            raise InvalidArgument(f"preselect must be >= 0, got {self.preselect}")
        if self.match not in MATCH_MODES:
            raise InvalidArgument(
                f"match must be one of {', '.join(MATCH_MODES)}, got {self.match!r}"
            )
        if not 0.0 < self.tolerance <= 100.0:  # NaN too
            raise InvalidArgument(f"tolerance must lie in (0, 100] px, got {self.tolerance}")
        if not 0.0 <= self.glare_check <= 1.0:
            raise InvalidArgument(
                f"glare_check must lie in [0, 1] (0: never), got {self.glare_check}"
            )
        if self.template_size is not None:
            th, tw = self.template_size
            if not (8 <= th <= 256 and 8 <= tw <= 256):
                raise InvalidArgument(f"template sides must lie in [8, 256] px, got {th}x{tw}")


@dataclass
class ExportOptions:
    """Options of ``fgam export``: a checkpoint in, a complete model directory out."""

    checkpoint: Path
    out: Path
    check_cv2: bool = True
