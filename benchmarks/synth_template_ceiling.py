"""How well plain NCC can do on a scene family: tip templates from training scenes, true boxes.

Usage::

    python benchmarks/synth_template_ceiling.py [--family shelf plate] [--look standard harsh]
                                                [--train 40] [--test 30]

For each family and look: builds the tip templates from the labels of ``--train`` scenes
(seed 50) with :func:`fgam.templates.build_templates` (40x30, as ``fgam train``), then
matches them with :func:`fgam.matcher.locate` in each labelled box of ``--test`` scenes
(seed 60, no glare) widened by 20 px, as the localizer's search window is. No detector,
no refiner, no safeguards: a yardstick of how learnable a family's tips are for the
paper's template matching, not a result of fgam.

Prints the number of templates, the share of points found more than 7 px off, and for
the others the mean error and the spread of the error along and across the part.
"""

from __future__ import annotations

import argparse
import sys

import numpy as np

from fgam.matcher import locate
from fgam.synth import FAMILIES, LOOKS, render_scene, scene_rng
from fgam.templates import build_templates


def ceiling(family: str, look: str, n_train: int, n_test: int, tol: float = 7.0) -> dict:
    """Template-matching errors on `n_test` scenes with templates from `n_train` scenes."""
    train = [render_scene(scene_rng(50, i), family=family, look=look) for i in range(n_train)]
    templates = build_templates(
        [s.image for s in train], [np.array([lab.point for lab in s.labels]) for s in train]
    )
    errors, along, across = [], [], []
    for i in range(n_test):
        scene = render_scene(scene_rng(60, i), family=family, look=look, glare=0.0)
        rois = np.array(
            [
                [x - 20, y - 20, x + w + 20, y + h + 20]
                for x, y, w, h in (lab.bbox for lab in scene.labels)
            ]
        )
        found = locate(scene.image, templates, rois).points
        for p, lab in zip(found, scene.labels, strict=True):
            e = p - np.asarray(lab.point)
            d = np.asarray(lab.direction)
            errors.append(float(np.hypot(*e)))
            if errors[-1] <= tol:
                along.append(float(e @ d))
                across.append(float(e @ np.array([-d[1], d[0]])))
    errors_a = np.array(errors)
    good = errors_a[errors_a <= tol]
    return {
        "family": family,
        "look": look,
        "templates": len(templates),
        "points": len(errors),
        "share_off": float(np.mean(errors_a > tol)),
        "mean_error_px": float(good.mean()) if len(good) else float("nan"),
        "sd_along_px": float(np.std(along)) if along else float("nan"),
        "sd_across_px": float(np.std(across)) if across else float("nan"),
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--family", nargs="+", choices=FAMILIES, default=list(FAMILIES))
    p.add_argument("--look", nargs="+", choices=LOOKS, default=["standard"])
    p.add_argument("--train", type=int, default=40, help="scenes the templates come from")
    p.add_argument("--test", type=int, default=30, help="scenes to match in")
    args = p.parse_args(argv)
    if args.train < 1 or args.test < 1:
        p.error("--train and --test must be >= 1")
    print(
        f"{'family':<7} {'look':<9} {'tmpl':>4} {'points':>6} {'>7px':>6} {'err px':>6} "
        f"{'sd along':>8} {'sd across':>9}"
    )
    for family in args.family:
        for look in args.look:
            r = ceiling(family, look, args.train, args.test)
            print(
                f"{family:<7} {look:<9} {r['templates']:>4} {r['points']:>6} "
                f"{r['share_off']:>6.3f} {r['mean_error_px']:>6.2f} {r['sd_along_px']:>8.2f} "
                f"{r['sd_across_px']:>9.2f}"
            )
    return 0


if __name__ == "__main__":
    sys.exit(main())
