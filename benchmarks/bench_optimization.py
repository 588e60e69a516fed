"""Latency of ``localize`` at each onnxruntime graph optimisation level, timed in alternation.

Usage::

    python benchmarks/bench_optimization.py [--model DIR] [--runs 300] [--threads 2]

One localizer per level (``fgam bench --optimization`` times one level per run); each round
calls every localizer once on the same image, so that a shared machine's load falls on
every level alike and their ratios hold even where the absolute times do not. Prints the
median and p90 of the attention stage and of the total per level, and each total over that
of level ``all``.
"""

from __future__ import annotations

import argparse
import sys

from fgam.attention import physical_cores
from fgam.bench import OPTIMIZATION_LEVELS, percentiles, sample_images
from fgam.localizer import Localizer


def _positive(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {value}")
    return value


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", help="model directory (default: the bundled model)")
    parser.add_argument("--runs", type=_positive, default=300, help="calls per level")
    parser.add_argument("--threads", type=_positive, default=physical_cores())
    args = parser.parse_args(argv)
    localizers = {
        level: Localizer.load(args.model, threads=args.threads, optimization=level)
        for level in OPTIMIZATION_LEVELS
    }
    images = sample_images()
    for loc in localizers.values():
        for img in images[:3]:
            loc.localize(img)
    times: dict[str, dict[str, list[float]]] = {
        level: {"attention": [], "total": []} for level in localizers
    }
    for i in range(args.runs):
        for level, loc in localizers.items():
            t = loc.localize(images[i % len(images)]).timings_ms
            times[level]["attention"].append(t["attention"])
            times[level]["total"].append(t["total"])
    print(f"{args.runs} calls per level, in alternation, {args.threads} thread(s); ms back-to-back")
    print(f"{'level':<9} {'attention':>9} {'p90':>6} {'total':>7} {'p90':>6}  total / all")
    base = percentiles(times["all"]["total"])["median"]
    for level, t in times.items():
        a, tot = percentiles(t["attention"]), percentiles(t["total"])
        print(
            f"{level:<9} {a['median']:>9.2f} {a['p90']:>6.2f} {tot['median']:>7.2f} "
            f"{tot['p90']:>6.2f}  {tot['median'] / base:.2f}"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
