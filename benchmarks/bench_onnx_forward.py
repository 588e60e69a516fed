"""Time the onnxruntime forward pass of each attention architecture.

Usage::

    python benchmarks/bench_onnx_forward.py [--threads 2] [--runs 200] [--candidates]

Each network (random weights: the time does not depend on them) is exported as
``fgam train`` exports it and run on a random input; the median and 90th percentile of
``session.run`` are printed, with the ratio to the original Tiny-YOLOv3 at 416 x 416.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import onnxruntime as ort
import torch

from fgam.train.export import onnx_bytes
from fgam.train.model import ArchConfig, build_model, profile_model

ROWS = [
    ("yolov3-tiny", 1.0, (416, 416)),
    ("fgam", 0.5, (256, 320)),
]
CANDIDATES = [
    ("fgam", 0.25, (256, 320)),
    ("fgam", 0.75, (256, 320)),
    ("fgam", 1.0, (256, 320)),
    ("fgam", 0.5, (320, 400)),
]


def time_forward(arch: str, width: float, size: tuple[int, int], threads: int, runs: int):
    """Median and 90th percentile ms of one forward pass, and GFLOPs."""
    torch.manual_seed(0)
    model = build_model(ArchConfig(arch, width, size)).eval()
    _, macs = profile_model(model, size)
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = threads
    opts.inter_op_num_threads = 1
    sess = ort.InferenceSession(onnx_bytes(model), opts, providers=["CPUExecutionProvider"])
    x = np.random.default_rng(0).random((1, 1, *size), dtype=np.float32)
    for _ in range(10):
        sess.run(None, {"image": x})
    times = []
    for _ in range(runs):
        t0 = time.perf_counter()
        sess.run(None, {"image": x})
        times.append((time.perf_counter() - t0) * 1e3)
    return float(np.median(times)), float(np.percentile(times, 90)), 2 * macs / 1e9


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--runs", type=int, default=200)
    parser.add_argument("--candidates", action="store_true")
    args = parser.parse_args()
    rows = ROWS + (CANDIDATES if args.candidates else [])
    base = None
    print(
        f"{'arch':<12} {'width':>5} {'input':>9} {'GFLOPs':>7} {'median ms':>9} {'p90 ms':>7} ratio"
    )
    for arch, width, size in rows:
        med, p90, gflops = time_forward(arch, width, size, args.threads, args.runs)
        base = med if base is None else base
        print(
            f"{arch:<12} {width:>5} {size[0]:>4}x{size[1]:<4} {gflops:>7.3f} {med:>9.2f} "
            f"{p90:>7.2f} {med / base:.2f}"
        )


if __name__ == "__main__":
    main()
