"""``fgam train``: dataset -> templates -> refiner -> safeguards -> anchors -> network ->
accept rule -> model dir.

:func:`train_model` runs the whole of Algorithm 1 of the paper and ends by exporting, so
its output directory is a complete model directory (``fgam.json``, ``model.onnx``,
``template_<i>.png``, the verifier's ``context.npz`` and, when it helps on the training
folds, the sub-pixel refiner ``refine.npz``) with the run's ``best.pt``, ``last.pt``,
``loss.csv`` and ``loss.png`` beside it.
"""

from __future__ import annotations

import hashlib
import time
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import asdict, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch

from fgam._atomic import check_writable
from fgam.dataset import Dataset, check_not_review, load_coco, split_dataset
from fgam.errors import DatasetError, InvalidArgument
from fgam.glare import GLARE_AGREE, GLARE_RADIUS
from fgam.modeldir import ModelConfig
from fgam.train.anchors import kmeans_anchors, split_anchors
from fgam.train.checkpoint import load_checkpoint, save_checkpoint
from fgam.train.darknet import load_pretrained, read_darknet_weights
from fgam.train.data import samples_from_dataset
from fgam.train.export import export_checkpoint
from fgam.train.loss import YoloLoss
from fgam.train.metrics import detection_scores
from fgam.train.model import ArchConfig, build_model
from fgam.train.options import PLAIN_CLIPPED_LIMIT, TOLERANCE, TrainOptions
from fgam.train.trainer import BEST, LAST, train_network

__all__ = ["describe_sizes", "train_model"]


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _prepare_meta(dataset, options: TrainOptions, arch: ArchConfig) -> dict[str, Any]:
    """Templates, sub-pixel refiner, safeguards, split and anchors of a fresh run."""
    from fgam.safeguards import calibrate
    from fgam.train.scale import BASE_TEMPLATE, choose_scale
    from fgam.types import Safeguards
    from fgam.verify import build_context_templates

    n = len(dataset.images)
    if n < 2:
        raise DatasetError([f"training needs at least 2 images (one for validation), got {n}"])
    n_points = sum(len(r.annotations) for r in dataset.images)
    if n_points == 0:
        raise DatasetError(["the training set holds no labelled point"])
    images = [dataset.read(r) for r in dataset.images]
    shown = dataset.visible()  # the tips' look is learned from those that can be seen
    points = [shown.points(r) for r in shown.images]
    choice = choose_scale(
        images,
        points,
        [a.bbox for r in shown.images for a in r.annotations],
        template_size=options.template_size,
        pool=ModelConfig.pool,
        seed=options.seed,
        mask_level=Safeguards(mask_clipped=options.match == "masked").mask_level,
        tolerance=options.tolerance,
    )
    size = choice.chosen.template_size
    orientations = choice.orientations
    templates = [np.ascontiguousarray(o.template, np.uint8) for o in orientations]
    contexts = build_context_templates(
        images, points, [o.members for o in orientations], [t.shape for t in templates]
    )
    image_size = Counter(im.shape for im in images).most_common(1)[0][0]
    k = dataset.usual_label_count()
    n_val = min(n - 1, max(1, int(round(n * options.val_fraction))))
    train_set, val_set = split_dataset(dataset, n_val, options.seed)
    # anchors from the training boxes in network-input pixels
    h, w = arch.input_size
    wh = []
    for rec in train_set.images:
        for a in rec.annotations:
            wh.append((a.bbox[2] * w / rec.width, a.bbox[3] * h / rec.height))
    if not wh:
        raise DatasetError(["the training split holds no box"])
    anchors = kmeans_anchors(np.array(wh), len(arch.strides) * arch.num_anchors, options.seed)
    heads = split_anchors(anchors, arch.strides, arch.num_anchors)
    # The check under glare scales with the template, as the search margin does.
    grow = size[0] / BASE_TEMPLATE[0]
    glare_radius, glare_agree = max(1, round(GLARE_RADIUS * grow)), GLARE_AGREE * grow
    config = ModelConfig(
        arch=arch.arch,
        input_size=arch.input_size,
        strides=arch.strides,
        anchors=heads,
        templates=[f"template_{i}.png" for i in range(len(templates))],
        image_size=tuple(int(v) for v in image_size),
        width=arch.width,
        k=k,
        template_size=size,
        search_margin=choice.chosen.search_margin,
        preselect=options.preselect,
        glare_check=options.resolved_glare_check(),
        glare_radius=glare_radius,
        glare_agree=glare_agree,
    )
    config.safeguards.mask_clipped = options.match == "masked"
    if not config.safeguards.mask_clipped:
        config.safeguards.saturation_fraction = PLAIN_CLIPPED_LIMIT
    refine = choice.refine
    config.safeguards.refine_max_step = refine.max_step
    safeguards = calibrate(shown, templates, config, tolerance=options.tolerance)
    data = Path(options.data)
    return {
        "anchors": heads,
        "k": int(k),
        "image_size": tuple(int(v) for v in image_size),
        "templates": templates,
        "contexts": contexts,
        "template_size": size,
        "search_margin": int(choice.chosen.search_margin),
        "preselect": int(options.preselect),
        "glare_check": config.glare_check,
        "glare_radius": glare_radius,
        "glare_agree": glare_agree,
        "bit_depth": dataset.bit_depth,
        "refiner": refine.refiner.to_arrays() if refine.refiner is not None else None,
        "refine_fit": refine.summary(),
        "safeguards": asdict(safeguards),
        "val_ids": [r.id for r in val_set.images],
        "training": {
            "data_file": data.name,
            "data_sha256": _sha256(data),
            "n_images": n,
            "n_train": len(train_set.images),
            "n_val": len(val_set.images),
            "n_points": n_points,
            "image_size": list(image_size),
            "init": Path(options.init).name if options.init else None,
            **options.schedule(),
            **options.sampling(arch.input_size),
            "input_size": "given" if options.input_size is not None else "auto",
            "template_size": list(size),
            "template_scale": choice.summary(),
            "preselect": int(options.preselect),
            "match": options.match,
            "glare_check": config.glare_check,
            "tolerance": float(options.tolerance),
        },
        "scores": {},
    }


