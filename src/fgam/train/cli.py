"""Arguments and entry points of ``fgam train`` and ``fgam export`` (torch loads on use).

The ``fgam`` command registers these: ``add_*_arguments(parser)`` fills a sub-parser and
``run_*(args)`` runs the command and returns its exit status. Errors (DatasetError,
InvalidModel, ValueError) propagate for the caller to report.
"""

from __future__ import annotations

import argparse
import shlex
import sys
from pathlib import Path

from fgam._argtypes import size_arg
from fgam.train.options import (
    ARCHS,
    DEFAULT_CROP,
    DEFAULT_INPUT,
    DEFAULT_WIDTH,
    MATCH_MODES,
    RUN_OPTIONS,
    TOLERANCE,
    ExportOptions,
    TrainOptions,
)

__all__ = [
    "add_train_arguments",
    "run_train",
    "schedule_warning",
    "sizes_summary",
    "dataset_warnings",
    "label_count_note",
    "acceptance_warning",
    "add_export_arguments",
    "run_export",
]


def _size_or_auto(example: str):
    """An argparse type: ``HEIGHTxWIDTH``, or ``auto`` (None)."""

    def parse(text: str) -> tuple[int, int] | None:
        if text.strip().lower() == "auto":
            return None
        try:
            return size_arg(text)
        except argparse.ArgumentTypeError:
            raise argparse.ArgumentTypeError(
                f"expected HEIGHTxWIDTH, e.g. {example}, or auto, got {text!r}"
            ) from None

    return parse


