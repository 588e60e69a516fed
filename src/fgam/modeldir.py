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

Format 8 added ``bit_depth``; format 7 ``glare_floor``; format 6 the glare features to the rule
(``verifier.features`` may name ``glare_ncc`` and ``clipped``); format 5 ``glare_check``,
``glare_radius`` and ``glare_agree``; format 4 ``fill_confidence``; format 3
``keypoints``, ``verifier`` and ``context``; format 2 ``refiner``; directories of formats
1 to 7 are still read. ``preselect`` (0 when absent: every template is matched in full) is
how many templates per ROI a half-resolution pass keeps for the full match
(:func:`fgam.matcher.locate`).
``fill_confidence`` (null when absent: no fill) is how far below ``confidence`` the
localizer looks for ROIs when fewer than ``k`` reach it; it needs an accept rule and may
not exceed ``confidence``. ``glare_check`` (null when absent: never) is the clipped share
of a point's patch from which :mod:`fgam.glare` checks it (``glare_radius`` and
``glare_agree`` in px; ``glare_floor``, null when absent, the score the template clipped
alike must reach there, which formats 5 and 6 took from ``safeguards.ncc_floor``); it
needs plain matching (``safeguards.mask_clipped`` false). ``bit_depth`` (null when absent:
each 16-bit image at its own) is the bits per pixel 16-bit images are read at, 8 to 16.

