"""Latency of ``fgam.localize`` on in-memory 1024x1280 images: the same as ``fgam bench``.

Usage::

    python benchmarks/bench_localize.py [--model DIR] [--runs 1000] [--threads 2]
                                        [--memory-calls 10000] [--json]

Prints median, p90 and p99 of every stage and of the total, back-to-back and frame-paced
(a 33 ms pause before each call), the throughput, and the forward pass of the original
Tiny-YOLOv3 at 416x416 in onnxruntime (the paper's baseline) with the ratio.
"""

import sys

from fgam.cli import main

if __name__ == "__main__":
    sys.exit(main(["bench", *sys.argv[1:]]))
