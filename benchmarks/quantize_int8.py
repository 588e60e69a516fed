"""Try static INT8 quantisation (QDQ) of a model's detector and report speed and accuracy.

Usage::

    python benchmarks/quantize_int8.py --model models/default \\
        --calibration data/synth/annotations-train.json --test data/synth/annotations-test.json

Calibrates activations on the calibration images (min-max), writes a copy of the model
directory with the quantised ``model.onnx`` to ``--out``, then prints the forward time of
both networks and table I's FGAM row for both. Needs the ``test`` extra (onnx).
"""

from __future__ import annotations

import argparse
import shutil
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


class _Images(CalibrationDataReader):
    def __init__(self, dataset, input_size, name, limit):
        self._items = iter(
            [{name: preprocess(dataset.read(r), input_size)} for r in dataset.images[:limit]]
        )

    def get_next(self):
        return next(self._items, None)


def _forward_ms(path: Path, threads: int, runs: int) -> float:
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = threads
    opts.log_severity_level = 3
    sess = ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
    inp = sess.get_inputs()[0]
    x = np.random.default_rng(0).random(inp.shape, dtype=np.float32)
    for _ in range(10):
        sess.run(None, {inp.name: x})
    t = []
    for _ in range(runs):
        t0 = time.perf_counter()
        sess.run(None, {inp.name: x})
        t.append((time.perf_counter() - t0) * 1000)
    return float(np.median(t))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", type=Path, required=True)
    ap.add_argument("--calibration", type=Path, required=True, help="COCO JSON of training images")
    ap.add_argument("--test", type=Path, required=True, help="COCO JSON of test images")
    ap.add_argument("--out", type=Path, default=Path("runs/int8-model"))
    ap.add_argument("--calibration-images", type=int, default=50)
    ap.add_argument("--threads", type=int, default=physical_cores())
    ap.add_argument("--runs", type=int, default=300)
    args = ap.parse_args()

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
    fp32 = _forward_ms(onnx_path, args.threads, args.runs)
    int8 = _forward_ms(args.out / "model.onnx", args.threads, args.runs)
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


if __name__ == "__main__":
    main()
