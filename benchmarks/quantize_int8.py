"""Try static INT8 quantisation (QDQ) of a model's detector and report speed and accuracy.

Usage::

    python benchmarks/quantize_int8.py --model models/default \\
        --calibration data/synth/annotations-train.json --test data/synth/annotations-test.json

Calibrates activations on the calibration images (min-max), writes a copy of the model
directory with the quantised ``model.onnx`` to ``--out`` (replacing an earlier copy there),
then prints the forward time of both networks, timed in alternation so that a shared
machine's load falls on both alike, and table I's FGAM row for both. Needs the ``test``
extra (onnx).
"""

from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import onnxruntime as ort
from onnxruntime.quantization import (
    CalibrationDataReader,
    CalibrationMethod,
    QuantFormat,
    QuantType,
    quantize_static,
)
from onnxruntime.quantization.shape_inference import quant_pre_process

from fgam.attention import physical_cores, preprocess
from fgam.dataset import load_coco
from fgam.evaluate import evaluate, format_table
from fgam.localizer import Localizer
from fgam.modeldir import load_model_dir

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_matcher import cpu_model  # noqa: E402


class _Images(CalibrationDataReader):
    def __init__(self, dataset, input_size, name, limit):
        self._items = iter(
            [{name: preprocess(dataset.read(r), input_size)} for r in dataset.images[:limit]]
        )

    def get_next(self):
        return next(self._items, None)


def _session(path: Path, threads: int) -> ort.InferenceSession:
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = threads
    opts.inter_op_num_threads = 1
    opts.log_severity_level = 3
    return ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])


def _forward_ms(paths: list[Path], threads: int, runs: int) -> list[float]:
    """Median ms of one forward pass of each network, the networks run in turn."""
    sessions = [_session(p, threads) for p in paths]
    feeds = []
    for sess in sessions:
        inp = sess.get_inputs()[0]
        feeds.append({inp.name: np.random.default_rng(0).random(inp.shape, dtype=np.float32)})
    for _ in range(10):
        for sess, feed in zip(sessions, feeds, strict=True):
            sess.run(None, feed)
    times: list[list[float]] = [[] for _ in sessions]
    for _ in range(runs):
        for sess, feed, t in zip(sessions, feeds, times, strict=True):
            t0 = time.perf_counter()
            sess.run(None, feed)
            t.append((time.perf_counter() - t0) * 1000)
    return [float(np.median(t)) for t in times]


def _positive(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {value}")
    return value


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", type=Path, required=True)
    ap.add_argument("--calibration", type=Path, required=True, help="COCO JSON of training images")
    ap.add_argument("--test", type=Path, required=True, help="COCO JSON of test images")
    ap.add_argument("--out", type=Path, default=Path("runs/int8-model"))
    ap.add_argument("--calibration-images", type=_positive, default=50)
    ap.add_argument("--threads", type=_positive, default=physical_cores())
    ap.add_argument("--runs", type=_positive, default=300)
    args = ap.parse_args()
    model, out = args.model.resolve(), args.out.resolve()
    if out == model or out in model.parents or model in out.parents:
        print("error: --out must be a directory apart from --model", file=sys.stderr)
        return 2

    files = load_model_dir(args.model)
    config, onnx_path = files.config, files.onnx_path
    calib = load_coco(args.calibration)
    if args.out.exists():
        shutil.rmtree(args.out)
    shutil.copytree(args.model, args.out, ignore=shutil.ignore_patterns("*.pt"))
    with tempfile.TemporaryDirectory() as tmp:
        pre = Path(tmp) / "pre.onnx"
        quant_pre_process(str(onnx_path), str(pre))
        name = (
            ort.InferenceSession(str(pre), providers=["CPUExecutionProvider"]).get_inputs()[0].name
        )
        quantize_static(
            str(pre),
            str(args.out / "model.onnx"),
            _Images(calib, config.input_size, name, args.calibration_images),
            quant_format=QuantFormat.QDQ,
            activation_type=QuantType.QUInt8,
            weight_type=QuantType.QInt8,
            per_channel=True,
            calibrate_method=CalibrationMethod.MinMax,
        )
    fp32, int8 = _forward_ms([onnx_path, args.out / "model.onnx"], args.threads, args.runs)
    print(
        f"CPU: {cpu_model()}; onnxruntime {ort.__version__}, {args.threads} thread(s), "
        f"{args.calibration_images} calibration images, {args.runs} runs each"
    )
    print(f"forward median: fp32 {fp32:.2f} ms, int8 QDQ {int8:.2f} ms ({fp32 / int8:.2f}x)")
    test = load_coco(args.test)
    for label, model_dir in (("fp32", args.model), ("int8", args.out)):
        rows = evaluate(
            test,
            Localizer.load(model_dir, threads=args.threads),
            references=False,
            show_progress=False,
        )
        print(f"{label}:\n" + format_table(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
