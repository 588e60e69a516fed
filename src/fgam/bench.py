"""Latency benchmark of ``localize`` on in-memory images (``fgam bench``)."""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import onnxruntime as ort

from fgam.attention import physical_cores
from fgam.localizer import Localizer
from fgam.matcher import KERNEL_PATH_ENV, available_paths, kernel_path

__all__ = ["percentiles", "time_localize", "time_forward", "resident_mb", "bench_command"]

STAGES = ("read", "attention", "decode", "match", "verify", "total")


def percentiles(values: Sequence[float]) -> dict[str, float]:
    """Median, p90 and p99 of `values`."""
    a = np.asarray(values, dtype=np.float64)
    return {
        "median": float(np.median(a)),
        "p90": float(np.percentile(a, 90)),
        "p99": float(np.percentile(a, 99)),
    }


def _pace(pause_s: float) -> None:
    if pause_s > 0:
        time.sleep(pause_s)


def time_localize(
    localizer: Localizer, images: Sequence[np.ndarray], runs: int, pause_s: float = 0.0
) -> dict[str, object]:
    """Call ``localize`` `runs` times over `images`, sleeping `pause_s` before each call.

    Returns per-stage percentiles (ms), the throughput of the calls themselves
    (calls per second of time spent inside ``localize``) and the share of ok results.
    """
    per_stage: dict[str, list[float]] = {s: [] for s in STAGES}
    ok = 0
    busy = 0.0
    for i in range(runs):
        _pace(pause_s)
        t0 = time.perf_counter()
        result = localizer.localize(images[i % len(images)])
        busy += time.perf_counter() - t0
        ok += result.ok
        for s in STAGES:
            per_stage[s].append(result.timings_ms[s])
    return {
        "stages_ms": {s: percentiles(v) for s, v in per_stage.items()},
        "throughput_per_s": runs / busy if busy else float("inf"),
        "ok_share": ok / runs,
    }


def time_forward(
    session: ort.InferenceSession, runs: int, pause_s: float = 0.0
) -> dict[str, float]:
    """Percentiles (ms) of a session's forward pass on a random input of its static shape."""
    inp = session.get_inputs()[0]
    x = np.random.default_rng(0).random(inp.shape, dtype=np.float32)
    feed = {inp.name: x}
    session.run(None, feed)
    times = []
    for _ in range(runs):
        _pace(pause_s)
        t0 = time.perf_counter()
        session.run(None, feed)
        times.append((time.perf_counter() - t0) * 1000.0)
    return percentiles(times)


def resident_mb() -> float:
    """Resident set size of this process in MiB (Linux ``/proc``; 0.0 elsewhere)."""
    try:
        with open("/proc/self/statm") as f:
            pages = int(f.read().split()[1])
        return pages * os.sysconf("SC_PAGE_SIZE") / 2**20
    except (OSError, ValueError, IndexError):
        return 0.0


def memory_profile(
    localizer: Localizer, images: Sequence[np.ndarray], calls: int, every: int = 1000
) -> dict[str, object]:
    """Resident memory (MiB) every `every` calls over `calls` calls of ``localize``."""
    localizer.localize(images[0])
    samples = [(0, resident_mb())]
    for i in range(1, calls + 1):
        localizer.localize(images[i % len(images)])
        if i % every == 0 or i == calls:
            samples.append((i, resident_mb()))
    return {
        "samples": samples,
        "growth_mb": samples[-1][1] - samples[0][1],
        "growth_after_first_step_mb": samples[-1][1] - samples[min(1, len(samples) - 1)][1],
    }


def _session(path: Path, threads: int) -> ort.InferenceSession:
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = threads
    opts.inter_op_num_threads = 1
    opts.log_severity_level = 3
    return ort.InferenceSession(str(path), sess_options=opts, providers=["CPUExecutionProvider"])


def _baseline_onnx(path: Path | None, workdir: Path) -> Path:
    """The paper's speed baseline: darknet's Tiny-YOLOv3 at 416x416, as ONNX.

    Without `path`, it is built with the train extra (randomly initialised: the forward
    pass costs the same whatever the weights) and written to `workdir`.
    """
    if path is not None:
        return path
    import torch

    from fgam.train.export import onnx_bytes
    from fgam.train.model import ArchConfig, build_model

    torch.manual_seed(0)
    model = build_model(ArchConfig(arch="yolov3-tiny", width=1.0, input_size=(416, 416)))
    out = workdir / "yolov3-tiny-416.onnx"
    out.write_bytes(onnx_bytes(model))
    return out