def _fit_on_detections(
    model,
    dataset,
    meta: dict[str, Any],
    arch: ArchConfig,
    threads: int,
    seed: int,
    glare_copies: int,
) -> None:
    """Refit the safeguards in the detector's boxes and fit the accept rule, into `meta`.

    People draw boxes loosely, the detector less so: fitting the point-in-box prior and
    the NCC statistics on the detector's own boxes makes them match what the runtime
    sees (kept on the labelled boxes when the detector holds fewer than half of the
    labelled points). With the network's keypoints, the agreement radius and the
    verifier are fitted too (:mod:`fgam.train.acceptance`), on the images as labelled and
    `glare_copies` copies of each with a glare laid over it.
    """
    import tempfile

    from fgam.attention import AttentionModel
    from fgam.refine import Refiner
    from fgam.safeguards import assign_boxes, calibrate
    from fgam.train.acceptance import FILL_CONFIDENCE, fit_acceptance
    from fgam.train.export import config_from_checkpoint, onnx_bytes

    config = config_from_checkpoint({"arch": arch.to_dict(), "meta": meta})
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "model.onnx"
        path.write_bytes(onnx_bytes(model))
        detector = AttentionModel(path, config, threads=threads)
        boxes = {
            rec.id: [r.box for r in detector.detect(dataset.read(rec))] for rec in dataset.images
        }
        held = sum(
            b is not None
            for rec in dataset.images
            for b in assign_boxes(dataset.points(rec), boxes[rec.id])
        )
        n_points = sum(len(r.annotations) for r in dataset.images)
        meta["scores"]["safeguards_fit"] = "labelled boxes (the detector found too few)"
        tolerance = float(meta["training"].get("tolerance", TOLERANCE))
        if held >= 0.5 * n_points:
            try:
                safeguards = calibrate(
                    dataset.visible(), meta["templates"], config, boxes=boxes, tolerance=tolerance
                )
            except ValueError:
                pass
            else:
                meta["safeguards"] = asdict(safeguards)
                meta["scores"]["safeguards_fit"] = f"detector boxes ({held} of {n_points} points)"
                config.safeguards = safeguards
        meta["verifier"] = None
        meta["fill_confidence"] = None
        if not arch.keypoints:
            return
        templates = [np.ascontiguousarray(t, np.uint8) for t in meta["templates"]]
        arrays = meta.get("refiner")
        refiner = (
            None if arrays is None else Refiner.from_arrays(arrays, [t.shape for t in templates])
        )
        fit = fit_acceptance(
            detector,
            dataset,
            config,
            templates,
            refiner,
            meta["contexts"],
            tolerance=tolerance,
            seed=seed,
            glare_copies=glare_copies,
        )
    meta["scores"]["acceptance"] = fit.summary
    if fit.verifier is not None:
        meta["verifier"] = fit.verifier.to_dict()
        meta["fill_confidence"] = FILL_CONFIDENCE


