"""The model directory: what the runtime loads and what training writes.

A model directory holds

``fgam.json``
    :class:`ModelConfig` as JSON, written last (its presence marks a complete directory).
``model.onnx``
    The attention network. Input ``image``: float32 ``(1, 1, H, W)``, the image resized
    with area averaging and min-max normalised with the fixed bounds of the paper's eq. 14
    (``I / 255``, see :func:`fgam.attention.preprocess`). One output per detection head,
    in the order of ``ModelConfig.strides``: raw float32 ``(1, A * V, H / s, W / s)`` with
    ``V = 5 + C + 2 K`` values per anchor (``K = ModelConfig.keypoints``, 0 or 1) where, for
    anchor ``a``, channels ``a * V + [0, 1, 2, 3, 4, 5..., 5 + C, 6 + C]`` hold
    ``tx, ty, tw, th, t_obj, t_cls..., kx, ky``.
    A box decodes as ``cx = (sigmoid(tx) + col) * s``, ``cy = (sigmoid(ty) + row) * s``,
    ``w = anchor_w * exp(tw)``, ``h = anchor_h * exp(th)`` (network-input pixels) with
    confidence ``sigmoid(t_obj) * sigmoid(t_cls)``, and its point as
    ``x = (col + kx) * s``, ``y = (row + ky) * s``.
``template_<i>.png``
    The 8-bit grayscale templates (one per tip orientation), listed in ``templates``.
``refine.npz`` (optional, named by ``refiner``)
    The learned sub-pixel refiner of :mod:`fgam.refine`, for these templates.
``context.npz`` (optional, named by ``context``)
    The verifier's context templates (:mod:`fgam.verify`); the rule itself is the
    ``verifier`` entry of ``fgam.json``.

Format 3 added ``keypoints``, ``verifier`` and ``context``; format 2 added ``refiner``;
directories of formats 1 and 2 are still read.
"""

from __future__ import annotations

import json
import os
import shutil
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from fgam._atomic import atomic_write_text, atomic_write_with
from fgam.errors import InvalidModel
from fgam.refine import Refiner, load_refiner, save_refiner
from fgam.verify import Verifier, load_context, save_context

__all__ = [
    "FORMAT_VERSION",
    "CONFIG_NAME",
    "ModelConfig",
    "ModelFiles",
    "Safeguards",
    "default_model_dir",
    "load_model_dir",
    "save_model_dir",
]

FORMAT_VERSION = 3
READABLE_VERSIONS = (1, 2, 3)
CONFIG_NAME = "fgam.json"
ONNX_NAME = "model.onnx"
REFINER_NAME = "refine.npz"
CONTEXT_NAME = "context.npz"


@dataclass
class Safeguards:
    """Thresholds, fitted on the training data, that turn doubtful points into alarms.

    Attributes
    ----------
    ncc_floor : float
        A point whose pooled NCC score is below this is rejected.
    offset_mean : tuple of float
        Mean of ``((x - cx) / w, (y - cy) / h)`` over the training labels: where the
        point sits in its box, in box units.
    offset_radius : float
        Largest accepted distance, in box units, of a point's offset from
        `offset_mean` (the training spread with a margin).
    ambiguity_ratio : float
        A second NCC peak (farther than `exclusion_px` from the first) scoring at least
        this fraction of the first makes the point ambiguous.
    exclusion_px : float
        Radius around the peak that the second peak must lie outside of.
    saturation_level : int
        Grey level counted as overexposed (clipped).
    saturation_fraction : float
        Without `mask_clipped`: largest accepted fraction of clipped pixels under the
        matched template.
    mask_clipped : bool
        Match on the unclipped pixels only (masked NCC, :func:`fgam.matcher.locate`'s
        ``mask_level``); a point is then judged by what is left: `min_valid_share` of its
        template patch unclipped, carrying `min_structure_share` of the template's variance.
    min_valid_share, min_structure_share : float
        The exposure rule with `mask_clipped` (stated, not fitted).
    refine_max_step : float or None
        Longest sub-pixel refinement step in px that is trusted (None: no bound).
    """

    ncc_floor: float = 0.5
    offset_mean: tuple[float, float] = (0.0, 0.0)
    offset_radius: float = 0.5
    ambiguity_ratio: float = 0.95
    exclusion_px: float = 10.0
    saturation_level: int = 250
    saturation_fraction: float = 0.5
    refine_max_step: float | None = None
    mask_clipped: bool = False
    min_valid_share: float = 0.2
    min_structure_share: float = 0.2

    @property
    def mask_level(self) -> int | None:
        """The matcher's ``mask_level``: the clip level when matching masks, else None."""
        return int(self.saturation_level) if self.mask_clipped else None


