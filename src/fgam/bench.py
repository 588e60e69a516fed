"""Latency benchmark of ``localize`` on in-memory images (``fgam bench``)."""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import onnxruntime as ort

from fgam.attention import _OPT_LEVELS as _ORT_LEVELS  # the localizer's levels
from fgam.attention import physical_cores
from fgam.errors import FgamError, InvalidArgument, InvalidModel
from fgam.localizer import Localizer
from fgam.matcher import KERNEL_PATH_ENV, available_paths, kernel_path

__all__ = [
    "OPTIMIZATION_LEVELS",
    "percentiles",
    "time_localize",
    "time_forward",
    "time_in_turn",
    "resident_mb",
    "memory_profile",
    "load_baseline",
    "bench_command",
]

#: onnxruntime graph optimisation levels ``fgam bench --optimization`` takes, weakest first.
OPTIMIZATION_LEVELS = tuple(_ORT_LEVELS)

# Run by a child interpreter, so that torch never enters the process that is measured.
# Exit status 3 with the missing module's name on stdout: the train extra is not installed.
_BUILD_BASELINE = """\
import sys
try:
    import torch
    from fgam.train.export import onnx_bytes
    from fgam.train.model import ArchConfig, build_model
except ModuleNotFoundError as exc:
    print(exc.name)
    sys.exit(3)
torch.manual_seed(0)
model = build_model(ArchConfig(arch="yolov3-tiny", width=1.0, input_size=(416, 416)))
with open(sys.argv[1], "wb") as f:
    f.write(onnx_bytes(model))
"""


def percentiles(values: Sequence[float]) -> dict[str, float]:
    """Median, p90 and p99 of `values`."""
    a = np.asarray(values, dtype=np.float64)
    return {
        "median": float(np.median(a)),
        "p90": float(np.percentile(a, 90)),
        "p99": float(np.percentile(a, 99)),
    }


def _check_count(name: str, value: int, low: int) -> None:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < low:
        raise InvalidArgument(f"{name} must be an integer >= {low}, got {value!r}")


def _pace(pause_s: float) -> None:
    if pause_s > 0:
        time.sleep(pause_s)


def _check_pause(pause_s: float) -> None:
    if not (isinstance(pause_s, (int, float)) and math.isfinite(pause_s) and pause_s >= 0):
        raise InvalidArgument(f"pause_s must be a finite number >= 0, got {pause_s!r}")


def time_localize(
    localizer: Localizer, images: Sequence[np.ndarray], runs: int, pause_s: float = 0.0
) -> dict[str, object]:
    """Call ``localize`` `runs` times over `images`, sleeping `pause_s` before each call.

    Returns
    -------
    dict
        ``stages_ms``: percentiles (ms) of each stage of ``Result.timings_ms``;
        ``calls_per_busy_s``: calls per second of time spent inside ``localize``, that is
        1 / mean latency (the rate delivered back-to-back, but not when paced, where the
        caller sleeps between calls); ``ok_share``: the share of ok results.

    Raises
    ------
    ValueError
        `runs` below 1, `pause_s` negative or not finite, or no images.
    """
    _check_count("runs", runs, 1)
    _check_pause(pause_s)
    if len(images) == 0:
        raise InvalidArgument("time_localize needs at least one image")
    per_stage: dict[str, list[float]] = {}
    ok = 0
    busy = 0.0
    for i in range(runs):
        _pace(pause_s)
        t0 = time.perf_counter()
        result = localizer.localize(images[i % len(images)])
        busy += time.perf_counter() - t0
        ok += result.ok
        for stage, ms in result.timings_ms.items():
            per_stage.setdefault(stage, []).append(ms)
    return {
        "stages_ms": {s: percentiles(v) for s, v in per_stage.items()},
        "calls_per_busy_s": runs / busy if busy else float("inf"),
        "ok_share": ok / runs,
    }


def time_forward(
    session: ort.InferenceSession, runs: int, pause_s: float = 0.0
) -> dict[str, float]:
    """Percentiles (ms) of a session's forward pass on a random input of its static shape."""
    _check_count("runs", runs, 1)
    _check_pause(pause_s)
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


