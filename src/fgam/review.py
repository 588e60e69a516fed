"""The review loop: alarm images from the results log, ready to correct and retrain on.

``fgam review --db results.sqlite --keep kept/ --out review/`` copies the kept images of
alarmed requests to ``review/images/`` and writes ``review/review.json``, a COCO keypoints
file (the category and layout :mod:`fgam.dataset` reads) with one annotation per candidate:
every ROI the detector found, with the point the matcher put in it (accepted or turned down
by a safeguard; a ROI where the matcher found no peak gets its box centre). Import it into
CVAT or Label Studio, correct the boxes and points, export COCO keypoints, and add them
to the training set of the next ``fgam train`` with ``fgam merge`` (which, like ``fgam
train`` and ``fgam evaluate``, refuses ``review.json`` itself:
:func:`fgam.dataset.check_not_review`). The COCO ``info`` block says, per
image, the log record, the alarm and each candidate's status and reasons.
"""

from __future__ import annotations

import json
import math
import os
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from fgam._atomic import atomic_write_with, check_writable
from fgam.dataset import (
    CATEGORY,
    REVIEW_DESCRIPTION,
    Annotation,
    Dataset,
    ImageRecord,
    save_coco,
)
from fgam.errors import FgamError
from fgam.serve.log import open_readonly, query_rows
from fgam.serve.store import kept_file
from fgam.types import is_finite_number

__all__ = ["ReviewSummary", "write_review"]


@dataclass(frozen=True)
class ReviewSummary:
    """What :func:`write_review` wrote.

    Attributes
    ----------
    images, annotations : int
        Images copied and candidate annotations written.
    missing : list of int
        Record ids of alarms whose kept image is gone (deleted under the disk cap).
    coco : pathlib.Path
        The COCO file.
    removed : int
        Images of an earlier review in ``images/`` that this one does not hold, removed.
    """

    images: int
    annotations: int
    missing: list[int]
    coco: Path
    removed: int = 0


def _candidate(
    box: Any, x: Any, y: Any, size: tuple[int, int]
) -> tuple[tuple[float, float, float, float], tuple[float, float]]:
    """A COCO box (clipped to the image, holding its point) and point for one candidate."""
    h, w = size
    x0, y0, x1, y1 = (float(v) for v in box)
    x0, y0 = max(0.0, min(x0, w - 1.0)), max(0.0, min(y0, h - 1.0))
    x1, y1 = max(x0 + 1.0, min(x1, float(w))), max(y0 + 1.0, min(y1, float(h)))
    if x is None or y is None or not (math.isfinite(x) and math.isfinite(y)):
        x, y = 0.5 * (x0 + x1), 0.5 * (y0 + y1)
    x = min(max(float(x), 0.0), w - 1.0)
    y = min(max(float(y), 0.0), h - 1.0)
    x0, y0, x1, y1 = min(x0, x), min(y0, y), max(x1, x), max(y1, y)
    return (x0, y0, x1 - x0, y1 - y0), (x, y)


def _result_problem(result: Any) -> str | None:
    """What is wrong with a logged ``Result.to_dict()`` for a review, or None."""
    if not isinstance(result, dict):
        return "its result is not a JSON object"
    size = result.get("image_size")
    if not (
        isinstance(size, list)
        and len(size) == 2
        and all(is_finite_number(v) and v >= 1 and v == int(v) for v in size)
    ):
        return f"its result has no valid image_size (got {size!r})"
    for key in ("points", "rejected"):
        items = result.get(key)
        if not isinstance(items, list):
            return f"its result has no {key} list"
        for i, c in enumerate(items):
            if not isinstance(c, dict):
                return f"{key}[{i}] of its result is not a JSON object"
            box = c.get("box")
            if not (isinstance(box, list) and len(box) == 4 and all(map(is_finite_number, box))):
                return f"{key}[{i}] of its result has no valid box (got {box!r})"
            if any(c.get(k) is not None and not is_finite_number(c.get(k)) for k in ("x", "y")):
                return f"{key}[{i}] of its result has a point that is not a number"
            reasons = c.get("reasons", [])
            if not (isinstance(reasons, list) and all(isinstance(r, str) for r in reasons)):
                return f"{key}[{i}] of its result has reasons that are not a list of codes"
    return None


