"""The ``fgam`` command: one subcommand per task."""

from __future__ import annotations

import argparse
import json
import os
import sys
from collections.abc import Sequence
from pathlib import Path

from fgam import __version__
from fgam._argtypes import (
    fraction,
    non_negative_int,
    number_in,
    positive_float,
    positive_int,
    size_arg,
)
from fgam.errors import FgamError

__all__ = ["main", "build_parser"]


def _cmd_localize(args: argparse.Namespace) -> int:
    from fgam.draw import check_overlay_path, write_overlay
    from fgam.errors import InvalidImage
    from fgam.imageio import as_gray
    from fgam.localizer import Localizer
    from fgam.types import camera_mismatch

    if args.draw and len(args.images) > 1:
        raise FgamError("--draw takes one image; localize images one at a time to draw each")
    if args.draw:
        check_overlay_path(args.draw)
    loc = Localizer.load(args.model, threads=args.threads)
    status, unreadable = 0, False
    warned: set[tuple[int, ...]] = set()
    for image in args.images:
        try:
            gray = as_gray(image, loc.min_image_shape, loc.config.bit_depth)
        except InvalidImage as exc:  # missing or unreadable: named, the others localized
            print(f"fgam localize: error: {str(exc).strip()}", file=sys.stderr)
            if args.json:
                print(json.dumps({"image": str(image), "error": str(exc).strip()}), flush=True)
            unreadable = True
            continue
        warning = camera_mismatch(gray.shape, loc.config.image_size)
        if warning is not None and gray.shape not in warned:
            warned.add(gray.shape)
            print(f"fgam localize: warning: {image}: {warning}", file=sys.stderr)
        result = loc.localize(gray)
        if not result.ok:
            status = 3
        if args.json:  # one line per image, as it is done
            print(
                json.dumps({"image": str(image), **result.to_dict()}, allow_nan=False), flush=True
            )
        else:
            state = "ok" if result.ok else f"ALARM: {result.alarm}"
            print(f"{image}: {state}")
            for i, p in enumerate(result.points):
                print(
                    f"  point {i}: x={p.x:.2f} y={p.y:.2f} "
                    f"ncc={p.score:.3f} conf={p.confidence:.3f}"
                )
            print(
                "  timings (ms): " + " ".join(f"{k}={v:.2f}" for k, v in result.timings_ms.items())
            )
        if args.draw:
            write_overlay(args.draw, gray, result)
    return 2 if unreadable else status


#: Warm calls that ``fgam demo`` times after the first.
DEMO_WARM_CALLS = 5


def _cmd_demo(args: argparse.Namespace) -> int:
    import numpy as np

    from fgam.draw import check_overlay_path, write_overlay
    from fgam.imageio import as_gray
    from fgam.localizer import Localizer
    from fgam.synth import render_scene, scene_rng
    from fgam.types import camera_mismatch

    check_overlay_path(args.out)
    loc = Localizer.load(args.model)
    if args.image:
        gray, labels = as_gray(args.image, loc.min_image_shape, loc.config.bit_depth), []
        source = str(args.image)
    else:
        scene = render_scene(scene_rng(args.seed, 0))
        gray, labels = scene.image, [lab.point for lab in scene.labels]
        source = f"synthetic scene (seed {args.seed})"
    warning = camera_mismatch(gray.shape, loc.config.image_size)
    if warning is not None:
        print(f"fgam demo: warning: {warning}", file=sys.stderr)
    cold = loc.localize(gray)  # the first call also warms up onnxruntime
    warm = [loc.localize(gray) for _ in range(DEMO_WARM_CALLS)]
    result = warm[-1]
    print(f"image: {source}, {gray.shape[1]}x{gray.shape[0]} px")
    print("result: " + ("ok" if result.ok else f"ALARM: {result.alarm}"))
    for i, p in enumerate(result.points):
        line = f"  point {i}: x={p.x:.2f} y={p.y:.2f} ncc={p.score:.3f} conf={p.confidence:.3f}"
        if labels:
            err = min(float(np.hypot(p.x - lx, p.y - ly)) for lx, ly in labels)
            line += f"  (label {err:.2f} px away)"
        print(line)
    median = {k: float(np.median([r.timings_ms[k] for r in warm])) for k in result.timings_ms}
    print(
        f"timings (ms, median of {DEMO_WARM_CALLS} warm calls): "
        + " ".join(f"{k}={v:.2f}" for k, v in median.items())
    )
    print(f"first (cold) call: total={cold.timings_ms['total']:.2f} ms")
    path = write_overlay(args.out, gray, result, labels)
    print(f"overlay written to {path}")
    return 0 if result.ok else 3