@dataclass
class ModelConfig:
    """Everything the runtime needs besides the ONNX file and the templates.

    Sizes are ``(height, width)``; anchors are ``(width, height)`` in network-input pixels,
    one list of anchors per head in the order of `strides`.
    """

    arch: str
    input_size: tuple[int, int]
    strides: tuple[int, ...]
    anchors: list[list[tuple[float, float]]]
    templates: list[str]
    image_size: tuple[int, int] = (1024, 1280)
    num_classes: int = 1
    width: float = 1.0
    confidence: float = 0.85
    nms_iou: float = 0.5
    k: int = 2
    keypoints: int = 0
    template_size: tuple[int, int] = (40, 30)
    pool: int = 2
    search_margin: int = 20
    safeguards: Safeguards = field(default_factory=Safeguards)
    training: dict[str, Any] = field(default_factory=dict)
    scores: dict[str, Any] = field(default_factory=dict)
    format_version: int = FORMAT_VERSION
    model: str = ONNX_NAME
    refiner: str | None = None
    verifier: dict[str, Any] | None = None
    context: str | None = None

    def to_json(self) -> str:
        """The configuration as indented JSON."""
        return json.dumps(asdict(self), indent=2, sort_keys=False) + "\n"

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> ModelConfig:
        """Build a configuration from parsed JSON, raising :class:`InvalidModel` on bad fields."""
        if not isinstance(data, dict):
            raise InvalidModel(f"{CONFIG_NAME} must hold a JSON object")
        version = data.get("format_version")
        if version not in READABLE_VERSIONS:
            raise InvalidModel(
                f"unknown model format version {version!r} "
                f"(this fgam reads {', '.join(map(str, READABLE_VERSIONS))})"
            )
        try:
            d = dict(data)
            d["input_size"] = tuple(int(v) for v in d["input_size"])
            d["image_size"] = tuple(int(v) for v in d.get("image_size", (1024, 1280)))
            d["strides"] = tuple(int(v) for v in d["strides"])
            d["anchors"] = [[(float(a[0]), float(a[1])) for a in head] for head in d["anchors"]]
            d["templates"] = [str(t) for t in d["templates"]]
            d["template_size"] = tuple(int(v) for v in d.get("template_size", (40, 30)))
            d["format_version"] = FORMAT_VERSION
            sg = dict(d.get("safeguards", {}))
            if sg.get("refine_max_step") is not None:
                sg["refine_max_step"] = float(sg["refine_max_step"])
            if "offset_mean" in sg:
                sg["offset_mean"] = tuple(float(v) for v in sg["offset_mean"])
            d["safeguards"] = Safeguards(**sg)
            config = cls(**d)
        except (KeyError, TypeError, ValueError, IndexError) as exc:
            raise InvalidModel(f"{CONFIG_NAME} is malformed: {exc}") from exc
        config.validate()
        return config

    def validate(self) -> None:
        """Check internal consistency, raising :class:`InvalidModel`."""
        if len(self.input_size) != 2 or min(self.input_size) <= 0:
            raise InvalidModel(f"input_size must be two positive ints, got {self.input_size}")
        if len(self.strides) == 0 or len(self.anchors) != len(self.strides):
            raise InvalidModel("anchors must hold one list per stride")
        for s in self.strides:
            if s <= 0 or self.input_size[0] % s or self.input_size[1] % s:
                raise InvalidModel(f"input_size {self.input_size} is not divisible by stride {s}")
        if not self.templates:
            raise InvalidModel("a model needs at least one template")
        if not (0.0 <= self.confidence <= 1.0 and 0.0 <= self.nms_iou <= 1.0):
            raise InvalidModel("confidence and nms_iou must lie in [0, 1]")
        if self.k < 1 or self.pool < 1 or self.search_margin < 0 or self.num_classes < 1:
            raise InvalidModel("k, pool and num_classes must be >= 1, search_margin >= 0")
        if self.keypoints not in (0, 1):
            raise InvalidModel(f"keypoints must be 0 or 1, got {self.keypoints!r}")
        if self.verifier is not None and not self.keypoints:
            raise InvalidModel("a verifier needs the network's keypoints (keypoints = 1)")


def default_model_dir() -> Path:
    """The bundled model: ``fgam/models/default`` in an installed package, else the repository's."""
    here = Path(__file__).resolve().parent
    for candidate in (here / "models" / "default", here.parents[1] / "models" / "default"):
        if (candidate / CONFIG_NAME).is_file():
            return candidate
    raise InvalidModel(
        "no bundled model found (looked in fgam/models/default and the repository's models/default)"
    )


