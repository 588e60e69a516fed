"""Checkpoint -> ONNX -> complete model directory.

The ONNX graph has a static input ``image`` of shape ``(1, 1, H, W)`` and one output per
head (``head_<stride>``, in the order of the strides), opset 17, exported by the
TorchScript exporter; the upsample is a nearest ``Resize`` with constant scales. Every
export is checked: :func:`onnx.checker.check_model`, onnxruntime against torch (1e-4) and,
unless disabled, OpenCV's ``cv2.dnn.readNetFromONNX`` against torch (1e-3). A checkpoint of
the training loop beside the run's fitted ``best.pt`` is refused (:func:`load_for_export`).
"""

from __future__ import annotations

import io
import os
import tempfile
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from fgam.errors import InvalidModel
from fgam.glare import GLARE_AGREE, GLARE_RADIUS
from fgam.modeldir import ModelConfig, Safeguards, save_model_dir
from fgam.refine import Refiner
from fgam.train.checkpoint import load_checkpoint
from fgam.train.model import ArchConfig, YoloNet, build_model
from fgam.train.trainer import BEST
from fgam.verify import Verifier

__all__ = [
    "OPSET",
    "ExportCheck",
    "onnx_bytes",
    "check_onnx",
    "model_from_checkpoint",
    "config_from_checkpoint",
    "load_for_export",
    "export_checkpoint",
]

OPSET = 17
ORT_TOLERANCE = 1e-4
CV2_TOLERANCE = 1e-3


@dataclass
class ExportCheck:
    """Largest absolute differences of the exported model's outputs from torch's."""

    ort_max_abs: float
    cv2_max_abs: float | None


def onnx_bytes(model: YoloNet) -> bytes:
    """The model (in eval mode) as an ONNX file with a static ``(1, 1, H, W)`` input."""
    model.eval()
    h, w = model.config.input_size
    dummy = torch.zeros(1, 1, h, w)
    names = [f"head_{s}" for s in model.strides]
    buf = io.BytesIO()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(
            model,
            (dummy,),
            buf,
            input_names=["image"],
            output_names=names,
            opset_version=OPSET,
            dynamo=False,
            do_constant_folding=True,
        )
    return buf.getvalue()


def check_onnx(model: YoloNet, data: bytes, check_cv2: bool = True, seed: int = 0) -> ExportCheck:
    """Validate an exported model and compare it with torch on a random image.

    Raises
    ------
    InvalidModel
        The checker fails, or onnxruntime (1e-4) or OpenCV (1e-3) disagree with torch.
    """
    import cv2
    import onnx
    import onnxruntime as ort

    try:
        onnx.checker.check_model(onnx.load_from_string(data), full_check=True)
    except Exception as exc:  # onnx raises ValidationError and others
        raise InvalidModel(f"exported ONNX model fails onnx.checker: {exc}") from exc
    model.eval()
    h, w = model.config.input_size
    x = np.random.default_rng(seed).random((1, 1, h, w), dtype=np.float32)
    with torch.no_grad():
        ref = [t.numpy() for t in model(torch.from_numpy(x))]
    sess = ort.InferenceSession(data, providers=["CPUExecutionProvider"])
    got = sess.run(None, {"image": x})
    ort_err = max(float(np.abs(a - b).max()) for a, b in zip(ref, got, strict=True))
    if not ort_err <= ORT_TOLERANCE:
        raise InvalidModel(f"onnxruntime output differs from torch by {ort_err:.3g}")
    cv2_err = None
    if check_cv2:
        with tempfile.TemporaryDirectory() as tmp:
            path = Path(tmp) / "model.onnx"
            path.write_bytes(data)
            try:
                net = cv2.dnn.readNetFromONNX(str(path))
                net.setInput(x)
                outs = net.forward([f"head_{s}" for s in model.strides])
            except cv2.error as exc:
                raise InvalidModel(f"OpenCV cannot run the exported model: {exc}") from exc
        cv2_err = max(
            float(np.abs(a - np.asarray(b).reshape(a.shape)).max())
            for a, b in zip(ref, outs, strict=True)
        )
        if not cv2_err <= CV2_TOLERANCE:
            raise InvalidModel(f"OpenCV output differs from torch by {cv2_err:.3g}")
    return ExportCheck(ort_err, cv2_err)


def model_from_checkpoint(state: dict[str, Any]) -> YoloNet:
    """Rebuild the network of a loaded checkpoint, in eval mode."""
    try:
        model = build_model(ArchConfig.from_dict(state["arch"]))
        model.load_state_dict(state["model"])
    except (KeyError, TypeError, ValueError, RuntimeError) as exc:
        raise InvalidModel(f"checkpoint does not match its architecture: {exc}") from exc
    return model.eval()