def time_in_turn(
    localizer: Localizer, images: Sequence[np.ndarray], session: ort.InferenceSession, runs: int
) -> dict[str, object]:
    """`runs` pairs of one ``localize`` call and then one forward pass of `session`.

    On a shared machine the load changes from second to second; the two halves of a pair
    see about the same, so the ratio of each pair is steadier than the ratio of two medians
    taken one after the other.

    Returns
    -------
    dict
        ``localize_ms`` and ``forward_ms``: percentiles (ms) of the localize totals and of the
        forward passes; ``ratio``: percentiles of each pair's localize total / forward.

    Raises
    ------
    ValueError
        `runs` below 1 or no images.
    """
    _check_count("runs", runs, 1)
    if len(images) == 0:
        raise InvalidArgument("time_in_turn needs at least one image")
    inp = session.get_inputs()[0]
    feed = {inp.name: np.random.default_rng(0).random(inp.shape, dtype=np.float32)}
    session.run(None, feed)
    totals, forwards = [], []
    for i in range(runs):
        totals.append(localizer.localize(images[i % len(images)]).timings_ms["total"])
        t0 = time.perf_counter()
        session.run(None, feed)
        forwards.append((time.perf_counter() - t0) * 1000.0)
    return {
        "localize_ms": percentiles(totals),
        "forward_ms": percentiles(forwards),
        "ratio": percentiles(np.divide(totals, forwards)),
    }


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
    """Resident memory (MiB) every `every` calls over `calls` calls of ``localize``.

    Returns
    -------
    dict
        ``samples``: ``(calls made, MiB)`` pairs, the first after one call; ``growth_mb``
        from the first sample to the last; ``growth_after_first_step_mb`` from the second;
        ``torch_loaded``: whether torch was in this process (it should not be: the figure
        is the runtime's own).
    """
    _check_count("calls", calls, 1)
    _check_count("every", every, 1)
    if len(images) == 0:
        raise InvalidArgument("memory_profile needs at least one image")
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
        "torch_loaded": "torch" in sys.modules,
    }


def _memory_in_child(
    model: str | os.PathLike | None, threads: int, optimization: str, calls: int
) -> dict[str, object]:
    """:func:`memory_profile` of a fresh interpreter that loads the model and localizes.

    The child imports the runtime only, as an application would (its ``torch_loaded`` says
    so), and inherits the environment, so a forced kernel path holds there too.
    """
    code = (
        "import json, sys\n"
        "from fgam.bench import memory_profile, sample_images\n"
        "from fgam.localizer import Localizer\n"
        "model, threads, opt, calls = json.loads(sys.argv[1])\n"
        "loc = Localizer.load(model, threads=threads, optimization=opt)\n"
        "images = sample_images(size=loc.config.image_size)\n"
        "print(json.dumps(memory_profile(loc, images, calls)))\n"
    )
    spec = json.dumps([None if model is None else str(model), threads, optimization, calls])
    # No time limit: the child makes as many calls as it was asked to.
    done = subprocess.run([sys.executable, "-c", code, spec], capture_output=True, text=True)
    if done.returncode != 0:
        last = (done.stderr.strip().splitlines() or ["no message"])[-1]
        raise FgamError(f"the memory profile's process failed: {last}")
    return json.loads(done.stdout)


def _session(path: Path, threads: int, optimization: str = "all") -> ort.InferenceSession:
    opts = ort.SessionOptions()
    opts.graph_optimization_level = _ORT_LEVELS[optimization]
    opts.intra_op_num_threads = threads
    opts.inter_op_num_threads = 1
    opts.log_severity_level = 3
    return ort.InferenceSession(str(path), sess_options=opts, providers=["CPUExecutionProvider"])


def _check_baseline_file(path: Path) -> Path:
    if not path.is_file():
        what = "is a directory" if path.is_dir() else "does not exist"
        raise InvalidModel(f"baseline {str(path)!r} {what}: give an ONNX file")
    return path


