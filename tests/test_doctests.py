"""The docstring examples of the package run and show what they say.

Only modules whose source holds an example are imported; one that needs an optional
extra (torch for ``fgam.train``, FastAPI for ``fgam.serve.app``) is skipped where the
extra is not installed.
"""

from __future__ import annotations

import doctest
import importlib
from pathlib import Path

import pytest

import fgam

ROOT = Path(fgam.__file__).resolve().parent
#: Extras a module may need; without one its examples are skipped, not failed.
OPTIONAL = {"torch", "fastapi", "pydantic", "uvicorn", "starlette", "onnx", "httpx"}


def _modules_with_examples() -> list[str]:
    names = []
    for path in sorted(ROOT.rglob("*.py")):
        if ">>>" not in path.read_text(encoding="utf-8"):
            continue
        parts = path.relative_to(ROOT.parent).with_suffix("").parts
        names.append(".".join(parts[:-1] if parts[-1] == "__init__" else parts))
    return names


MODULES = _modules_with_examples()


def test_the_package_has_examples_to_run():
    assert {"fgam", "fgam.types", "fgam.localizer", "fgam.modeldir"} <= set(MODULES)


@pytest.mark.parametrize("name", MODULES)
def test_examples(name):
    try:
        module = importlib.import_module(name)
    except ModuleNotFoundError as exc:
        if (exc.name or "").split(".")[0] in OPTIONAL:
            pytest.skip(f"{name} needs {exc.name}")
        raise
    finder = doctest.DocTestFinder(exclude_empty=True)
    runner = doctest.DocTestRunner(optionflags=doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE)
    report: list[str] = []
    tests = [t for t in finder.find(module, name) if t.examples]
    assert tests, f"{name} holds '>>>' but doctest finds no example in it"
    for test in tests:
        runner.run(test, out=report.append)
    result = runner.summarize(verbose=False)
    assert result.failed == 0, "".join(report)