def _cmd_synth(args: argparse.Namespace) -> int:
    from fgam.dataset import split_paths
    from fgam.synth import IMAGE_SIZE, write_synthetic_dataset

    stale = [p for p in split_paths(Path(args.out) / "annotations.json") if p.is_file()]
    path = write_synthetic_dataset(
        args.out,
        n=args.n,
        seed=args.seed,
        size=args.size or IMAGE_SIZE,
        family=args.family,
        look=args.look,
        glare=args.glare,
    )
    print(f"wrote {args.n} images and {path}")
    if stale:
        names = " and ".join(str(p) for p in stale)
        print(f"removed {names}: they were split from the labels this run replaced")
    return 0


def _cmd_split(args: argparse.Namespace) -> int:
    from fgam._atomic import check_writable
    from fgam.dataset import load_coco, save_coco, split_dataset, split_paths

    default_train, default_test = split_paths(args.data)
    out_train = Path(args.out_train) if args.out_train else default_train
    out_test = Path(args.out_test) if args.out_test else default_test
    paths = [Path(args.data).resolve(), out_train.resolve(), out_test.resolve()]
    if len(set(paths)) < 3:
        raise FgamError(
            "the training file, the test file and the dataset must be three different files "
            f"(got {out_train} and {out_test} for {args.data})"
        )
    for out in (out_train, out_test):  # both, before either is written
        check_writable(out)
    data = load_coco(args.data)
    train, test = split_dataset(data, n_test=args.test, seed=args.seed)
    save_coco(train, out_train)
    save_coco(test, out_test)
    print(f"{len(train.images)} training images -> {out_train}")
    print(f"{len(test.images)} test images -> {out_test}")
    return 0


def _cmd_merge(args: argparse.Namespace) -> int:
    from fgam._atomic import check_writable
    from fgam.dataset import check_not_review, load_coco, merge_datasets, save_coco

    out = Path(args.out)
    if out.resolve() in {Path(d).resolve() for d in args.data}:
        raise FgamError(f"--out {out} is one of the files to merge: name a new file")
    check_writable(out)
    datasets = []
    for path in args.data:
        dataset = load_coco(path)
        check_not_review(dataset, path)
        datasets.append(dataset)
    merged = merge_datasets(datasets, out.parent, [str(p) for p in args.data])
    merged.info = {"description": "fgam merge", "sources": [str(p) for p in args.data]}
    save_coco(merged, out)
    parts = ", ".join(f"{len(d.images)} from {p}" for d, p in zip(datasets, args.data, strict=True))
    labels = sum(len(r.annotations) for r in merged.images)
    print(f"{len(merged.images)} images ({parts}) and {labels} labels -> {out}")
    return 0


def _cmd_evaluate(args: argparse.Namespace) -> int:
    from fgam.evaluate import check_report, evaluate_command

    if args.report is not None:
        check_report(args.report)  # before the evaluation, not after it
    return evaluate_command(args)


def _cmd_bench(args: argparse.Namespace) -> int:
    from fgam.bench import bench_command

    return bench_command(args)


def _cmd_train(args: argparse.Namespace) -> int:
    from fgam.train.cli import run_train

    return run_train(args)


def _cmd_export(args: argparse.Namespace) -> int:
    from fgam.train.cli import run_export

    return run_export(args)


#: Most calls per mode ``fgam bench --runs`` and ``--memory-calls`` take.
BENCH_MAX_RUNS = 100_000
BENCH_MAX_MEMORY_CALLS = 1_000_000
#: Longest ``fgam bench --pause-ms`` (a frame period of 1 s).
BENCH_MAX_PAUSE_MS = 1000.0


#: Subcommands whose arguments and code live on the training side (``fgam.train``, torch).
TRAINING_COMMANDS = ("train", "export")


def _command_of(argv: Sequence[str]) -> str | None:
    """The subcommand named in `argv` (its first word that is not an option), if any."""
    return next((a for a in argv if not a.startswith("-")), None)