def _build_baseline(out: Path) -> Path:
    """Write the randomly initialised Tiny-YOLOv3 to `out`, from a child interpreter."""
    try:
        done = subprocess.run(
            [sys.executable, "-c", _BUILD_BASELINE, str(out)],
            capture_output=True,
            text=True,
            timeout=600,
        )
    except subprocess.TimeoutExpired:
        raise FgamError("building the Tiny-YOLOv3 baseline took over 10 minutes") from None
    if done.returncode == 3:
        raise ModuleNotFoundError(name=done.stdout.strip() or "torch")
    if done.returncode != 0 or not out.is_file():
        last = (done.stderr.strip().splitlines() or ["no message"])[-1]
        raise FgamError(f"building the Tiny-YOLOv3 baseline failed: {last}")
    return out


def load_baseline(
    path: str | os.PathLike | None, workdir: Path, threads: int, optimization: str = "all"
) -> ort.InferenceSession:
    """The paper's speed baseline, darknet's Tiny-YOLOv3 at 416x416, as an onnxruntime session.

    Parameters
    ----------
    path : path, optional
        An ONNX file with one input of static shape. Without it, the network is built with
        the train extra (randomly initialised: the forward pass costs the same whatever
        the weights) by a child interpreter, written to `workdir` and loaded from there,
        so torch never enters this process.
    workdir : Path
        Where the built network is written.
    threads : int
        Intra-op threads of the session.
    optimization : str
        onnxruntime graph optimisation level, one of :data:`OPTIMIZATION_LEVELS`.

    Raises
    ------
    InvalidModel
        `path` is missing, is not an ONNX file onnxruntime loads, or its input has no
        static shape.
    ModuleNotFoundError
        Without `path`, when the train extra (torch) is not installed.
    """
    if optimization not in _ORT_LEVELS:
        raise InvalidArgument(
            f"optimization must be one of {OPTIMIZATION_LEVELS}, got {optimization!r}"
        )
    if path is None:
        onnx = _build_baseline(workdir / "yolov3-tiny-416.onnx")
    else:
        onnx = _check_baseline_file(Path(path))
    try:
        session = _session(onnx, threads, optimization)
    except Exception as exc:  # onnxruntime raises its own untyped errors
        first = (str(exc).strip().splitlines() or [type(exc).__name__])[0]
        raise InvalidModel(f"baseline {str(onnx)!r} is not an ONNX model: {first}") from None
    inputs = session.get_inputs()
    if (
        len(inputs) != 1
        or inputs[0].type != "tensor(float)"
        or not all(isinstance(d, int) and d > 0 for d in inputs[0].shape)
    ):
        raise InvalidModel(
            f"baseline {str(onnx)!r} must take one float input of static shape, "
            f"got {[(i.type, i.shape) for i in inputs]}"
        )
    return session


def sample_images(n: int = 8, seed: int = 7, size: Sequence[int] | None = None) -> list[np.ndarray]:
    """`n` synthetic scenes to time on, of `size` ``(height, width)``.

    By default, and for sizes under the 400 x 400 a scene needs, they are 1024 x 1280.
    """
    from fgam.synth import IMAGE_SIZE, render_scene, scene_rng

    if size is None or min(size) < 400:
        size = IMAGE_SIZE
    shape = (int(size[0]), int(size[1]))
    return [render_scene(scene_rng(seed, i), shape).image for i in range(n)]


def _print_block(title: str, block: dict[str, object], rate: str) -> None:
    print(title)
    for stage, p in block["stages_ms"].items():  # type: ignore[union-attr]
        print(
            f"  {stage:<10} median {p['median']:7.2f}  p90 {p['p90']:7.2f}  p99 {p['p99']:7.2f} ms"
        )
    print(f"  {rate} {block['calls_per_busy_s']:.1f}/s, ok {block['ok_share']:.3f}")