def sample_images(n: int = 8, seed: int = 7) -> list[np.ndarray]:
    """`n` synthetic 1024x1280 scenes to time on."""
    from fgam.synth import render_scene, scene_rng

    return [render_scene(scene_rng(seed, i)).image for i in range(n)]


def _print_block(title: str, block: dict[str, object]) -> None:
    print(title)
    for stage, p in block["stages_ms"].items():  # type: ignore[union-attr]
        print(
            f"  {stage:<10} median {p['median']:7.2f}  p90 {p['p90']:7.2f}  p99 {p['p99']:7.2f} ms"
        )
    print(f"  throughput {block['throughput_per_s']:.1f} images/s, ok {block['ok_share']:.3f}")


def bench_command(args: argparse.Namespace) -> int:
    """``fgam bench``: print latency figures of the localizer and the paper's baseline.

    ``--path`` forces the matcher's kernel path for the run (through ``FGAM_KERNEL_PATH``).
    """
    if getattr(args, "path", None):
        if args.path not in available_paths():
            raise ValueError(
                f"kernel path {args.path!r} is not available here; choose from "
                f"{', '.join(available_paths())}"
            )
        os.environ[KERNEL_PATH_ENV] = args.path
    path = kernel_path()
    threads = args.threads or physical_cores()
    localizer = Localizer.load(args.model, threads=threads)
    images = sample_images()
    for img in images[:3]:
        localizer.localize(img)
    pause = args.pause_ms / 1000.0
    out: dict[str, object] = {
        "kernel_path": path,
        "threads": threads,
        "runs": args.runs,
        "onnxruntime": ort.__version__,
        "input_size": list(localizer.config.input_size),
        "warm": time_localize(localizer, images, args.runs),
        "paced": time_localize(localizer, images, args.runs, pause),
    }
    with tempfile.TemporaryDirectory() as tmp:
        try:
            base = _session(_baseline_onnx(args.baseline, Path(tmp)), threads)
        except ModuleNotFoundError as exc:
            base = None
            out["baseline_error"] = f"the baseline needs the train extra ({exc.name} missing)"
        if base is not None:
            out["baseline_warm_ms"] = time_forward(base, args.runs)
            out["baseline_paced_ms"] = time_forward(base, args.runs, pause)
            for mode in ("warm", "paced"):
                total = out[mode]["stages_ms"]["total"]["median"]  # type: ignore[index]
                out[f"ratio_{mode}"] = total / out[f"baseline_{mode}_ms"]["median"]  # type: ignore[index]
    if args.memory_calls:
        out["memory"] = memory_profile(localizer, images, args.memory_calls)
    if args.json:
        print(json.dumps(out, indent=2))
        return 0
    print(
        f"fgam bench: {args.runs} calls per mode, {threads} thread(s), "
        f"onnxruntime {ort.__version__}, "
        f"network input {localizer.config.input_size[0]}x{localizer.config.input_size[1]}, "
        f"matcher kernel path {path}"
    )
    _print_block("back-to-back:", out["warm"])  # type: ignore[arg-type]
    _print_block(f"frame-paced ({args.pause_ms:g} ms pause before each call):", out["paced"])  # type: ignore[arg-type]
    if "baseline_warm_ms" in out:
        bw, bp = out["baseline_warm_ms"], out["baseline_paced_ms"]
        print(
            f"original Tiny-YOLOv3 forward at 416x416: median {bw['median']:.2f} ms back-to-back, "  # type: ignore[index]
            f"{bp['median']:.2f} ms paced"
        )  # type: ignore[index]
        print(
            f"localize total / baseline forward: {out['ratio_warm']:.2f} back-to-back, "
            f"{out['ratio_paced']:.2f} paced"
        )
    else:
        print(out.get("baseline_error", ""))
    if "memory" in out:
        m = out["memory"]
        print(
            f"resident memory over {args.memory_calls} calls: "
            + ", ".join(f"{i}: {mb:.1f} MiB" for i, mb in m["samples"])  # type: ignore[index]
            + f" (growth {m['growth_mb']:+.1f} MiB)"
        )  # type: ignore[index]
    return 0