def build_parser(training: bool = True) -> argparse.ArgumentParser:
    """The argument parser of the ``fgam`` command.

    Parameters
    ----------
    training : bool
        Fill in the options of ``fgam train`` and ``fgam export``, which imports
        ``fgam.train``. Without, both are listed with their help line only, and the parser
        is fit for every other command: the runtime never imports the training side.
    """
    parser = argparse.ArgumentParser(
        prog="fgam",
        description="Locate weld points in camera images with the Fine-Grained Attention Model.",
    )
    parser.add_argument("--version", action="version", version=f"fgam {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)

    p = sub.add_parser("localize", help="localize the points in images")
    p.add_argument("images", nargs="+", metavar="IMAGE", help="BMP, PNG, TIFF or JPEG files")
    p.add_argument("--model", type=Path, help="model directory (default: the bundled model)")
    p.add_argument(
        "--json",
        action="store_true",
        help="print each image's result as one line of JSON (JSON Lines), as it is done; "
        'an image that cannot be read gives {"image": ..., "error": ...}',
    )
    p.add_argument("--draw", type=Path, metavar="OUT.png", help="write an overlay of the result")
    p.add_argument("--threads", type=positive_int, help="onnxruntime threads")
    p.set_defaults(func=_cmd_localize)

    p = sub.add_parser("demo", help="localize a sample image with the bundled model")
    p.add_argument("--model", type=Path, help="model directory (default: the bundled model)")
    p.add_argument("--image", type=Path, help="an image of your own instead of a synthetic one")
    p.add_argument(
        "--seed", type=non_negative_int, default=2024, help="seed of the synthetic sample scene"
    )
    p.add_argument("--out", type=Path, default=Path("fgam-demo.png"), help="overlay PNG to write")
    p.set_defaults(func=_cmd_demo)

    p = sub.add_parser("synth", help="render a synthetic labelled dataset")
    p.add_argument("--out", type=Path, required=True, help="output directory")
    p.add_argument("--n", type=positive_int, default=159, help="number of images")
    p.add_argument("--seed", type=non_negative_int, default=0, help="random seed")
    p.add_argument(
        "--glare",
        type=fraction,
        metavar="FRACTION",
        help="share of scenes with an overexposed glare, 0 to 1 "
        "(default: the look's, 0.05 standard, 0.8 harsh)",
    )
    p.add_argument(
        "--family",
        choices=("shelf", "plate"),
        default="shelf",
        help="scene family: rods against a sleeve (shelf, the bundled model's) or parts "
        "against a plate, tube or bracket (plate)",
    )
    p.add_argument(
        "--look",
        choices=("standard", "harsh"),
        default="standard",
        help="harsh: more distractors, stronger gradients, blur, noise, glare in most scenes",
    )
    p.add_argument(
        "--size",
        type=size_arg,
        metavar="HxW",
        help="image size (default 1024x1280, the paper's camera): another field of view "
        "at the same scale; at least 400x400",
    )
    p.set_defaults(func=_cmd_synth)

    p = sub.add_parser("split", help="split a COCO dataset into train and test files")
    p.add_argument("data", type=Path, help="COCO keypoints JSON")
    p.add_argument("--test", type=positive_int, required=True, help="number of test images")
    p.add_argument("--seed", type=non_negative_int, default=0, help="random seed")
    p.add_argument("--out-train", type=Path, help="default: DATA-train.json")
    p.add_argument("--out-test", type=Path, help="default: DATA-test.json")
    p.set_defaults(func=_cmd_split)

    p = sub.add_parser(
        "merge",
        help="merge COCO datasets into one (e.g. a training set and corrected alarm images)",
    )
    p.add_argument("data", type=Path, nargs="+", help="COCO keypoints JSON files, in order")
    p.add_argument("--out", type=Path, required=True, help="the merged COCO file to write")
    p.set_defaults(func=_cmd_merge)

    train = sub.add_parser("train", help="train a model on a COCO dataset (needs the train extra)")
    train.set_defaults(func=_cmd_train)
    export = sub.add_parser("export", help="export a checkpoint to a model directory")
    export.set_defaults(func=_cmd_export)
    if training:
        from fgam.train.cli import add_export_arguments, add_train_arguments

        add_train_arguments(train)
        add_export_arguments(export)

    p = sub.add_parser(
        "evaluate",
        help="precision and recall as in the paper's table I, the detector's ROIs, and "
        "recall by the clipped share of each tip's patch",
    )
    p.add_argument("--data", type=Path, required=True, help="COCO keypoints JSON of test images")
    p.add_argument("--model", type=Path, help="model directory (default: the bundled model)")
    p.add_argument(
        "--baseline",
        type=Path,
        help="model directory of an original Tiny-YOLOv3 trained with "
        "`fgam train --arch yolov3-tiny` (adds its row)",
    )
    p.add_argument("--tol", type=positive_float, default=7.0, help="tolerance in px (default 7)")
    p.add_argument("--report", type=Path, help="directory for the table and failure overlays")
    p.add_argument("--no-references", action="store_true", help="evaluate FGAM alone")
    p.add_argument("--json", action="store_true", help="print the rows as JSON, by exposure too")
    p.set_defaults(func=_cmd_evaluate)

    p = sub.add_parser("bench", help="latency of localize on in-memory images")
    p.add_argument("--model", type=Path, help="model directory (default: the bundled model)")
    p.add_argument(
        "--runs",
        type=number_in(int, 1, BENCH_MAX_RUNS),
        default=300,
        help=f"calls per mode, 1 to {BENCH_MAX_RUNS} (default 300)",
    )
    p.add_argument("--threads", type=positive_int, help="onnxruntime threads")
    p.add_argument(
        "--pause-ms",
        type=number_in(float, 0.0, BENCH_MAX_PAUSE_MS),
        default=33.0,
        help=f"pause before each call of the paced mode, 0 to {BENCH_MAX_PAUSE_MS:g} ms "
        "(default 33, a 30 fps frame period)",
    )
    p.add_argument(
        "--optimization",
        choices=("disable", "basic", "extended", "all"),
        default="all",
        help="onnxruntime graph optimisation level of both networks (default all)",
    )
    p.add_argument(
        "--baseline",
        type=Path,
        help="ONNX file of the original Tiny-YOLOv3 at 416x416 to time "
        "(default: built with the train extra)",
    )
    p.add_argument(
        "--memory-calls",
        type=number_in(int, 0, BENCH_MAX_MEMORY_CALLS),
        default=0,
        help="also report the resident memory of a fresh process (no torch) that loads the "
        f"model and calls localize this many times, 0 to {BENCH_MAX_MEMORY_CALLS}",
    )
    p.add_argument("--json", action="store_true", help="print the figures as JSON")
    p.add_argument(
        "--path",
        help="force the matcher's kernel path (amx, avx512_vnni, avx512bw, avx2, neon_dot, "
        "scalar; default: the fastest this CPU has)",
    )
    p.set_defaults(func=_cmd_bench)

    from fgam.cell_cli import add_cell_commands

    add_cell_commands(sub)
    return parser


#: Exit status of a command whose output's reader went away before it ended.
BROKEN_PIPE = 141


def main(argv: Sequence[str] | None = None) -> int:
    """Run the ``fgam`` command; returns the exit status.

    0: success; 2: bad input or usage (one line on stderr); 3: an image gave an alarm.
    """
    argv = sys.argv[1:] if argv is None else list(argv)
    parser = build_parser(training=_command_of(argv) in TRAINING_COMMANDS)
    args = parser.parse_args(argv)
    status = None
    try:
        status = int(args.func(args) or 0)
        sys.stdout.flush()  # here, so that a reader gone away is caught below
        return status
    except BrokenPipeError:
        # The reader of the output went away (`fgam stats | head`): no message, and the
        # command's own status where it had ended (3 for an alarm), else that of a process
        # a SIGPIPE ends (128 + 13), as a shell's pipefail expects.
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return BROKEN_PIPE if status is None else status
    except FgamError as exc:
        # One line; a dataset error adds one line per problem found.
        print(f"fgam {args.command}: error: {str(exc).strip()}", file=sys.stderr)
        return 2
    except ModuleNotFoundError as exc:
        if exc.name in {"torch", "onnx", "onnxscript", "matplotlib"}:
            print(
                f"fgam {args.command}: error: needs {exc.name}; install the training extra "
                "with `pip install 'fgam[train]'`",
                file=sys.stderr,
            )
            return 2
        raise
    except (OSError, ValueError) as exc:
        print(f"fgam {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"fgam {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
