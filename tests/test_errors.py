"""Bad arguments to the public functions raise fgam's own exception, which is also a
ValueError, so that ``except fgam.FgamError`` catches every error fgam raises on purpose."""

import ast
import pickle
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context
from pathlib import Path

import numpy as np
import pytest

import fgam
from fgam import glare, matcher
from fgam.synth import render_scene, scene_rng
from fgam.train import anchors

SRC = Path(__file__).resolve().parents[1] / "src" / "fgam"

CALLS = {
    "synth glare": lambda: render_scene(scene_rng(1, 0), glare=2.0),
    "synth seed": lambda: scene_rng(-1, 0),
    "flatten share": lambda: glare.flatten_brightest(np.zeros((10, 10), np.uint8), 1.5),
    "anchors empty": lambda: anchors.kmeans_anchors(np.zeros((0, 2)), 3),
    "kernel path": lambda: matcher.match_template(
        np.zeros((60, 60), np.uint8), np.zeros((10, 10), np.uint8), path="bogus"
    ),
}


@pytest.mark.parametrize("call", CALLS.values(), ids=CALLS.keys())
def test_bad_argument_raises_invalid_argument(call):
    with pytest.raises(fgam.InvalidArgument) as info:
        call()
    assert isinstance(info.value, fgam.FgamError) and isinstance(info.value, ValueError)
    assert str(info.value)


def test_the_package_raises_no_bare_builtin_value_error():
    """`fgam.errors` promises that every error raised on purpose derives from FgamError: no
    module raises a bare ValueError (argparse's types raise ArgumentTypeError, as argparse
    asks)."""
    bare = []
    for path in sorted(SRC.rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, ast.Raise) and isinstance(node.exc, ast.Call):
                func = node.exc.func
                if isinstance(func, ast.Name) and func.id == "ValueError":
                    bare.append(f"{path.relative_to(SRC)}:{node.lineno}")
    assert bare == []


def _errors():
    from fgam.calibration import CalibrationError
    from fgam.localizer import LocalizationAlarm
    from fgam.serve.service import Refused
    from fgam.types import Result

    alarm = Result((), False, "0 of 2 points found", (), (), {"total": 1.0}, (64, 64), 2)
    return [
        LocalizationAlarm(alarm),
        fgam.DatasetError(["image 1: no such file", "annotation 2: unknown category_id 7"]),
        fgam.InvalidImage("x.png could not be decoded"),
        CalibrationError("pair 1: pixel must be 2 finite numbers"),
        Refused(503, "overload", "the server is busy", 17),
    ]


@pytest.mark.parametrize("exc", _errors(), ids=lambda e: type(e).__name__)
def test_errors_survive_a_pickle_round_trip(exc):
    """A process pool sends exceptions back pickled: each comes back whole."""
    back = pickle.loads(pickle.dumps(exc))
    assert type(back) is type(exc) and str(back) == str(exc)
    assert vars(back) == vars(exc)


def _localize(image: np.ndarray):
    return fgam.localize(image)


def test_an_alarm_in_a_process_pool_comes_back_as_itself():
    blank = np.full((1024, 1280), 80, np.uint8)
    scene = render_scene(scene_rng(1, 0)).image
    with ProcessPoolExecutor(1, mp_context=get_context("spawn")) as pool:
        futures = [pool.submit(_localize, image) for image in (blank, scene)]
        with pytest.raises(fgam.LocalizationAlarm) as info:
            futures[0].result(timeout=120)
        assert len(futures[1].result(timeout=120)) == 2
    assert info.value.result.ok is False and info.value.result.alarm == str(info.value)
