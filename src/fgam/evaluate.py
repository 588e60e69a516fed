"""Evaluation as in the paper's table I (section V-C): TP, FP, FN at a pixel tolerance."""

from __future__ import annotations

import argparse
import json
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

import cv2
import numpy as np

from fgam._atomic import atomic_write_text
from fgam._progress import progress
from fgam.localizer import Localizer, Result
from fgam.matcher import locate
from fgam.safeguards import overexposed_labels

__all__ = [
    "ImageScore",
    "Row",
    "match_points",
    "score_rows",
    "template_peaks",
    "evaluate",
    "evaluate_command",
    "format_table",
]


@dataclass
class ImageScore:
    """The outcome of one model on one image."""

    tp: int
    fp: int
    fn: int
    errors: list[float]
    time_ms: float
    overexposed: int = 0
    fn_overexposed: int = 0

    @property
    def all_correct(self) -> bool:
        """Every labelled point found and no false positive."""
        return self.fn == 0 and self.fp == 0


@dataclass
class Row:
    """One row of table I."""

    model: str
    tp: int
    fp: int
    fn: int
    precision: float
    recall: float
    mean_error_px: float
    max_error_px: float
    images_all_correct: float
    time_ms_median: float
    n_images: int
    failures: list[str] = field(default_factory=list)
    overexposed_labels: int = 0
    fn_overexposed: int = 0


def match_points(
    predictions: np.ndarray, labels: np.ndarray, tol: float
) -> tuple[list[tuple[int, int, float]], list[int], list[int]]:
    """Match predictions to labels one-to-one within `tol` px, nearest pairs first.

    Returns
    -------
    pairs : list of (i_prediction, j_label, distance)
        The true positives.
    false_positives : list of int
        Predictions with no label within `tol` (or whose label was taken by a nearer one).
    false_negatives : list of int
        Labels with no prediction.

    Notes
    -----
    A misplaced prediction counts as one FP and one FN; several wrong predictions for one
    label count several FPs and one FN, as in section V-C of the paper.
    """
    predictions = np.asarray(predictions, dtype=np.float64).reshape(-1, 2)
    labels = np.asarray(labels, dtype=np.float64).reshape(-1, 2)
    if len(predictions) and len(labels):
        d = np.hypot(*(predictions[:, None, :] - labels[None, :, :]).transpose(2, 0, 1))
        cand = sorted((float(d[i, j]), i, j) for i, j in zip(*np.nonzero(d <= tol), strict=True))
    else:
        cand = []
    used_p: set[int] = set()
    used_l: set[int] = set()
    pairs = []
    for dist, i, j in cand:
        if i in used_p or j in used_l:
            continue
        used_p.add(i)
        used_l.add(j)
        pairs.append((int(i), int(j), dist))
    fps = [i for i in range(len(predictions)) if i not in used_p]
    fns = [j for j in range(len(labels)) if j not in used_l]
    return pairs, fps, fns


def score_image(
    predictions: np.ndarray,
    labels: np.ndarray,
    tol: float,
    time_ms: float,
    overexposed: np.ndarray | None = None,
) -> ImageScore:
    """TP, FP, FN and the TP errors of one image.

    `overexposed` marks the labels under an overexposed patch (see
    :func:`fgam.safeguards.overexposed_labels`), to count how many misses fall on them.
    """
    pairs, fps, fns = match_points(predictions, labels, tol)
    over = np.zeros(len(labels), bool) if overexposed is None else np.asarray(overexposed, bool)
    return ImageScore(
        len(pairs),
        len(fps),
        len(fns),
        [d for _, _, d in pairs],
        time_ms,
        overexposed=int(over.sum()),
        fn_overexposed=int(sum(over[j] for j in fns)),
    )


def score_rows(name: str, scores: Sequence[ImageScore], names: Sequence[str]) -> Row:
    """Aggregate per-image scores into a table row."""
    tp = sum(s.tp for s in scores)
    fp = sum(s.fp for s in scores)
    fn = sum(s.fn for s in scores)
    errors = [e for s in scores for e in s.errors]
    return Row(
        model=name,
        tp=tp,
        fp=fp,
        fn=fn,
        precision=tp / (tp + fp) if tp + fp else 0.0,
        recall=tp / (tp + fn) if tp + fn else 0.0,
        mean_error_px=float(np.mean(errors)) if errors else float("nan"),
        max_error_px=float(np.max(errors)) if errors else float("nan"),
        images_all_correct=float(np.mean([s.all_correct for s in scores])) if scores else 0.0,
        time_ms_median=float(np.median([s.time_ms for s in scores])) if scores else float("nan"),
        n_images=len(scores),
        failures=[n for n, s in zip(names, scores, strict=True) if not s.all_correct],
        overexposed_labels=sum(s.overexposed for s in scores),
        fn_overexposed=sum(s.fn_overexposed for s in scores),
    )


