"""Print parameters and FLOPs of each attention architecture, or of trained models.

Usage::

    python benchmarks/model_flops.py [--candidates] [--input-size HxW ...] [--model DIR ...]

FLOPs are twice the multiply-accumulates of the convolutions for one 1-channel image
(:func:`fgam.train.model.profile_model`). ``--candidates`` adds other widths and inputs
of the FGAM model; ``--input-size`` the FGAM model at its default width on those inputs
(what ``fgam train --input-size auto`` picks for a camera, say); ``--model`` the network of
each model directory, as its ``fgam.json`` describes it (architecture, width, input size,
keypoint head).
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from fgam.cli import size_arg
from fgam.errors import InvalidModel
from fgam.modeldir import load_model_dir
from fgam.train.model import ArchConfig, build_model, profile_model
from fgam.train.options import DEFAULT_INPUT, DEFAULT_WIDTH

CANDIDATES = [
    ("fgam", 0.25, (256, 320)),
    ("fgam", 0.75, (256, 320)),
    ("fgam", 1.0, (256, 320)),
    ("fgam", 0.5, (320, 400)),
    ("fgam", 1.0, (320, 400)),
]


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--candidates", action="store_true", help="also other widths and inputs")
    parser.add_argument(
        "--input-size",
        type=size_arg,
        nargs="+",
        default=[],
        metavar="HxW",
        help="also the FGAM model at its default width on these inputs",
    )
    parser.add_argument(
        "--model", nargs="+", default=[], metavar="DIR", help="also these models' networks"
    )
    args = parser.parse_args(argv)
    # (arch, width, input, model directory): the keypoint head as fgam train builds it,
    # a model's as its config says
    specs = [(a, DEFAULT_WIDTH[a], DEFAULT_INPUT[a], 1, "") for a in ("fgam", "yolov3-tiny")]
    if args.candidates:
        specs += [(a, w, size, 1, "") for a, w, size in CANDIDATES]
    specs += [("fgam", DEFAULT_WIDTH["fgam"], size, 1, "") for size in args.input_size]
    try:
        for path in args.model:
            c = load_model_dir(path).config
            specs.append((c.arch, c.width, tuple(c.input_size), int(c.keypoints), path))
        rows = [(ArchConfig(a, w, size, keypoints=k), path) for a, w, size, k, path in specs]
    except (InvalidModel, ValueError) as exc:
        print(f"model_flops.py: error: {exc}", file=sys.stderr)
        return 2
    print(f"{'arch':<12} {'width':>5} {'input':>9} {'params':>10} {'GFLOPs':>8}  model")
    for config, path in rows:
        (h, w), width = config.input_size, config.width
        params, macs = profile_model(build_model(config), (h, w))
        print(
            f"{config.arch:<12} {width:>5} {h:>4}x{w:<4} {params:>10,} "
            f"{2 * macs / 1e9:>8.3f}  {path}".rstrip()
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