def add_train_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the options of ``fgam train`` to `parser`."""
    d = TrainOptions(data=Path(), out=Path())
    parser.add_argument("--data", required=True, type=Path, help="COCO keypoints JSON to train on")
    parser.add_argument("--out", required=True, type=Path, help="model directory to write")
    parser.add_argument("--arch", choices=ARCHS, default=d.arch, help="network (default: fgam)")
    parser.add_argument(
        "--width",
        type=float,
        default=None,
        help="channel width multiplier (default: "
        + ", ".join(f"{a} {w}" for a, w in DEFAULT_WIDTH.items())
        + ")",
    )
    fgam_input, tiny_input = ("x".join(map(str, DEFAULT_INPUT[a])) for a in ("fgam", "yolov3-tiny"))
    parser.add_argument(
        "--input-size",
        type=_size_or_auto("256x320"),
        default=None,
        metavar="HxW|auto",
        help="network input (default auto: for fgam, the images seen at the resolution "
        f"that shows their labelled boxes as {fgam_input} shows the paper's 1024x1280 "
        f"images, with their aspect ratio; for yolov3-tiny {tiny_input}; see "
        "fgam.train.scale)",
    )
    parser.add_argument(
        "--init", type=Path, default=None, help="darknet yolov3-tiny.weights for the front"
    )
    # Default None: with --resume, what is not given comes from the run (options_from_args).
    run = "; with --resume, the run's"
    parser.add_argument(
        "--epochs-frozen",
        type=int,
        help=f"epochs of stage 1, at --lr (default {d.epochs_frozen}{run})",
    )
    parser.add_argument(
        "--epochs",
        type=int,
        help=f"epochs of stage 2, at --lr-finetune (default {d.epochs}{run})",
    )
    parser.add_argument("--batch-size", type=int, help=f"(default {d.batch_size}{run})")
    parser.add_argument("--lr", type=float, help=f"(default {d.lr:g}{run})")
    parser.add_argument("--lr-finetune", type=float, help=f"(default {d.lr_finetune:g}{run})")
    parser.add_argument("--val-fraction", type=float, default=d.val_fraction)
    parser.add_argument("--seed", type=int, help=f"(default {d.seed}{run})")
    parser.add_argument(
        "--resume",
        action="store_true",
        help="continue the run in OUT/last.pt: its architecture, split, anchors and "
        "templates, and the epochs, batch size, learning rates, seed, crop and "
        "augmentation not given here "
        "(--resume --epochs N: N epochs of stage 2 in all)",
    )
    parser.add_argument("--threads", type=int, default=None, help="torch threads (default 2)")
    parser.add_argument(
        "--crop",
        type=size_arg,
        default=None,
        metavar="HxW",
        help=f"train on random crops (default {'x'.join(map(str, DEFAULT_CROP['fgam']))} "
        f"for fgam, the whole input for yolov3-tiny{run})",
    )
    parser.add_argument(
        "--template-size",
        type=_size_or_auto("64x48"),
        default=d.template_size,
        metavar="HxW|auto",
        help="tip template for rods from the left or right; quarter-turned tips get WxH; "
        "the search margin and refiner steps follow its scale (default auto: from the "
        "labelled boxes, the paper's 40x30 for boxes of about 100 px; see fgam.train.scale)",
    )
    parser.add_argument(
        "--preselect",
        type=int,
        default=d.preselect,
        metavar="N",
        help=f"templates per ROI kept by a half-resolution pass for the full match "
        f"(default {d.preselect}; 0: all)",
    )
    parser.add_argument(
        "--match",
        choices=MATCH_MODES,
        default=d.match,
        help="how NCC treats clipped pixels: plain correlates them too, so a washed-out tip "
        "is matched by its outline; masked leaves them out (default plain)",
    )
    parser.add_argument(
        "--glare-check",
        type=float,
        default=d.glare_check,
        metavar="SHARE",
        help="with plain matching, a point whose patch is at least this share clipped is "
        "matched again with the template clipped alike and turned down unless the two "
        "agree; the accept rule weighs that match's score "
        f"(default {d.glare_check}; 0: never)",
    )
    parser.add_argument(
        "--no-augment",
        action="store_true",
        default=None,
        help="train without augmentation (with --resume, as the run did unless given)",
    )
    parser.add_argument(
        "--glare-rate",
        type=float,
        metavar="FRACTION",
        help=f"share of augmented images given glare that clips (default {d.glare_rate}; "
        f"0: none{run})",
    )
    parser.add_argument(
        "--tol",
        type=float,
        metavar="PX",
        help=f"a point within this many px of its label is right, any other wrong, where "
        f"the safeguards and the accept rule are fitted (default {TOLERANCE:g}, the "
        f"paper's 1 mm at its camera: a finer camera needs more px for the same mm; judge "
        f"the model with `fgam evaluate --tol` alike{run})",
    )
    parser.add_argument(
        "--quiet", action="store_true", help="no progress bar (the sizes chosen are still named)"
    )


def options_from_args(args: argparse.Namespace) -> TrainOptions:
    """The :class:`TrainOptions` of parsed ``fgam train`` arguments.

    The schedule and sampling options left out (None) take their defaults, and a resumed
    run takes them from its checkpoint (:attr:`TrainOptions.from_run`).
    """
    d = TrainOptions(data=Path(), out=Path())
    given = {name: getattr(args, name) for name in RUN_OPTIONS}
    given.update(
        seed=args.seed,
        augment=None if args.no_augment is None else not args.no_augment,
        glare_rate=args.glare_rate,
        crop=args.crop,
        tolerance=args.tol,
    )
    chosen = {n: getattr(d, n) if v is None else v for n, v in given.items()}
    return TrainOptions(
        data=args.data,
        out=args.out,
        arch=args.arch,
        width=args.width,
        input_size=args.input_size,
        init=args.init,
        **chosen,
        val_fraction=args.val_fraction,
        resume=args.resume,
        from_run=tuple(n for n, v in given.items() if v is None),
        threads=args.threads,
        template_size=args.template_size,
        preselect=args.preselect,
        match=args.match,
        glare_check=args.glare_check,
        progress=not args.quiet,
    )


def run_train(args: argparse.Namespace) -> int:
    """Run ``fgam train``; prints the model directory written."""
    from fgam.dataset import check_not_review
    from fgam.train.pipeline import train_model

    dataset = _dataset(args.data)  # read once for both
    check_not_review(dataset, args.data)
    for warning in dataset_warnings(dataset):
        print(f"fgam train: warning: {warning}", file=sys.stderr)
    note = label_count_note(dataset)
    if note:
        print(f"fgam train: note: {note}", file=sys.stderr)

    def report(line: str) -> None:  # --quiet too, before the network trains
        print(f"fgam train: {line}", file=sys.stderr, flush=True)

    out = train_model(options_from_args(args), report)
    print(out)
    for warning in (schedule_warning(out, args.data), acceptance_warning(out)):
        if warning:
            print(f"fgam train: warning: {warning}", file=sys.stderr)
    return 0


def sizes_summary(model_dir) -> str:
    """One line on the sizes ``fgam train`` chose for the camera (or was given), as it
    printed them (:func:`fgam.train.pipeline.describe_sizes`).

    Parameters
    ----------
    model_dir : path
        The model directory ``fgam train`` wrote.
    """
    from fgam.modeldir import load_model_dir
    from fgam.train.pipeline import describe_sizes

    files = load_model_dir(model_dir)
    config = files.config
    training = config.training or {}
    return describe_sizes(
        config.image_size,
        (training.get("template_scale") or {}).get("box_scale"),
        config.input_size,
        training.get("input_size"),
        config.template_size,
        [t.shape for t in files.templates],
        config.search_margin,
        config.bit_depth,
    )


#: ``fgam train`` names at most this many images holding fewer labels than most.
SHORT_IMAGES_NAMED = 5


def label_count_note(data) -> str | None:
    """A line on the images that hold some labels but fewer than most, or None.

    The number of points an image of the line shows (``k``) is the most common count
    (:meth:`fgam.dataset.Dataset.usual_label_count`), as ``fgam train`` sets it. An image
    with fewer, but some, may hold a joint left unlabelled, which the accept rule's fit can
    only count as a wrong candidate: one such can cost it most of its recall. Images
    without labels are not named (they are scenes without a joint).

    Parameters
    ----------
    data : path or Dataset
        The COCO file ``fgam train`` is given, or that file read.

    Raises
    ------
    DatasetError
        The file cannot be read or is not a valid dataset.
    """
    dataset = _dataset(data)
    k = dataset.usual_label_count()
    short = [r for r in dataset.images if 0 < len(r.annotations) < k]
    if not short:
        return None
    labelled = sum(1 for r in dataset.images if r.annotations)
    named = _named(short, lambda r: str(len(r.annotations)))
    return (
        f"{len(short)} of the {labelled} labelled images "
        f"{'holds' if len(short) == 1 else 'hold'} fewer labels than most "
        f"({k}): {named}. A joint left unlabelled counts as a wrong candidate, and one can "
        "cost the accept rule most of its right ones: label it, or leave the image as it "
        "is where that joint is out of view"
    )


def _dataset(data):
    """`data` if it is a read dataset, else the COCO file it names, read without its images
    (DatasetError where it cannot be)."""
    from fgam.dataset import Dataset, load_coco

    return data if isinstance(data, Dataset) else load_coco(data, check_files=False)


def _named(records: list, what) -> str:
    """The first :data:`SHORT_IMAGES_NAMED` of `records` as ``name (what)``, and a count of
    the rest."""
    named = ", ".join(f"{r.file_name} ({what(r)})" for r in records[:SHORT_IMAGES_NAMED])
    if len(records) > SHORT_IMAGES_NAMED:
        named += f" and {len(records) - SHORT_IMAGES_NAMED} more"
    return named


def dataset_warnings(data) -> list[str]:
    """Lines on what the training set holds that the model will not see as labelled.

    - Images with more labels than most (``k``, as ``fgam train`` sets it): the localizer
      gives at most k points per image, so on such a part it would find k of its joints
      and leave the others without an alarm.
    - Images of another size than most: every image is resized to the one network input
      and the model records that one size, so the others are seen squeezed or stretched.
    - Labels of several categories: the model has one class of points with one keypoint,
      so they are pooled into it.

    Parameters
    ----------
    data : path or Dataset
        As :func:`label_count_note` takes it.
    """
    from collections import Counter

    dataset = _dataset(data)
    lines = []
    k = dataset.usual_label_count()
    extra = [r for r in dataset.images if len(r.annotations) > k]
    if extra:
        lines.append(
            f"{len(extra)} of {len(dataset.images)} images "
            f"{'holds' if len(extra) == 1 else 'hold'} more labels than most ({k}): "
            f"{_named(extra, lambda r: str(len(r.annotations)))}. The model gives at most "
            f"{k} points per image, so on such a part it finds {k} joints and no alarm for "
            "the rest: label every image of the line alike (or train a model per part)"
        )
    sizes = Counter((r.height, r.width) for r in dataset.images)
    if len(sizes) > 1:
        (h, w), _ = sizes.most_common(1)[0]
        other = [r for r in dataset.images if (r.height, r.width) != (h, w)]
        lines.append(
            f"{len(other)} of {len(dataset.images)} images are not {h}x{w} px like the "
            f"rest: {_named(other, lambda r: f'{r.height}x{r.width}')}. The network sees "
            "every image resized to one input, so these are squeezed or stretched: train "
            "one model per camera setting"
        )
    categories = _categories_warning(dataset)
    if categories:
        lines.append(categories)
    return lines


def _categories_warning(dataset) -> str | None:
    """A line naming the categories the labels use, with their counts, when several are."""
    from collections import Counter

    used = Counter(a.category_id for r in dataset.images for a in r.annotations)
    if len(used) < 2:
        return None
    names = {c["id"]: c.get("name") for c in dataset.categories}
    counts = ", ".join(
        f"{names.get(i) or '?'} (id {i}): {n} label{'s' if n != 1 else ''}"
        for i, n in sorted(used.items())
    )
    return (
        f"the labels use {len(used)} categories, {counts}. fgam trains one class of "
        "points with one keypoint, so they are trained as one class: keep one category "
        "in the COCO file (and train a model per kind of point) where they differ"
    )


#: ``fgam train`` warns when the best validation loss came in this last share of the
#: second stage's epochs.
LATE_BEST_SHARE = 0.2
#: A second stage shorter than this many epochs never gives that warning.
LATE_MIN_EPOCHS = 10


def schedule_warning(model_dir, data) -> str | None:
    """One line for the line engineer when the detector was likely still improving: its
    best validation loss came in the last :data:`LATE_BEST_SHARE` of the second stage.

    The line gives the command that continues the run for as many epochs of the second
    stage again; a resumed run keeps its first stage, learning rates, batch size, seed,
    crop and augmentation (:attr:`fgam.train.options.TrainOptions.from_run`), so it runs
    just those epochs, drawn as the run drew its batches.

    Parameters
    ----------
    model_dir : path
        The model directory ``fgam train`` wrote.
    data : path
        The COCO file it was trained on (for the command that continues the run).
    """
    from fgam.modeldir import load_model_dir

    training = load_model_dir(model_dir).config.training
    try:
        best, stage2 = int(training["best_epoch"]), int(training["epochs"])
        total = int(training["epochs_frozen"]) + stage2
    except (KeyError, TypeError, ValueError):
        return None  # a model directory written by another tool
    if stage2 < LATE_MIN_EPOCHS or best <= total - LATE_BEST_SHARE * stage2:
        return None
    command = shlex.join(
        ["fgam", "train", "--data", str(data), "--out", str(model_dir), "--resume"]
        + ["--epochs", str(2 * stage2)]
    )
    return (
        f"the best validation loss came late in the run (epoch {best} of {total}): the "
        f"detector may still be improving. Continue the run (`{command}`: {stage2} more "
        f"epoch{'s' if stage2 != 1 else ''} of the second stage, at the run's learning "
        "rate and batch size) or train again with more epochs "
        "(--epochs-frozen, --epochs), and compare the models with `fgam evaluate` on "
        "images neither was trained on"
    )


#: Below this cross-validated recall of the accept rule, ``fgam train`` warns.
RECALL_WARNING = 0.9


def acceptance_warning(model_dir) -> str | None:
    """One line for the line engineer when the accept rule will turn most right points down."""
    from fgam.modeldir import load_model_dir

    config = load_model_dir(model_dir).config
    if config.verifier is None:
        why = config.scores.get("acceptance", {}).get("verifier", "no accept rule was fitted")
        return f"the model has no accept rule ({why}); it runs with the older checks"
    cv = config.verifier["cv"]
    # On the images as labelled: their glare copies are harder than the line's images.
    recall = cv.get("as_labelled", cv)["recall"] or 0.0
    if recall >= RECALL_WARNING:
        if cv["negatives"] >= FEW_NEGATIVES:
            return None
        return (
            f"the accept rule saw only {cv['negatives']} wrong candidates on the training "
            "images (few distractors and rival peaks in view), so little tells its threshold "
            "where right ends and wrong begins: judge the model with `fgam evaluate` on "
            "images it was not trained on, with the distractors the line has, and look at "
            "how close their wrong candidates come to being accepted"
        )
    line = (
        f"at zero false accepts on the training images the accept rule keeps only "
        f"{recall:.0%} of the right candidates (cross-validated, against "
        f"{cv['negatives']} wrong ones): expect "
        f"{'an alarm on nearly every image' if recall < NEARLY_NONE else 'many alarms'}. "
        "The threshold follows the "
        "highest of those wrong candidates. Look at them: a joint left unlabelled counts "
        "as a wrong one (label it); parts that look like the joint down to their "
        "surroundings hold the threshold up however many images are labelled (fewer of "
        "them in view lowers it). It also moves from one training to the next: train "
        "again with another --seed and compare the models with `fgam evaluate` on images "
        "neither was trained on"
    )
    acceptance = config.scores.get("acceptance", {})
    limiting = acceptance.get("limiting_negatives") or []
    if limiting:
        places = "; ".join(_negative_place(n, config.k) for n in limiting[:3])
        line += (
            f". The wrong candidates that set the threshold: {places} "
            "(all in fgam.json, scores.acceptance.limiting_negatives)"
        )
        if limiting[0].get("glare_copy"):
            line += (
                ". The highest lies in a copy of its image with a glare laid over it, which "
                "the fit makes to see wrong candidates under glare: where the line's images "
                "never show glare, train with --glare-rate 0 (no glare in training, no "
                "copies) and judge the model with `fgam evaluate`"
            )
        fill = config.roi_confidence
        if all(n["detector_confidence"] < fill for n in limiting[:3]):
            line += (
                f". Their boxes are below the confidence of {fill:g} down to which `fgam "
                "localize` searches; they count because on images it was not trained on the "
                "detector rates such look-alikes higher than on these"
            )
        tol = float(acceptance.get("tolerance_px", 7.0))
        near = [n["label_distance_px"] for n in limiting[:3]]
        if all(d is not None and d <= NEAR_MISS * tol for d in near):
            line += (
                f". They lie on labelled tips, just beyond the tolerance of {tol:g} px: the "
                "matcher places these tips less precisely than that. Where a point that far "
                "off is still right on your line (a camera finer than the paper's needs more "
                "px for its 1 mm), train with --tol at your tolerance and judge with "
                "`fgam evaluate --tol` alike; else label the points where the tips' look "
                "fixes them best"
            )
    return line


#: Below this recall the warning says the model will alarm on nearly every image.
NEARLY_NONE = 0.1

#: Fewer wrong candidates than this on the training images: the warning says the accept
#: rule's threshold rests on little.
FEW_NEGATIVES = 50

#: Wrong candidates at most this many tolerances from a label lie on the labelled tip.
NEAR_MISS = 2.0


def _negative_place(negative: dict, k: int) -> str:
    """``file (x, y), detector confidence c, d px from a label`` for the warning, and
    whether its image holds some labels but fewer than the `k` most images hold."""
    x, y = negative["point"]
    dist = negative["label_distance_px"]
    where = "in an image without labels" if dist is None else f"{dist:.0f} px from a label"
    held = negative.get("image_labels")  # fgam.json files before it lack it
    if held is not None and 0 < held < k:
        where += f", in an image with {held} of the {k} labels most hold: one left unlabelled?"
    image = negative["image"] + (" under a laid-over glare" if negative.get("glare_copy") else "")
    return (
        f"{image} ({x:.0f}, {y:.0f}), detector confidence "
        f"{negative['detector_confidence']:.2f}, {where}"
    )


def add_export_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the options of ``fgam export`` to `parser`."""
    parser.add_argument(
        "--checkpoint",
        required=True,
        type=Path,
        help="a run's best.pt, which holds the accept rule and safeguards fitted for its "
        "network (its last.pt is refused unless it holds that same network)",
    )
    parser.add_argument("--out", required=True, type=Path, help="model directory to write")
    parser.add_argument(
        "--no-cv2-check", action="store_true", help="skip the OpenCV dnn cross-check"
    )


def run_export(args: argparse.Namespace) -> int:
    """Run ``fgam export``; prints the model directory written."""
    from fgam.train.export import export_checkpoint, load_for_export

    opts = ExportOptions(args.checkpoint, args.out, check_cv2=not args.no_cv2_check)
    state, note = load_for_export(opts.checkpoint)
    if note:
        print(f"fgam export: note: {note}", file=sys.stderr)
    out = export_checkpoint(state, opts.out, check_cv2=opts.check_cv2)
    print(out)
    warning = acceptance_warning(out)
    if warning:
        print(f"fgam export: warning: {warning}", file=sys.stderr)
    return 0