def template_peaks(
    gray: np.ndarray, templates: Sequence[np.ndarray], k: int, pool: int = 2
) -> np.ndarray:
    """The template-matching-only reference: the k best NCC peaks over the whole image.

    For each template, the whole-image NCC map (OpenCV) is average-pooled over
    ``pool x pool``; peaks are taken best first across templates, each suppressing the
    others within the smaller template side; each is then refined to sub-pixel precision
    with :func:`fgam.matcher.locate` in a window around it.

    Returns
    -------
    ndarray, shape (k', 2)
        ``(x, y)`` of up to `k` peaks, best first.
    """
    candidates = []
    radius = min(min(t.shape) for t in templates)
    for t in templates:
        th, tw = t.shape
        if th > gray.shape[0] or tw > gray.shape[1]:
            continue
        ncc = cv2.matchTemplate(gray, t, cv2.TM_CCOEFF_NORMED)
        if pool > 1:
            ncc = cv2.boxFilter(
                ncc,
                -1,
                (pool, pool),
                anchor=(0, 0),
                normalize=True,
                borderType=cv2.BORDER_REPLICATE,
            )[: 1 - pool, : 1 - pool]
        shift = (pool - 1) / 2
        work = ncc.copy()
        for _ in range(k):
            _, best, _, (j, i) = cv2.minMaxLoc(work)
            if not np.isfinite(best) or best <= -1.0:
                break
            candidates.append((float(best), j + shift + (tw - 1) / 2, i + shift + (th - 1) / 2))
            work[max(i - radius, 0) : i + radius + 1, max(j - radius, 0) : j + radius + 1] = -2.0
    candidates.sort(reverse=True)
    chosen: list[tuple[float, float]] = []
    for _, x, y in candidates:
        if all(np.hypot(x - cx, y - cy) >= radius for cx, cy in chosen):
            chosen.append((x, y))
        if len(chosen) == k:
            break
    if not chosen:
        return np.zeros((0, 2))
    big = max(max(t.shape) for t in templates)
    half = big // 2 + 3
    windows = np.array([[x - half, y - half, x + half + 1, y + half + 1] for x, y in chosen])
    res = locate(gray, list(templates), np.round(windows), pool=pool, subpixel=True)
    pts = np.where(np.isfinite(res.points), res.points, np.asarray(chosen))
    return pts


def _timed(fn: Callable[..., np.ndarray], *args: object) -> tuple[np.ndarray, float]:
    t0 = time.perf_counter()
    out = fn(*args)
    return out, (time.perf_counter() - t0) * 1000.0


def _box_centres(model: Localizer, gray: np.ndarray) -> np.ndarray:
    return np.array([r.center for r in model.detect(gray)]).reshape(-1, 2)