def describe_sizes(
    image_size: Sequence[int] | None,
    box_scale: float | None,
    input_size: Sequence[int],
    input_how: str | None,
    template_size: Sequence[int],
    template_shapes: Sequence[Sequence[int]],
    search_margin: int,
    bit_depth: int | None,
) -> str:
    """One line on the sizes chosen for the camera (or given): what ``fgam train`` prints."""
    (ih, iw), (th, tw) = input_size, template_size
    shapes = ", ".join(sorted({f"{s[0]}x{s[1]}" for s in template_shapes}))
    boxes = f", boxes' scale {box_scale:.2f}" if isinstance(box_scale, (int, float)) else ""
    how = f" ({input_how})" if input_how else ""
    image = "x".join(str(v) for v in image_size) if image_size else "?"
    depth = f", 16-bit images read as {bit_depth}-bit" if bit_depth else ""
    return (
        f"{image} images{boxes}: network input {ih}x{iw}{how}, template {th}x{tw} "
        f"(HxW for tips from the left or right; {len(template_shapes)} template files of "
        f"{shapes}), search margin {search_margin} px{depth}"
    )


def _meta_sizes(meta: dict[str, Any], input_size: Sequence[int]) -> str:
    training = meta.get("training", {})
    return describe_sizes(
        meta.get("image_size"),
        (training.get("template_scale") or {}).get("box_scale"),
        input_size,
        training.get("input_size"),
        meta["template_size"],
        [np.shape(t) for t in meta["templates"]],
        int(meta["search_margin"]),
        meta.get("bit_depth"),
    )


def train_model(options: TrainOptions, report: Callable[[str], None] | None = None) -> Path:
    """Train the attention network on ``options.data`` and write ``options.out``.

    `report`, when given, is called with :func:`describe_sizes`'s line as soon as the sizes
    are chosen (or read from the run resumed), before the network trains.

    Returns
    -------
    Path
        The complete model directory (``options.out``).

    Raises
    ------
    DatasetError
        The dataset is invalid or too small.
    InvalidModel
        ``--init`` is not a yolov3-tiny weights file, or a resumed checkpoint is unreadable.
    InvalidOutput
        ``options.out`` is a file, or cannot be written (checked first).
    ValueError
        Inconsistent options.
    """
    options.validate()
    out = check_writable(options.out, directory=True)  # before minutes of training
    threads = torch.get_num_threads()
    torch.set_num_threads(options.threads or 2)
    try:
        return _train(options, out, report)
    finally:
        torch.set_num_threads(threads)


def _auto_input(dataset: Dataset) -> tuple[int, int] | None:
    """The network input the images and boxes ask for (None: no box to tell)."""
    from fgam.train.scale import box_scale, network_input

    boxes = [a.bbox for r in dataset.images for a in r.annotations]
    if not boxes:
        return None
    size = Counter((r.height, r.width) for r in dataset.images).most_common(1)[0][0]
    return network_input(size, box_scale(boxes))


def _resume_schedule(
    options: TrainOptions, meta: dict[str, Any], input_size: tuple[int, int]
) -> TrainOptions:
    """`options` for continuing the run of `meta` (network input `input_size`), its
    schedule and sampling taken where not given.

    The options named in ``options.from_run`` come from the run's summary
    (``meta["training"]``), which then records the schedule and sampling the run goes on
    with, so that the checkpoints written from here on (``last.pt``) resume it as planned.

    Raises
    ------
    ValueError
        The schedule arrived at is inconsistent.
    """
    run_tolerance = float(meta["training"].get("tolerance", TOLERANCE))
    if "tolerance" not in options.from_run and options.tolerance != run_tolerance:
        raise InvalidArgument(
            f"the run was fitted with a tolerance of {run_tolerance:g} px, which a resumed run "
            f"keeps; train afresh (without --resume) for {options.tolerance:g} px"
        )
    options = options.resumed(meta["training"], input_size)
    options.validate()
    sampling = options.sampling(input_size)
    meta["training"] = {**meta["training"], **options.schedule(), **sampling}
    return options


