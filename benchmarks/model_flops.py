"""Print parameters and FLOPs of each attention architecture.

Usage::

    python benchmarks/model_flops.py [--candidates]

FLOPs are twice the multiply-accumulates of the convolutions for one 1-channel image
(:func:`fgam.train.model.profile_model`). ``--candidates`` adds other widths and inputs
of the FGAM model.
"""

from __future__ import annotations

import argparse

from fgam.train.model import ArchConfig, build_model, profile_model
from fgam.train.options import DEFAULT_INPUT, DEFAULT_WIDTH

CANDIDATES = [
    ("fgam", 0.25, (256, 320)),
    ("fgam", 0.75, (256, 320)),
    ("fgam", 1.0, (256, 320)),
    ("fgam", 0.5, (320, 400)),
    ("fgam", 1.0, (320, 400)),
]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--candidates", action="store_true", help="also other widths and inputs")
    args = parser.parse_args()
    rows = [(a, DEFAULT_WIDTH[a], DEFAULT_INPUT[a]) for a in ("fgam", "yolov3-tiny")]
    if args.candidates:
        rows += CANDIDATES
    print(f"{'arch':<12} {'width':>5} {'input':>9} {'params':>10} {'GFLOPs':>8}")
    for arch, width, size in rows:
        params, macs = profile_model(build_model(ArchConfig(arch, width, size)), size)
        print(
            f"{arch:<12} {width:>5} {size[0]:>4}x{size[1]:<4} {params:>10,} {2 * macs / 1e9:>8.3f}"
        )


if __name__ == "__main__":
    main()
