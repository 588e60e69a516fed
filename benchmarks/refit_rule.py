"""Fit a model's accept rule again with this checkout's code, the network unchanged.

Usage::

    python benchmarks/refit_rule.py MODEL_DIR TRAIN.json OUT_DIR

Copies ``MODEL_DIR`` to ``OUT_DIR`` (without its checkpoints) and runs
:func:`fgam.train.acceptance.fit_acceptance` on the training set ``TRAIN.json`` with the
model's own network, templates, refiner, safeguards, seed and tolerance, as ``fgam train``
runs it after training: ``verifier`` and ``scores.acceptance`` of ``OUT_DIR/fgam.json``
are replaced. So a change of the rule's fit is measured on a trained network without
training it again (``benchmarks/stress_fp.py --model OUT_DIR``, ``fgam evaluate``).
Prints the thresholds and the cross-validated recall.
"""

from __future__ import annotations

import argparse
import json
import shutil
from pathlib import Path

from fgam._atomic import atomic_write_text
from fgam.dataset import load_coco
from fgam.localizer import Localizer
from fgam.train.acceptance import fit_acceptance, glare_copies
from fgam.train.options import TrainOptions


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("model", type=Path, help="model directory")
    parser.add_argument("data", type=Path, help="the COCO file it was trained on")
    parser.add_argument("out", type=Path, help="model directory to write (a copy)")
    args = parser.parse_args()
    if args.out.resolve() == args.model.resolve():
        parser.error("OUT_DIR must not be MODEL_DIR")
    meta = json.loads((args.model / "fgam.json").read_text())
    localizer = Localizer.load(args.model)
    if localizer.verifier is None:
        parser.error(f"{args.model} has no accept rule to fit again")
    training = meta["training"]
    copies = glare_copies(training.get("glare_rate", TrainOptions.glare_rate))  # as applied
    dataset = load_coco(args.data)
    dataset.bit_depth = localizer.config.bit_depth
    fit = fit_acceptance(
        localizer.attention,
        dataset,
        localizer.config,
        localizer.templates,
        localizer.refiner,
        localizer.verifier.contexts,
        tolerance=training.get("tolerance", 7.0),
        seed=training["seed"],
        glare_copies=copies,
    )
    if fit.verifier is None:
        raise SystemExit(f"no accept rule fitted: {fit.summary.get('verifier')}")
    shutil.rmtree(args.out, ignore_errors=True)
    shutil.copytree(args.model, args.out, ignore=shutil.ignore_patterns("*.pt"))
    meta["verifier"] = fit.verifier.to_dict()
    meta["scores"]["acceptance"] = fit.summary
    atomic_write_text(args.out / "fgam.json", json.dumps(meta, indent=2) + "\n")
    cv = fit.verifier.cv
    parts = ", ".join(
        f"{name} {cv[name]['recall']}" for name in ("as_labelled", "under_glare") if name in cv
    )
    print(
        f"{args.out}: threshold {cv['threshold']}; cross-validated recall {cv['recall']} ({parts})"
    )


if __name__ == "__main__":
    main()