def _train(options: TrainOptions, out: Path, report: Callable[[str], None] | None) -> Path:
    t_start = time.perf_counter()
    dataset = load_coco(options.data)
    check_not_review(dataset, options.data)
    resume_state = None
    if options.resume and (out / LAST).is_file():
        resume_state = load_checkpoint(out / LAST)
        arch = ArchConfig.from_dict(resume_state["arch"])
        meta = resume_state["meta"]
        options = _resume_schedule(options, meta, arch.input_size)
        # read as the run began (runs from before bit_depth: each 16-bit image at its own)
        dataset = replace(dataset, bit_depth=meta.get("bit_depth"))
    else:
        auto = _auto_input(dataset)
        options.validate(auto)
        arch = ArchConfig(
            arch=options.arch,
            width=options.resolved_width(),
            input_size=options.resolved_input(auto),
        )
        meta = _prepare_meta(dataset, options, arch)
    if report is not None:
        report(_meta_sizes(meta, arch.input_size))
    val_ids = set(meta["val_ids"])
    missing = val_ids - {r.id for r in dataset.images}
    if missing:
        raise DatasetError([f"validation images {sorted(missing)} of the run are not in the data"])
    train_recs = [r for r in dataset.images if r.id not in val_ids]
    val_recs = [r for r in dataset.images if r.id in val_ids]
    train = samples_from_dataset(dataset, arch.input_size, train_recs)
    val = samples_from_dataset(dataset, arch.input_size, val_recs)

    torch.manual_seed(options.seed)
    model = build_model(arch)
    if resume_state is not None:  # the weights come from the checkpoint; the front is
        pretrained = meta["training"].get("init") is not None  # frozen as the run began
    else:
        pretrained = options.init is not None
        if pretrained:
            load_pretrained(model, read_darknet_weights(options.init))
    loss_fn = YoloLoss(
        meta["anchors"],
        arch.strides,
        arch.num_classes,
        lambda_coord=options.lambda_coord,
        lambda_noobj=options.lambda_noobj,
        gradient=options.gradient,
        assign_iou=options.assign_iou,
        keypoints=arch.keypoints,
    )
    result = train_network(model, train, val, loss_fn, options, meta, pretrained, resume_state)

    best = load_checkpoint(result.best_path)
    model.load_state_dict(best["model"])
    last = result.history[-1]
    meta = dict(best["meta"])
    meta["training"] = {
        **meta["training"],
        **options.schedule(),
        "best_epoch": result.best_epoch,
        "train_seconds": round(result.elapsed, 1),
        "final_train_loss": last["train_loss"],
        "final_val_loss": last["val_loss"],
        "best_val_loss": result.best_val,
    }
    k = int(meta.get("k", 2))
    meta["scores"] = {
        "refine": meta.get("refine_fit"),
        "val_detection": detection_scores(model, val, meta["anchors"], k=k),
        "train_detection": detection_scores(model, train, meta["anchors"], k=k),
    }
    # The rule sees glare as the detector did: not at all with glare augmentation off.
    from fgam.train.acceptance import glare_copies as copies_under_glare

    glare_copies = copies_under_glare(options.glare_rate if options.augment else 0.0)
    t_fit = time.perf_counter()
    _fit_on_detections(model, dataset, meta, arch, options.threads or 2, options.seed, glare_copies)
    # The whole run but the export: data, network, scores, templates and the accept rule.
    meta["training"]["fit_seconds"] = round(time.perf_counter() - t_fit, 1)
    meta["training"]["wall_seconds"] = round(time.perf_counter() - t_start, 1)
    best["meta"] = meta
    save_checkpoint(out / BEST, {k: v for k, v in best.items() if k != "format"})
    return export_checkpoint(best, out)