@dataclass(frozen=True)
class ModelFiles:
    """What a model directory holds, read and checked by :func:`load_model_dir`.

    Attributes
    ----------
    config : ModelConfig
    onnx_path : Path
    templates : list of ndarray
        uint8 2-D templates in the order of ``config.templates``.
    refiner : Refiner or None
        The sub-pixel refiner, when the model has one.
    verifier : Verifier or None
        The accept rule, when the model has one.
    """

    config: ModelConfig
    onnx_path: Path
    templates: list[np.ndarray]
    refiner: Refiner | None = None
    verifier: Verifier | None = None


def load_model_dir(model_dir: str | os.PathLike) -> ModelFiles:
    """Read and check a model directory.

    Raises
    ------
    InvalidModel
        A missing, unreadable or inconsistent file, or an unknown format version.
    """
    root = Path(model_dir)
    if not root.is_dir():
        raise InvalidModel(f"model directory {str(root)!r} does not exist")
    cfg_path = root / CONFIG_NAME
    if not cfg_path.is_file():
        raise InvalidModel(f"{str(root)!r} is not a model directory: {CONFIG_NAME} is missing")
    try:
        data = json.loads(cfg_path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise InvalidModel(f"{cfg_path} is corrupt: {exc}") from exc
    config = ModelConfig.from_dict(data)
    onnx_path = root / config.model
    if not onnx_path.is_file() or onnx_path.stat().st_size == 0:
        raise InvalidModel(f"{onnx_path} is missing or empty")
    templates = []
    for name in config.templates:
        path = root / name
        img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED) if path.is_file() else None
        if img is None or img.ndim != 2 or img.dtype != np.uint8:
            raise InvalidModel(f"template {path} is missing or not an 8-bit grayscale image")
        templates.append(img)
    refiner = None
    if config.refiner is not None:
        path = root / config.refiner
        if not path.is_file():
            raise InvalidModel(f"refiner {path} is missing")
        refiner = load_refiner(path, [t.shape for t in templates])
    verifier = None
    if config.verifier is not None:
        if config.context is None or not (root / config.context).is_file():
            raise InvalidModel(f"the verifier's context templates are missing in {root}")
        contexts = load_context(root / config.context, [t.shape for t in templates])
        verifier = Verifier.from_dict(config.verifier, contexts)
    return ModelFiles(config, onnx_path, templates, refiner, verifier)


def save_model_dir(
    out_dir: str | os.PathLike,
    onnx_model: str | os.PathLike | bytes,
    config: ModelConfig,
    templates: list[np.ndarray],
    refiner: Refiner | None = None,
    verifier: Verifier | None = None,
) -> Path:
    """Write a complete model directory; every file atomically, ``fgam.json`` last.

    Parameters
    ----------
    out_dir : path
        Created if needed; other files in it (checkpoints, logs) are left alone.
    onnx_model : path or bytes
        The exported ONNX model.
    config : ModelConfig
        Its ``templates`` field is overwritten with the names written here.
    templates : list of ndarray
        uint8 2-D templates.
    refiner : Refiner, optional
        The sub-pixel refiner for these templates; ``config.refiner`` is set to match.
    verifier : Verifier, optional
        The accept rule; ``config.verifier`` and ``config.context`` are set to match.
    """
    root = Path(out_dir)
    root.mkdir(parents=True, exist_ok=True)
    if not templates:
        raise InvalidModel("a model needs at least one template")
    names = []
    for i, t in enumerate(templates):
        t = np.asarray(t)
        if t.ndim != 2 or t.dtype != np.uint8:
            raise InvalidModel(f"template {i} must be a 2-D uint8 array, got {t.dtype} {t.shape}")
        name = f"template_{i}.png"

        def _write(p: Path, t: np.ndarray = t) -> None:
            if not cv2.imwrite(str(p), t):
                raise OSError(f"could not write {p}")

        atomic_write_with(root / name, _write)
        names.append(name)
    config.templates = names
    config.model = ONNX_NAME
    config.refiner = None
    if refiner is not None:
        if refiner.shapes != tuple(np.asarray(t).shape for t in templates):
            raise InvalidModel("the refiner does not fit the templates' shapes")
        save_refiner(root / REFINER_NAME, refiner)
        config.refiner = REFINER_NAME
    config.verifier, config.context = None, None
    if verifier is not None:
        save_context(root / CONTEXT_NAME, verifier.contexts)
        config.verifier, config.context = verifier.to_dict(), CONTEXT_NAME
    config.validate()
    if isinstance(onnx_model, bytes):
        atomic_write_with(root / ONNX_NAME, lambda p: p.write_bytes(onnx_model))
    else:
        src = Path(onnx_model)
        if src.resolve() != (root / ONNX_NAME).resolve():
            atomic_write_with(root / ONNX_NAME, lambda p: shutil.copyfile(src, p))
    atomic_write_text(root / CONFIG_NAME, config.to_json())
    return root