def config_from_checkpoint(state: dict[str, Any]) -> ModelConfig:
    """The :class:`ModelConfig` a checkpoint describes (templates named by index)."""
    arch = ArchConfig.from_dict(state["arch"])
    meta = state["meta"]
    try:
        return ModelConfig(
            arch=arch.arch,
            input_size=tuple(arch.input_size),
            strides=tuple(arch.strides),
            anchors=[[(float(a), float(b)) for a, b in head] for head in meta["anchors"]],
            templates=[f"template_{i}.png" for i in range(len(meta["templates"]))],
            image_size=tuple(int(v) for v in meta["image_size"]),
            num_classes=arch.num_classes,
            width=arch.width,
            k=int(meta.get("k", 2)),
            fill_confidence=meta.get("fill_confidence"),
            keypoints=arch.keypoints,
            template_size=tuple(int(v) for v in meta.get("template_size", (40, 30))),
            search_margin=int(meta.get("search_margin", 20)),
            preselect=int(meta.get("preselect", 0)),
            glare_check=meta.get("glare_check"),
            glare_radius=int(meta.get("glare_radius", GLARE_RADIUS)),
            glare_agree=float(meta.get("glare_agree", GLARE_AGREE)),
            bit_depth=meta.get("bit_depth"),
            safeguards=Safeguards(**meta.get("safeguards", {})),
            training=dict(meta.get("training", {})),
            scores=dict(meta.get("scores", {})),
        )
    except (KeyError, TypeError, ValueError) as exc:
        raise InvalidModel(f"checkpoint metadata is incomplete: {exc}") from exc


def _fitted(state: dict[str, Any]) -> bool:
    """Whether the end of ``fgam train`` fitted the safeguards and accept rule into `state`
    (it sets ``verifier``, None where no rule came out; the training loop never does)."""
    return "verifier" in state["meta"]


def _same_weights(a: dict[str, Any], b: dict[str, Any]) -> bool:
    """Whether two checkpoints hold the same network weights."""
    ma, mb = a["model"], b["model"]
    return ma.keys() == mb.keys() and all(torch.equal(ma[k], mb[k]) for k in ma)


def load_for_export(path: str | os.PathLike) -> tuple[dict[str, Any], str | None]:
    """Read the checkpoint at `path` for export, refusing one that the run's fit passed by.

    At its end ``fgam train`` fits the safeguards on the detector's boxes, the accept rule
    and its fill confidence for the best network, and writes them into ``best.pt`` alone:
    ``last.pt`` and every other checkpoint of the training loop hold none of them, and
    exported they give a model without the rule (and with other safeguards). Such a
    checkpoint beside a fitted ``best.pt`` is refused, unless it holds that very network
    (the last epoch was the best): then the fitted ``best.pt`` is what is exported.

    Parameters
    ----------
    path : path
        A checkpoint file.

    Returns
    -------
    state : dict
        The checkpoint to export.
    note : str or None
        A line saying that `state` is the fitted ``best.pt`` beside `path`, else None.

    Raises
    ------
    InvalidModel
        The file is not a readable checkpoint, or it is one of the training loop whose
        network is not the one the run fitted its accept rule for.
    """
    path = Path(path)
    state = load_checkpoint(path)
    best_path = path.with_name(BEST)
    if _fitted(state) or not best_path.is_file() or best_path.resolve() == path.resolve():
        return state, None
    best = load_checkpoint(best_path)
    if not _fitted(best):  # an interrupted run: nothing was fitted for any network
        return state, None
    epoch = f"epoch {best.get('best_epoch', '?')}"
    if _same_weights(state, best):
        note = (
            f"{path} holds the network of {best_path} ({epoch}): exported with the accept "
            "rule and safeguards fitted for it there"
        )
        return best, note
    raise InvalidModel(
        f"{path} holds the network of epoch {state.get('epoch', '?')}, not the one the run "
        f"fitted its accept rule and safeguards for: exported, it would lack them; export "
        f"{best_path} ({epoch}) instead"
    )


def export_checkpoint(
    checkpoint: str | os.PathLike | dict[str, Any],
    out_dir: str | os.PathLike,
    check_cv2: bool = True,
) -> Path:
    """Write the complete model directory of a checkpoint.

    Parameters
    ----------
    checkpoint : path or dict
        A checkpoint file (``best.pt``; read by :func:`load_for_export`) or one already
        loaded.
    out_dir : path
        The model directory; other files in it (checkpoints, logs) are left alone.
    check_cv2 : bool
        Also require OpenCV's ONNX importer to run the model.

    Returns
    -------
    Path
        `out_dir`, ready for :func:`fgam.modeldir.load_model_dir`.
    """
    state = checkpoint if isinstance(checkpoint, dict) else load_for_export(checkpoint)[0]
    model = model_from_checkpoint(state)
    config = config_from_checkpoint(state)
    data = onnx_bytes(model)
    check = check_onnx(model, data, check_cv2=check_cv2)
    config.scores = {
        **config.scores,
        "onnx_vs_torch_max_abs": check.ort_max_abs,
        "cv2_vs_torch_max_abs": check.cv2_max_abs,
    }
    templates = [np.ascontiguousarray(t, np.uint8) for t in state["meta"]["templates"]]
    meta = state["meta"]
    arrays = meta.get("refiner")
    refiner = None if arrays is None else Refiner.from_arrays(arrays, [t.shape for t in templates])
    verifier = None
    if meta.get("verifier") is not None:
        contexts = [np.asarray(c, np.float32) for c in meta["contexts"]]
        verifier = Verifier.from_dict(meta["verifier"], contexts)
    return save_model_dir(out_dir, data, config, templates, refiner, verifier)
