"""Training side of fgam: the attention network in PyTorch, its training and ONNX export.

Needs the ``train`` extra (torch, onnx, onnxscript, matplotlib). This package imports no
torch at module level, so ``fgam.train.cli`` and ``fgam.train.options`` load without it;
the modules that need torch (``model``, ``loss``, ``trainer``, ``export``, ...) import it
themselves. The runtime (``fgam`` outside this package) never imports from here.
"""

from __future__ import annotations

__all__: list[str] = []
