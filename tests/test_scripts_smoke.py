"""Every script in benchmarks/ and export/ runs at HEAD, with tiny arguments.

The figures they print are not checked here (they are timings on a shared machine); each
run must exit 0 and print the line its figures hang on, so that no script can rot unseen.
"""

from __future__ import annotations

import os
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import pytest

from fgam.cli import main

ROOT = Path(__file__).resolve().parents[1]
FOLDERS = ("benchmarks", "export")
HAS_TORCH = subprocess.run([sys.executable, "-c", "import torch"]).returncode == 0
HAS_CHROMIUM = Path("/usr/bin/chromium").exists() and Path("/usr/bin/chromedriver").exists()


@dataclass(frozen=True)
class Case:
    """One run of a script: arguments (``{tmp}``, ``{data}``, ``{model}`` filled in), what
    its output must hold, and why it may be skipped here."""

    script: str
    args: tuple[str, ...]
    expect: str
    needs_torch: bool = False
    needs_chromium: bool = False


CASES = [
    # Latency: the bundled model as the baseline file, so no network is built.
    Case(
        "benchmarks/bench_localize.py",
        ("--runs", "2", "--pause-ms", "0", "--memory-calls", "2", "--baseline", "{onnx}"),
        "localize total / baseline forward",
    ),
    Case("benchmarks/bench_matcher.py", ("--calls", "2", "--repeat", "1"), "(b)/(a)"),
    Case("benchmarks/bench_optimization.py", ("--runs", "2", "--threads", "1"), "total / all"),
    Case(
        "benchmarks/bench_onnx_forward.py",
        ("--runs", "2", "--threads", "1"),
        "yolov3-tiny",
        needs_torch=True,
    ),
    Case(
        "benchmarks/model_flops.py",
        ("--input-size", "128x160", "--model", "{model}"),
        "yolov3-tiny",
        needs_torch=True,
    ),
    Case(
        "benchmarks/quantize_int8.py",
        ("--model", "{model}", "--calibration", "{data}/annotations-train.json")
        + ("--test", "{data}/annotations-test.json", "--out", "{tmp}/int8")
        + ("--calibration-images", "2", "--runs", "2", "--threads", "1"),
        "forward median: fp32",
    ),
    Case(
        "benchmarks/stress_fp.py",
        ("--family", "shelf", "--look", "standard", "--n", "2", "--report", "{tmp}/stress"),
        "wall",
    ),
    Case(
        "benchmarks/refit_rule.py",
        ("{model}", "{data}/annotations-train.json", "{tmp}/refit"),
        "cross-validated recall",
    ),
    Case(
        "benchmarks/rescale_coco.py",
        ("--data", "{data}/annotations-test.json", "--scale", "0.5", "--out", "{tmp}/half"),
        "annotations-test.json",
    ),
    Case(
        "benchmarks/synth_template_ceiling.py",
        ("--family", "shelf", "--train", "2", "--test", "2"),
        "shelf",
    ),
    # A server in a subprocess, over HTTP and TCP, for one or two rounds (a few seconds).
    Case(
        "benchmarks/load_serve.py",
        ("--seconds", "1", "--clients", "2", "--threads", "1", "--rounds", "2"),
        "clients at once",
    ),
    Case(
        "benchmarks/load_serve.py",
        ("--seconds", "1", "--clients", "1", "--threads", "1", "--rounds", "1")
        + ("--screenshot", "{tmp}/page.png"),
        "clients at once",
        needs_chromium=True,
    ),
    # A checkpoint of a tiny network trained for one epoch on the tiny dataset.
    Case(
        "export/export_onnx.py",
        ("--checkpoint", "{checkpoint}", "--out", "{tmp}/exported"),
        "",
        needs_torch=True,
    ),
]


def _params():
    for case in CASES:
        marks = []
        if case.needs_torch and not HAS_TORCH:
            marks.append(pytest.mark.skip(reason="needs torch (the train extra)"))
        if case.needs_chromium and not HAS_CHROMIUM:
            marks.append(pytest.mark.skip(reason="needs /usr/bin/chromium and chromedriver"))
        name = Path(case.script).stem + ("-screenshot" if case.needs_chromium else "")
        yield pytest.param(case, marks=marks, id=name)


def test_every_script_has_a_smoke_run():
    scripts = {str(p.relative_to(ROOT)) for folder in FOLDERS for p in (ROOT / folder).glob("*.py")}
    assert scripts == {c.script for c in CASES}


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """A 6-image synthetic dataset split 4 / 2, and the bundled model's paths."""
    root = tmp_path_factory.mktemp("smoke")
    data = root / "data"
    assert main(["synth", "--out", str(data), "--n", "6", "--seed", "3"]) == 0
    ann = data / "annotations.json"
    assert main(["split", str(ann), "--test", "2", "--seed", "0"]) == 0
    model = ROOT / "models" / "default"
    return {"data": data, "model": model, "onnx": model / "model.onnx", "root": root}


@pytest.fixture(scope="module")
def checkpoint(tiny):
    """best.pt of ``fgam train`` on the tiny dataset: 1 + 1 epochs at 64x80, width 0.25."""
    out = tiny["root"] / "trained"
    args = ["train", "--data", str(tiny["data"] / "annotations-train.json"), "--out", str(out)]
    args += ["--epochs-frozen", "1", "--epochs", "1", "--input-size", "64x80"]
    args += ["--width", "0.25", "--threads", "1", "--quiet"]
    done = _run([sys.executable, "-m", "fgam.cli", *args], ROOT)
    assert done.returncode == 0, done.stderr
    return out / "best.pt"


def _run(cmd: list[str], cwd: Path) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    return subprocess.run(cmd, cwd=cwd, capture_output=True, text=True, timeout=300, env=env)


@pytest.mark.parametrize("case", list(_params()))
def test_script_runs(case, tiny, tmp_path, request):
    fill = {**{k: str(v) for k, v in tiny.items()}, "tmp": str(tmp_path)}
    if "{checkpoint}" in case.args:
        fill["checkpoint"] = str(request.getfixturevalue("checkpoint"))
    args = [a.format(**fill) for a in case.args]
    done = _run([sys.executable, str(ROOT / case.script), *args], ROOT)
    assert done.returncode == 0, f"{case.script} {' '.join(args)}\n{done.stderr[-3000:]}"
    assert case.expect in done.stdout, done.stdout[-3000:]
    if case.script == "export/export_onnx.py":
        from fgam.localizer import Localizer

        assert Localizer.load(tmp_path / "exported").k >= 1
    if "--screenshot" in case.args:
        assert (tmp_path / "page.png").stat().st_size > 0