def evaluate(
    dataset,
    localizer: Localizer,
    tol: float = 7.0,
    baseline: Localizer | None = None,
    references: bool = True,
    report: str | Path | None = None,
    show_progress: bool = True,
) -> list[Row]:
    """Score FGAM and the reference models of table I on a labelled test set.

    Parameters
    ----------
    dataset : fgam.dataset.Dataset
        Test images with their labelled points.
    localizer : Localizer
        The FGAM model; its detector alone gives the "modified Tiny-YOLOv3" row (box
        centres) and its templates the "template matching" row.
    tol : float
        Largest distance in px of a correct point (7 px = 1 mm in the paper).
    baseline : Localizer, optional
        A model trained with ``--arch yolov3-tiny``: its box centres give the
        "original Tiny-YOLOv3" row.
    references : bool
        Also score the reference rows (else FGAM alone).
    report : path, optional
        Directory for ``table.md``, ``table.json`` and an overlay PNG of every FGAM failure.

    Returns
    -------
    list of Row
        Reference rows first, FGAM last.
    """
    models: dict[str, list[ImageScore]] = {}
    names: list[str] = []
    fgam_results: list[Result] = []
    k = localizer.k
    for rec in progress(dataset.images, desc="evaluate", enabled=show_progress):
        gray = dataset.read(rec)
        labels = np.array([a.point for a in rec.annotations], dtype=np.float64).reshape(-1, 2)
        names.append(rec.file_name)
        over = overexposed_labels(gray, labels, localizer.templates, localizer.config.safeguards)
        result = localizer.localize(gray)
        fgam_results.append(result)
        preds = np.array([(p.x, p.y) for p in result.points]).reshape(-1, 2)
        models.setdefault("FGAM", []).append(
            score_image(preds, labels, tol, result.timings_ms["total"], over)
        )
        if not references:
            continue
        pts, ms = _timed(template_peaks, gray, localizer.templates, k, localizer.config.pool)
        models.setdefault("Template matching (ITMM) alone", []).append(
            score_image(pts, labels, tol, ms, over)
        )
        if baseline is not None:
            pts, ms = _timed(_box_centres, baseline, gray)
            models.setdefault("Original Tiny-YOLOv3 (box centre)", []).append(
                score_image(pts, labels, tol, ms, over)
            )
        pts, ms = _timed(_box_centres, localizer, gray)
        models.setdefault("Modified Tiny-YOLOv3 (box centre)", []).append(
            score_image(pts, labels, tol, ms, over)
        )
    order = [
        "Template matching (ITMM) alone",
        "Original Tiny-YOLOv3 (box centre)",
        "Modified Tiny-YOLOv3 (box centre)",
        "FGAM",
    ]
    rows = [score_rows(m, models[m], names) for m in order if m in models]
    if report is not None:
        _write_report(Path(report), rows, dataset, fgam_results, tol)
    return rows


def format_table(rows: Sequence[Row], tol: float = 7.0) -> str:
    """The rows as a Markdown table."""
    head = (
        "| Model | TP | FP | FN | Precision | Recall | Mean error (px) | Max error (px) "
        "| Images all correct | Time (ms, median) |\n"
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|\n"
    )
    body = "".join(
        f"| {r.model} | {r.tp} | {r.fp} | {r.fn} | {r.precision:.3f} | {r.recall:.3f} "
        f"| {r.mean_error_px:.2f} | {r.max_error_px:.2f} | {r.images_all_correct:.3f} "
        f"| {r.time_ms_median:.1f} |\n"
        for r in rows
    )
    n = rows[0].n_images if rows else 0
    foot = f"\n{n} images, a point is correct within {tol:g} px.\n"
    fgam = next((r for r in rows if r.model == "FGAM"), None)
    if fgam is not None and fgam.overexposed_labels:
        foot += (
            f"{fgam.overexposed_labels} of {fgam.tp + fgam.fn} labelled points lie under an "
            "overexposed patch, where the safeguards must give an alarm; "
            f"{fgam.fn_overexposed} of FGAM's {fgam.fn} misses are among them.\n"
        )
    return head + body + foot


def _write_report(root: Path, rows, dataset, results: list[Result], tol: float) -> None:
    from fgam.draw import write_overlay

    root.mkdir(parents=True, exist_ok=True)
    atomic_write_text(root / "table.md", format_table(rows, tol))
    atomic_write_text(root / "table.json", json.dumps([asdict(r) for r in rows], indent=2) + "\n")
    fgam_row = rows[-1]
    failed = set(fgam_row.failures)
    fail_dir = root / "failures"
    for rec, result in zip(dataset.images, results, strict=True):
        if rec.file_name in failed:
            labels = [a.point for a in rec.annotations]
            name = Path(rec.file_name).stem + ".png"
            write_overlay(fail_dir / name, dataset.read(rec), result, labels)


def evaluate_command(args: argparse.Namespace) -> int:
    """``fgam evaluate``: print table I for a test set."""
    from fgam.dataset import load_coco

    dataset = load_coco(args.data)
    localizer = Localizer.load(args.model)
    baseline = Localizer.load(args.baseline) if args.baseline else None
    rows = evaluate(
        dataset,
        localizer,
        tol=args.tol,
        baseline=baseline,
        references=not args.no_references,
        report=args.report,
    )
    if args.json:
        print(json.dumps([asdict(r) for r in rows], indent=2))
    else:
        print(format_table(rows, args.tol), end="")
        if args.report:
            print(f"report written to {args.report}")
    return 0
