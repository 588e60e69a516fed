"""Export a training checkpoint to a complete fgam model directory (same as ``fgam export``).

Usage::

    python export/export_onnx.py --checkpoint runs/model/best.pt --out models/default
"""

from __future__ import annotations

import argparse
import sys

from fgam.errors import FgamError
from fgam.train.cli import add_export_arguments, run_export


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_export_arguments(parser)
    args = parser.parse_args(argv)
    try:
        return run_export(args)
    except FgamError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