:func:`load_model_dir` checks all of it before anything runs (every ``fgam.json`` field's
type and range, each template, the refiner and context files) and raises
:class:`~fgam.errors.InvalidModel` naming the field or file; :func:`save_model_dir` runs
the same checks before it writes. The configuration's types are in :mod:`fgam.types`.
"""

from __future__ import annotations

import json
import math
import os
import shutil
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from fgam._atomic import atomic_write_text, atomic_write_with
from fgam.errors import InvalidModel
from fgam.imageio import write_image
from fgam.matcher import MAX_POOL
from fgam.refine import Refiner, load_refiner, save_refiner
from fgam.types import (
    FORMAT_VERSION,
    MAX_SEARCH_MARGIN,
    ONNX_NAME,
    ModelConfig,
    Safeguards,
    is_finite_number,
)
from fgam.verify import LEGACY_FEATURES, Verifier, load_context, save_context

__all__ = [
    "FORMAT_VERSION",
    "CONFIG_NAME",
    "ModelConfig",
    "ModelFiles",
    "Safeguards",
    "check_config",
    "check_template",
    "default_model_dir",
    "load_model_dir",
    "parse_config",
    "save_model_dir",
]

READABLE_VERSIONS = (1, 2, 3, 4, 5, 6, 7, 8)
CONFIG_NAME = "fgam.json"
REFINER_NAME = "refine.npz"
CONTEXT_NAME = "context.npz"


def _is_int(value: Any) -> bool:
    return isinstance(value, (int, np.integer)) and not isinstance(value, (bool, np.bool_))


def _bad(name: str, expected: str, value: Any) -> InvalidModel:
    return InvalidModel(f"{CONFIG_NAME}: {name} must be {expected}, got {value!r}")


def _integer(value: Any, name: str, lo: int, hi: int | None = None) -> int:
    if not _is_int(value) or value < lo or (hi is not None and value > hi):
        span = f"from {lo} to {hi}" if hi is not None else f">= {lo}"
        raise _bad(name, f"an integer {span}", value)
    return int(value)


def _number(value: Any, name: str, lo: float = -math.inf, hi: float = math.inf) -> Any:
    """`value` itself (an int stays an int) when it is a finite number in [lo, hi]."""
    if not is_finite_number(value) or not lo <= value <= hi:
        if math.isinf(lo) and math.isinf(hi):
            span = ""
        elif math.isinf(hi):
            span = f" >= {lo:g}"
        else:
            span = f" in [{lo:g}, {hi:g}]"
        raise _bad(name, f"a finite number{span}", value)
    return value.item() if isinstance(value, np.generic) else value


def _sequence(value: Any, name: str, length: int | None = None) -> list[Any]:
    if not isinstance(value, (list, tuple)) or (length is not None and len(value) != length):
        what = f"a list of {length} values" if length is not None else "a list"
        raise _bad(name, what, value)
    return list(value)


def _text(value: Any, name: str, optional: bool = False) -> str | None:
    if value is None and optional:
        return None
    if not isinstance(value, str) or not value:
        raise _bad(name, "a non-empty string" + (" or null" if optional else ""), value)
    return value


def _known(data: dict[str, Any], cls: type, where: str) -> None:
    unknown = sorted(set(data) - {f.name for f in fields(cls)})
    if unknown:
        raise InvalidModel(f"{CONFIG_NAME}: unknown field(s) {', '.join(unknown)} in {where}")


def _parse_safeguards(data: Any) -> Safeguards:
    if not isinstance(data, dict):
        raise _bad("safeguards", "a JSON object", data)
    _known(data, Safeguards, "safeguards")
    d = dict(data)
    checks = {
        "ncc_floor": lambda v, n: _number(v, n, -1.0, 1.0),
        "offset_radius": lambda v, n: _number(v, n, 0.0),
        "ambiguity_ratio": lambda v, n: _number(v, n, 0.0),
        "exclusion_px": lambda v, n: _number(v, n, 0.0),
        "saturation_level": lambda v, n: _integer(v, n, 1, 255),
        "saturation_fraction": lambda v, n: _number(v, n, 0.0, 1.0),
        "min_valid_share": lambda v, n: _number(v, n, 0.0, 1.0),
        "min_structure_share": lambda v, n: _number(v, n, 0.0, 1.0),
    }
    for key, check in checks.items():
        if key in d:
            d[key] = check(d[key], f"safeguards.{key}")
    if "offset_mean" in d:
        pair = _sequence(d["offset_mean"], "safeguards.offset_mean", 2)
        d["offset_mean"] = tuple(float(_number(v, "safeguards.offset_mean")) for v in pair)
    if d.get("refine_max_step") is not None:
        step = d["refine_max_step"]
        if not is_finite_number(step) or step <= 0:
            raise _bad("safeguards.refine_max_step", "a positive number or null", step)
        d["refine_max_step"] = float(step)
    if "mask_clipped" in d and not isinstance(d["mask_clipped"], bool):
        raise _bad("safeguards.mask_clipped", "true or false", d["mask_clipped"])
    return Safeguards(**d)


def parse_config(data: Any) -> ModelConfig:
    """Build a :class:`ModelConfig` from parsed ``fgam.json``, checking every field.

    Fields missing from an older format get their defaults; the result has
    ``format_version`` :data:`FORMAT_VERSION`.

    Raises
    ------
    InvalidModel
        An unknown format version or field, a missing required field, a field of the
        wrong type or out of its range (the message names it), or fields that disagree.

    Examples
    --------
    >>> data = {"format_version": 3, "arch": "fgam", "input_size": [64, 80],
    ...         "strides": [8], "anchors": [[[20, 24]]], "templates": ["t.png"]}
    >>> cfg = parse_config(data)
    >>> cfg.input_size, cfg.anchors, cfg.k
    ((64, 80), [[(20.0, 24.0)]], 2)
    >>> parse_config({**data, "k": "2"})
    Traceback (most recent call last):
    ...
    fgam.errors.InvalidModel: fgam.json: k must be an integer >= 1, got '2'
    """
    if not isinstance(data, dict):
        raise InvalidModel(f"{CONFIG_NAME} must hold a JSON object")
    version = data.get("format_version")
    if not _is_int(version) or version not in READABLE_VERSIONS:
        raise InvalidModel(
            f"unknown model format version {version!r} "
            f"(this fgam reads {', '.join(map(str, READABLE_VERSIONS))})"
        )
    _known(data, ModelConfig, CONFIG_NAME)
    missing = [
        k for k in ("arch", "input_size", "strides", "anchors", "templates") if k not in data
    ]
    if missing:
        raise InvalidModel(f"{CONFIG_NAME}: required field(s) {', '.join(missing)} missing")
    d = dict(data)
    d["format_version"] = FORMAT_VERSION
    d["arch"] = _text(d["arch"], "arch")
    for key, lo in (("input_size", 1), ("image_size", 1), ("template_size", 1)):
        if key in d:
            pair = _sequence(d[key], key, 2)
            d[key] = tuple(_integer(v, key, lo) for v in pair)
    d["strides"] = tuple(_integer(v, "strides", 1) for v in _sequence(d["strides"], "strides"))
    heads = []
    for head in _sequence(d["anchors"], "anchors"):
        anchors = []
        for a in _sequence(head, "anchors (one list per stride)"):
            pair = _sequence(a, "anchors (each a [width, height] pair)", 2)
            anchors.append(tuple(float(_number(v, "anchors", 1e-6)) for v in pair))
        if not anchors:
            raise _bad("anchors", "one non-empty list per stride", d["anchors"])
        heads.append(anchors)
    d["anchors"] = heads
    d["templates"] = [_text(t, "templates") for t in _sequence(d["templates"], "templates")]
    ints = {
        "num_classes": (1, None),
        "k": (1, None),
        "keypoints": (0, 1),
        "pool": (1, MAX_POOL),
        "preselect": (0, None),
        "glare_radius": (1, 64),
    }
    for key, (lo, hi) in ints.items():
        if key in d:
            d[key] = _integer(d[key], key, lo, hi)
    for key, (lo, hi) in {
        "width": (1e-6, math.inf),
        "confidence": (0.0, 1.0),
        "nms_iou": (0.0, 1.0),
        "search_margin": (0.0, MAX_SEARCH_MARGIN),
    }.items():
        if key in d:
            d[key] = _number(d[key], key, lo, hi)
    if d.get("fill_confidence") is not None:
        d["fill_confidence"] = _number(d["fill_confidence"], "fill_confidence", 1e-6, 1.0)
    if d.get("glare_check") is not None:
        d["glare_check"] = _number(d["glare_check"], "glare_check", 1e-6, 1.0)
    if "glare_agree" in d:
        d["glare_agree"] = _number(d["glare_agree"], "glare_agree", 0.0, 64.0)
    if d.get("bit_depth") is not None:
        d["bit_depth"] = _integer(d["bit_depth"], "bit_depth", 8, 16)
    d["safeguards"] = _parse_safeguards(d.get("safeguards", {}))
    if version < 7 and d.get("glare_check") is not None:
        d["glare_floor"] = d["safeguards"].ncc_floor  # as formats 5 and 6 checked
    elif d.get("glare_floor") is not None:
        d["glare_floor"] = _number(d["glare_floor"], "glare_floor", -1.0, 1.0)
    for key in ("training", "scores"):
        if key in d and not isinstance(d[key], dict):
            raise _bad(key, "a JSON object", d[key])
    d["model"] = _text(d.get("model", ONNX_NAME), "model")
    for key in ("refiner", "context"):
        d[key] = _text(d.get(key), key, optional=True)
    if d.get("verifier") is not None and not isinstance(d["verifier"], dict):
        raise _bad("verifier", "a JSON object or null", d["verifier"])
    if (
        version < 6
        and d.get("verifier") is not None
        and d["verifier"].get("features") != list(LEGACY_FEATURES)
    ):
        raise InvalidModel(
            f"a format-{version} {CONFIG_NAME}'s verifier weighs {list(LEGACY_FEATURES)}, "
            f"not {d['verifier'].get('features')!r}"
        )
    config = ModelConfig(**d)
    _check_consistency(config)
    return config


def _check_consistency(config: ModelConfig) -> None:
    """The checks across fields, raising :class:`InvalidModel`."""
    if len(config.anchors) != len(config.strides):
        raise InvalidModel("anchors must hold one list per stride")
    for s in config.strides:
        if config.input_size[0] % s or config.input_size[1] % s:
            raise InvalidModel(f"input_size {config.input_size} is not divisible by stride {s}")
    if not config.templates:
        raise InvalidModel("a model needs at least one template")
    if config.verifier is not None and not config.keypoints:
        raise InvalidModel("a verifier needs the network's keypoints (keypoints = 1)")
    if config.glare_check is not None and config.safeguards.mask_clipped:
        raise InvalidModel(
            "glare_check needs plain matching: masked matching leaves clipped pixels out"
        )
    if config.fill_confidence is not None:
        if config.verifier is None:
            raise InvalidModel("fill_confidence needs an accept rule (verifier) to judge its ROIs")
        if config.fill_confidence > config.confidence:
            raise InvalidModel(
                f"fill_confidence {config.fill_confidence:g} is above confidence "
                f"{config.confidence:g}: it can only look below it"
            )


def check_config(config: ModelConfig) -> None:
    """Check `config` as :func:`load_model_dir` would check it, raising :class:`InvalidModel`."""
    parse_config(json.loads(config.to_json()))


def check_template(name: str, template: np.ndarray, pool: int) -> None:
    """A template the matcher can use: uint8 2-D, at least `pool` px a side, not constant.

    Raises
    ------
    InvalidModel
        Naming the template.
    """
    t = np.asarray(template)
    if t.ndim != 2 or t.dtype != np.uint8:
        raise InvalidModel(f"template {name} must be a 2-D uint8 array, got {t.dtype} {t.shape}")
    if min(t.shape) < max(pool, 2):
        raise InvalidModel(
            f"template {name} of shape {t.shape} is smaller than the pooling ({pool} px)"
        )
    if int(t.min()) == int(t.max()):
        raise InvalidModel(f"template {name} is constant: NCC against it is undefined")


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
    """Read and check a model directory: every field and file, before anything runs.

    Raises
    ------
    InvalidModel
        A missing, unreadable or inconsistent file, an unknown format version, or a field
        of the wrong type or range (the message names it).
    """
    root = Path(model_dir)
    try:
        is_dir, exists = root.is_dir(), root.exists()
    except (OSError, ValueError) as exc:  # a name too long, a NUL in it, ...
        why = getattr(exc, "strerror", None) or exc
        raise InvalidModel(f"model directory {str(root)[:200]!r}: {why}") from None
    if not is_dir:
        what = "is not a directory" if exists else "does not exist"
        raise InvalidModel(f"model directory {str(root)!r} {what}")
    cfg_path = root / CONFIG_NAME
    if not cfg_path.is_file():
        raise InvalidModel(f"{str(root)!r} is not a model directory: {CONFIG_NAME} is missing")
    try:
        data = json.loads(cfg_path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise InvalidModel(f"{cfg_path} is corrupt: {exc}") from exc
    except RecursionError as exc:
        raise InvalidModel(f"{cfg_path} is corrupt: nested too deeply") from exc
    config = parse_config(data)
    onnx_path = root / config.model
    if not onnx_path.is_file() or onnx_path.stat().st_size == 0:
        raise InvalidModel(f"{onnx_path} is missing or empty")
    templates = []
    for name in config.templates:
        path = root / name
        img = None
        if path.is_file():  # read by Python: OpenCV's imread crashes on some names
            raw = np.frombuffer(path.read_bytes(), np.uint8)
            img = cv2.imdecode(raw, cv2.IMREAD_UNCHANGED) if raw.size else None
        if img is None or img.ndim != 2 or img.dtype != np.uint8:
            raise InvalidModel(f"template {path} is missing or not an 8-bit grayscale image")
        check_template(str(path), img, config.pool)
        templates.append(img)
    shapes = [t.shape for t in templates]
    refiner = None
    if config.refiner is not None:
        path = root / config.refiner
        if not path.is_file():
            raise InvalidModel(f"refiner {path} is missing")
        refiner = load_refiner(path, shapes)
    verifier = None
    if config.verifier is not None:
        if config.context is None or not (root / config.context).is_file():
            raise InvalidModel(f"the verifier's context templates are missing in {root}")
        contexts = load_context(root / config.context, shapes)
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

    Everything is checked as :func:`load_model_dir` checks it before a file is written.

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
    if not templates:
        raise InvalidModel("a model needs at least one template")
    arrays = [np.asarray(t) for t in templates]
    names = [f"template_{i}.png" for i in range(len(arrays))]
    for name, t in zip(names, arrays, strict=True):
        check_template(name, t, config.pool)
    if refiner is not None and refiner.shapes != tuple(t.shape for t in arrays):
        raise InvalidModel("the refiner does not fit the templates' shapes")
    config.templates = names
    config.model = ONNX_NAME
    config.refiner = None if refiner is None else REFINER_NAME
    config.verifier, config.context = None, None
    if verifier is not None:
        config.verifier, config.context = verifier.to_dict(), CONTEXT_NAME
    check_config(config)
    root = Path(out_dir)
    root.mkdir(parents=True, exist_ok=True)
    for name, t in zip(names, arrays, strict=True):
        write_image(root / name, t)
    if refiner is not None:
        save_refiner(root / REFINER_NAME, refiner)
    if verifier is not None:
        save_context(root / CONTEXT_NAME, verifier.contexts)
    if isinstance(onnx_model, bytes):
        atomic_write_with(root / ONNX_NAME, lambda p: p.write_bytes(onnx_model))
    else:
        src = Path(onnx_model)
        if src.resolve() != (root / ONNX_NAME).resolve():
            atomic_write_with(root / ONNX_NAME, lambda p: shutil.copyfile(src, p))
    atomic_write_text(root / CONFIG_NAME, config.to_json())
    return root
