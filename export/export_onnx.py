"""Export a training checkpoint to a complete fgam model directory (same as ``fgam export``).

Usage::

    python export/export_onnx.py --checkpoint runs/model/best.pt --out models/default

This runs ``fgam export`` itself: the same options, output, one-line errors and exit
statuses (2 for bad input or a missing training extra).
"""

from __future__ import annotations

import sys
from collections.abc import Sequence

from fgam.cli import main as fgam_main


def main(argv: Sequence[str] | None = None) -> int:
    """Run ``fgam export`` with `argv` (default: this script's arguments)."""
    return fgam_main(["export", *(sys.argv[1:] if argv is None else argv)])


if __name__ == "__main__":
    sys.exit(main())
