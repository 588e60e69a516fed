"""Bad arguments to the public functions raise fgam's own exception, which is also a
ValueError, so that ``except fgam.FgamError`` catches every error fgam raises on purpose."""

import ast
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
