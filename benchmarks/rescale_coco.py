"""A labelled set as a camera of another resolution would see it.

Usage::

    python benchmarks/rescale_coco.py --data data/synth/annotations-train.json \\
        --scale 1.6 --out data/synth-x1.6

Resizes every image of the COCO keypoints file ``--data`` by ``--scale`` (area averaging
when shrinking, bilinear when enlarging), maps its boxes and points with the same
transform as the pixels (:func:`fgam.synth.as_camera`), and writes the images under
``--out/<the file's stem>/images/`` and the labels to ``--out/<the same file name>``.
Files already there from an earlier run of the same images are rewritten. Run it on a
split's two files to get a test set of the same camera: this is how the "other
cameras" rows of ``docs/measurements.md`` are made, for ``fgam train`` and ``fgam
evaluate`` to run on.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

import numpy as np

from fgam.dataset import Dataset, ImageRecord, load_coco, save_coco
from fgam.errors import FgamError
from fgam.imageio import write_image
from fgam.synth import as_camera


def rescale(dataset: Dataset, scale: float, out: Path) -> Dataset:
    """Write `dataset`'s images resized by `scale` under ``out/images``; the new dataset."""
    records = []
    for i, rec in enumerate(dataset.images):
        corners = [(a.bbox[0], a.bbox[1]) for a in rec.annotations]
        image, mapped, (sx, sy) = as_camera(
            dataset.read(rec), np.array([*dataset.points(rec), *corners]), scale
        )
        name = f"images/{i:04d}.png"
        (out / name).parent.mkdir(parents=True, exist_ok=True)
        write_image(out / name, image)
        m = len(rec.annotations)
        anns = tuple(
            dataclasses.replace(
                a,
                point=(float(mapped[j, 0]), float(mapped[j, 1])),
                bbox=(
                    float(mapped[m + j, 0]),
                    float(mapped[m + j, 1]),
                    a.bbox[2] * sx,
                    a.bbox[3] * sy,
                ),
            )
            for j, a in enumerate(rec.annotations)
        )
        records.append(ImageRecord(rec.id, name, image.shape[0], image.shape[1], anns))
    info = {**dataset.info, "rescaled": {"scale": scale}}
    return Dataset(out, records, dataset.categories, info)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", required=True, type=Path, help="COCO keypoints JSON")
    ap.add_argument("--scale", required=True, type=float, help="factor, 0.1 to 4")
    ap.add_argument("--out", required=True, type=Path, help="output folder")
    args = ap.parse_args(argv)
    if not 0.1 <= args.scale <= 4.0:
        print(f"rescale_coco: --scale must lie in [0.1, 4], got {args.scale}", file=sys.stderr)
        return 2
    try:
        dataset = load_coco(args.data)
        out = args.out
        if out.resolve() == Path(dataset.root).resolve():
            print("rescale_coco: --out must not be the dataset's own folder", file=sys.stderr)
            return 2
        # Another file of the same folder (the other half of a split) gets its own images.
        new = rescale(dataset, args.scale, out / args.data.stem)
        path = save_coco(new, out / args.data.name)
    except (FgamError, OSError) as exc:
        print(f"rescale_coco: {exc}", file=sys.stderr)
        return 2
    print(path)
    return 0


if __name__ == "__main__":
    sys.exit(main())