def _earlier_images(out_dir: Path, keep_dir: Path) -> list[Path]:
    """The kept images in ``out_dir/images`` that the ``review.json`` there lists (an
    earlier review's); none where that folder is the server's own ``--keep`` folder."""
    images_dir = out_dir / "images"
    try:
        if images_dir.resolve() == keep_dir.resolve():
            return []
        doc = json.loads((out_dir / "review.json").read_text(encoding="utf-8"))
        names = [Path(str(i["file_name"])).name for i in doc["images"]]
    except (OSError, ValueError, KeyError, TypeError):
        return []
    return [p for n in names if (p := kept_file(images_dir, n)) is not None]


def write_review(
    db: str | os.PathLike,
    keep: str | os.PathLike,
    out: str | os.PathLike,
    since: float | None = None,
    limit: int = 0,
) -> ReviewSummary:
    """Write the kept alarm images and a COCO file of their candidates to `out`.

    Every alarm is checked before anything is written: a malformed record refuses the
    whole review, and nothing is written.

    Parameters
    ----------
    db : path
        The server's results log.
    keep : path
        The server's ``--keep`` folder.
    out : path
        Output folder (``images/`` and ``review.json``); created if needed.
    since : float, optional
        Unix time: only alarms from then on.
    limit : int
        At most this many alarms, newest first (0: all).

    Raises
    ------
    FgamError
        No such database or keep folder, a file that is not a results log, or an alarm
        record whose result is malformed (naming the record).
    InvalidOutput
        `out`, its ``images/`` or its ``review.json`` cannot be written.
    """
    keep_dir = Path(keep)
    if not keep_dir.is_dir():
        what = "is a file, not a folder" if keep_dir.exists() else "does not exist"
        raise FgamError(f"keep folder {str(keep_dir)!r} {what}")
    out_dir = Path(out)
    images_dir = out_dir / "images"
    check_writable(out_dir, directory=True)
    check_writable(images_dir, directory=True)
    check_writable(out_dir / "review.json")
    rows = query_rows(open_readonly(db), since=since, limit=limit, alarms_kept=True)
    earlier = _earlier_images(out_dir, keep_dir)
    records, missing, notes = [], [], []
    copied: dict[str, int] = {}  # file name in images/ -> its image id
    sources: list[Path] = []  # the kept images to copy, in image id order
    ann_id = 1
    for row in reversed(rows):  # oldest first
        src = kept_file(keep_dir, row["kept"])
        result = row.get("result")
        if src is None or not result:
            missing.append(row["id"])
            continue
        if src.name in copied:  # the same image alarmed again: annotated once
            notes.append({"image_id": copied[src.name], "record_id": row["id"], "repeat": True})
            continue
        problem = _result_problem(result)
        if problem is not None:
            raise FgamError(
                f"results log {str(db)!r}: alarm record {row['id']}: {problem}; nothing was written"
            )
        image_id = copied[src.name] = len(copied) + 1
        sources.append(src)
        h, w = (int(v) for v in result["image_size"])
        anns, cands = [], []
        for status, items in (("accepted", result["points"]), ("rejected", result["rejected"])):
            for c in items:
                bbox, point = _candidate(c["box"], c.get("x"), c.get("y"), (h, w))
                anns.append(Annotation(ann_id, image_id, CATEGORY["id"], bbox, point))
                cands.append(
                    {
                        "annotation_id": ann_id,
                        "status": status,
                        "reasons": list(c.get("reasons", ())),
                        "score": c.get("score"),
                        "confidence": c.get("confidence"),
                    }
                )
                ann_id += 1
        records.append(ImageRecord(image_id, f"images/{src.name}", h, w, tuple(anns)))
        notes.append(
            {
                "image_id": image_id,
                "record_id": row["id"],
                "time": row["time"],
                "station": row["station"],
                "alarm": row["message"],
                "candidates": cands,
            }
        )
    info = {
        "description": REVIEW_DESCRIPTION,
        "records": notes,
        "missing_images": missing,
    }
    dataset = Dataset(out_dir, records, [dict(CATEGORY)], info)
    # The images of an earlier review that this one does not hold would be imported with
    # its COCO file as images without a joint: removed once it is written.
    held = {src.name for src in sources}
    stale = [p for p in earlier if p.name not in held]
    written: list[Path] = []  # images this call created, removed again if it fails
    try:
        for src in sources:
            dst = images_dir / src.name
            if not dst.exists():
                written.append(dst)
            atomic_write_with(dst, lambda p, src=src: shutil.copyfile(src, p))
        coco = save_coco(dataset, out_dir / "review.json")
    except BaseException:
        for dst in written:
            dst.unlink(missing_ok=True)
        raise
    for p in stale:
        p.unlink(missing_ok=True)
    n_ann = sum(len(r.annotations) for r in records)
    return ReviewSummary(len(records), n_ann, missing, coco, len(stale))