def bench_command(args: argparse.Namespace) -> int:
    """``fgam bench``: print latency figures of the localizer and the paper's baseline.

    ``--path`` forces the matcher's kernel path for the run (through ``FGAM_KERNEL_PATH``);
    ``--optimization`` sets onnxruntime's graph optimisation level of both networks.
    Torch never enters this process (a child interpreter builds the baseline), and
    resident memory (``--memory-calls``) is measured in a fresh process that only loads
    the model and localizes.
    """
    if getattr(args, "path", None):
        if args.path not in available_paths():
            raise InvalidArgument(
                f"kernel path {args.path!r} is not available here; choose from "
                f"{', '.join(available_paths())}"
            )
        os.environ[KERNEL_PATH_ENV] = args.path
    if args.baseline is not None:
        _check_baseline_file(Path(args.baseline))  # before the runs, not after
    path = kernel_path()
    threads = args.threads or physical_cores()
    optimization = getattr(args, "optimization", "all")
    localizer = Localizer.load(args.model, threads=threads, optimization=optimization)
    with tempfile.TemporaryDirectory() as tmp:
        # Loaded (or built) first, so that a bad file fails before the runs.
        try:
            base = load_baseline(args.baseline, Path(tmp), threads, optimization)
        except ModuleNotFoundError as exc:
            base = None
            baseline_error = f"the baseline needs the train extra ({exc.name} missing)"
    images = sample_images(size=localizer.config.image_size)  # the model's camera
    for img in images[:3]:
        localizer.localize(img)
    pause = args.pause_ms / 1000.0
    out: dict[str, object] = {
        "kernel_path": path,
        "threads": threads,
        "optimization": optimization,
        "runs": args.runs,
        "onnxruntime": ort.__version__,
        "input_size": list(localizer.config.input_size),
        "image_size": list(images[0].shape),
        "warm": time_localize(localizer, images, args.runs),
        "paced": time_localize(localizer, images, args.runs, pause),
    }
    if base is None:
        out["baseline_error"] = baseline_error
    else:
        out["baseline_warm_ms"] = time_forward(base, args.runs)
        out["baseline_paced_ms"] = time_forward(base, args.runs, pause)
        for mode in ("warm", "paced"):
            total = out[mode]["stages_ms"]["total"]["median"]  # type: ignore[index]
            out[f"ratio_{mode}"] = total / out[f"baseline_{mode}_ms"]["median"]  # type: ignore[index]
        out["in_turn"] = time_in_turn(localizer, images, base, args.runs)
    if args.memory_calls:
        out["memory"] = _memory_in_child(args.model, threads, optimization, args.memory_calls)
    if args.json:
        print(json.dumps(out, indent=2))
        return 0
    print(
        f"fgam bench: {args.runs} calls per mode, {threads} thread(s), "
        f"onnxruntime {ort.__version__} (graph optimisation {optimization}), "
        f"images {images[0].shape[0]}x{images[0].shape[1]}, "
        f"network input {localizer.config.input_size[0]}x{localizer.config.input_size[1]}, "
        f"matcher kernel path {path}"
    )
    _print_block("back-to-back:", out["warm"], "throughput")  # type: ignore[arg-type]
    _print_block(
        f"frame-paced ({args.pause_ms:g} ms pause before each call):",
        out["paced"],  # type: ignore[arg-type]
        "1 / mean latency (not a delivered rate: the caller sleeps between calls)",
    )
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
        turn = out["in_turn"]
        print(
            f"in turn ({args.runs} pairs of one localize, then one baseline forward): "
            f"localize median {turn['localize_ms']['median']:.2f} ms, "  # type: ignore[index]
            f"forward median {turn['forward_ms']['median']:.2f} ms, "  # type: ignore[index]
            f"ratio per pair median {turn['ratio']['median']:.2f}, "  # type: ignore[index]
            f"p90 {turn['ratio']['p90']:.2f}"  # type: ignore[index]
        )
    else:
        print(out.get("baseline_error", ""))
    if "memory" in out:
        m = out["memory"]
        print(
            "resident memory (MiB) of a fresh process that loads the model and localizes "
            f"(torch {'loaded' if m['torch_loaded'] else 'not loaded'}), by calls made: "  # type: ignore[index]
            + ", ".join(f"{i}: {mb:.1f}" for i, mb in m["samples"])  # type: ignore[index]
            + f" (growth {m['growth_mb']:+.1f} MiB)"  # type: ignore[index]
        )
    return 0
