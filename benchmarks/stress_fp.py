"""Wrong points on unseen scenes: FP per 1,000 points with its 95 % upper bound, by family and look.

Usage::

    python benchmarks/stress_fp.py [--model DIR | --train] [--family shelf plate]
                                   [--look standard harsh] [--n 1500] [--seed 1000]
                                   [--workers 2] [--tol 7] [--scale 1] [--size HxW]
                                   [--report DIR] [--json]

Renders ``--n`` scenes per family and look with :func:`fgam.synth.render_scene` (seeds
``(--seed, 0 .. n-1)``, in memory, never written to disk), localizes each with
:class:`fgam.Localizer` and matches the points of ``Result.points`` to the labels one-to-one
within ``--tol`` px (:func:`fgam.evaluate.match_points`). A point that matches no label is
a false positive (FP), whether its result is ok or carries an alarm: ``Result.points`` are
the points that passed every safeguard, so an integrator may weld them. With ``--scale``,
each scene and its labels are first resized as a camera that many times as fine would
see them (:func:`fgam.synth.as_camera`), for a model trained on such a camera's images.
With ``--size``, the scenes are rendered at that image size instead of the camera's
1024 x 1280 (a wider or narrower field of view at the same scale).

Printed per family and look: TP, FP, FN, FP per 1,000 labelled points with its one-sided 95 %
upper bound (exact binomial, Clopper-Pearson: with 0 FP about 3,000 / points), recall, the
mean error of the TPs, the FPs in ok and in alarmed results, the share of ok results, and
the rendering and localizing time per scene (each worker's own clock, summed over workers).
Then how close the wrong candidates came: every candidate the accept rule judged
(:meth:`fgam.Localizer.inspect`, in the pass that localizes) with no label within
``--tol`` px is counted, and the highest logit among them is given with its distance
below the rule's threshold (a candidate above it would be a wrong point if the
safeguards' other checks let it pass); and the same for those the other safeguards let
past (``JudgedCandidate.checks`` empty: the NCC floor, which a rule weighing NCC at zero
leans on, the check under glare, the overexposure check). A candidate of an ROI
below the detector's confidence must clear the threshold by a margin more
(:func:`fgam.verify.fill_margin`), so the closest wrong candidate to the threshold of its own
ROI (``JudgedCandidate.threshold``) is given too, of all and of those let past. The misses
are counted by the stage that lost them (:mod:`fgam.misses`) and by the clipped share of the
tip's patch (a tip over 80 % clipped must be an alarm), and the recall of each of those
classes is given over the labelled tips it holds; ``summary.json`` lists each miss, with the
candidate that tells how (:func:`fgam.evaluate.miss_records`).

``--train`` renders ``--train-n`` (100) scenes of ``--train-family`` with seed
``--train-seed`` into ``--workdir`` and trains a model there with plain ``fgam train``
(about 6 minutes on 2 cores); the test seeds must differ from the training seed.

With ``--report DIR`` every wrong point gets ``DIR/gallery/<family>-<look>-<index>-<j>.png``
(the overlay of :func:`fgam.draw.draw_result` cropped around it: yellow circles are labels,
green the accepted points), and ``DIR/summary.json`` holds every figure; both are written
atomically. ``--json`` prints the summary instead of the table.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import textwrap
import time
from collections.abc import Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass, field
from pathlib import Path

import cv2
import numpy as np

from fgam._atomic import atomic_write_bytes, atomic_write_text
from fgam._progress import progress
from fgam.cli import size_arg
from fgam.draw import draw_result
from fgam.evaluate import (
    EXPOSURE_CLASSES,
    exposure_class,
    format_stopped,
    match_points,
    miss_records,
    stopped_candidates,
    threshold_gap,
    wrong_candidates,
)
from fgam.localizer import Localizer
from fgam.misses import count_causes, format_causes, miss_causes
from fgam.modeldir import default_model_dir, load_model_dir
from fgam.safeguards import clipped_shares
from fgam.synth import (
    FAMILIES,
    IMAGE_SIZE,
    LOOKS,
    as_camera,
    render_scene,
    scene_rng,
    write_synthetic_dataset,
)

_CROP = 320


def fp_upper_bound(fp: int, n: int, confidence: float = 0.95) -> float:
    """One-sided exact (Clopper-Pearson) upper bound on a rate from `fp` events in `n` trials.

    The `p` at which seeing at most `fp` events has probability ``1 - confidence``; with
    ``fp = 0`` that is ``1 - (1 - confidence) ** (1 / n)``, about ``3 / n``.
    """
    if n < 1 or not 0 <= fp <= n:
        raise ValueError(f"need 0 <= fp <= n and n >= 1, got fp={fp}, n={n}")
    if fp == n:
        return 1.0
    alpha = 1.0 - confidence

    def cdf(p: float) -> float:  # P(X <= fp) for X ~ Binomial(n, p)
        logs = [
            math.lgamma(n + 1)
            - math.lgamma(k + 1)
            - math.lgamma(n - k + 1)
            + k * math.log(p)
            + (n - k) * math.log1p(-p)
            for k in range(fp + 1)
        ]
        top = max(logs)
        return math.exp(top) * sum(math.exp(v - top) for v in logs)

    lo, hi = 0.0, 1.0
    for _ in range(100):
        mid = (lo + hi) / 2
        if mid <= 0.0 or cdf(mid) > alpha:
            lo = mid
        else:
            hi = mid
    return hi


@dataclass
class Wrong:
    """One wrong point: where it was, how far from the nearest label, and its result."""

    index: int
    x: float
    y: float
    distance_px: float
    score: float
    confidence: float
    result_ok: bool
    alarm: str | None
    gallery: str | None


@dataclass
class SceneOutcome:
    """What one scene gave, as the workers send it back."""

    index: int
    tp: int
    fp: int
    fn: int
    errors: list[float]
    ok: bool
    render_ms: float
    localize_ms: float
    wrong: list[Wrong] = field(default_factory=list)
    wrong_candidates: int = 0
    top_wrong_logit: float | None = None
    top_wrong_logit_past_checks: float | None = None
    miss_causes: list[str] = field(default_factory=list)
    top_wrong_gap: float | None = None
    top_wrong_gap_past_checks: float | None = None
    missed: list[dict] = field(default_factory=list)
    labels_by_exposure: dict[str, int] = field(default_factory=dict)
    stopped: list[dict] = field(default_factory=list)


@dataclass
class Summary:
    """The figures of one family and look."""

    family: str
    look: str
    scenes: int
    points: int
    tp: int
    fp: int
    fn: int
    fp_per_1000: float
    fp_per_1000_upper95: float
    recall: float
    mean_error_px: float | None
    fp_ok: int
    fp_alarmed: int
    ok_share: float
    render_ms_per_scene: float
    localize_ms_per_scene: float
    wall_s: float
    wrong: list[Wrong]
    wrong_candidates: int = 0
    top_wrong_logit: float | None = None
    top_wrong_logit_past_checks: float | None = None
    """Among the wrong candidates the safeguards besides the rule let past."""
    threshold: float | None = None
    top_wrong_gap: float | None = None
    """The highest logit of a wrong candidate less the threshold of its own ROI (a fill
    ROI's margin included): above 0, the rule alone would have accepted it."""
    top_wrong_gap_past_checks: float | None = None
    """The same among those the safeguards besides the rule let past."""
    misses: dict[str, int] = field(default_factory=dict)
    """The misses by the stage that lost them (:func:`fgam.misses.count_causes`)."""
    misses_by_exposure: dict[str, int] = field(default_factory=dict)
    """The misses by the clipped share of the tip's patch
    (:data:`fgam.evaluate.EXPOSURE_CLASSES`; over 80 % must be alarms)."""
    missed: list[dict] = field(default_factory=list)
    """Every miss: its scene, :func:`fgam.evaluate.miss_records`' fields."""
    labels_by_exposure: dict[str, int] = field(default_factory=dict)
    """The labelled tips by the clipped share of their patch, as `misses_by_exposure`."""
    stopped: list[dict] = field(default_factory=list)
    """Every wrong candidate the rule alone would accept (its logit above its own ROI's
    threshold): its scene, point, distance to the nearest label (px), gap and the other
    safeguards' checks that turned it down."""


# One localizer per worker process, loaded by the pool's initializer.
_WORKER: dict[str, object] = {}


def _init_worker(model: str | None, threads: int) -> None:
    _WORKER["localizer"] = Localizer.load(model, threads=threads)


def _gallery_png(gray, result, labels, x: float, y: float, caption: str) -> bytes:
    """The overlay cropped around ``(x, y)``, with `caption` (and the alarm) under it."""
    img = draw_result(gray, result, labels)
    h, w = gray.shape[:2]
    x0 = int(min(max(round(x) - _CROP // 2, 0), max(w - _CROP, 0)))
    y0 = int(min(max(round(y) - _CROP // 2, 0), max(h - _CROP, 0)))
    crop = img[y0 : y0 + _CROP, x0 : x0 + _CROP]
    state = "ok" if result.ok else f"alarm: {result.alarm}"
    lines = [caption] + textwrap.wrap(state, 52)[:4]
    strip = np.zeros((16 * len(lines) + 6, crop.shape[1], 3), np.uint8)
    for i, line in enumerate(lines):
        cv2.putText(
            strip, line, (4, 16 * i + 14), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (255, 255, 255), 1
        )
    crop = np.vstack([crop, strip])
    ok, buf = cv2.imencode(".png", crop)
    if not ok:
        raise OSError("could not encode a gallery image")
    return buf.tobytes()


def _run_scene(
    job: tuple[str, str, float | None, int, int, float, str | None, float, tuple[int, int]],
) -> SceneOutcome:
    """Render scene `(seed, index)`, localize it, score it; draw each wrong point."""
    family, look, glare, seed, index, tol, gallery, scale, size = job
    localizer = _WORKER["localizer"]
    t0 = time.perf_counter()
    scene = render_scene(scene_rng(seed, index), size, family=family, look=look, glare=glare)
    image = scene.image
    labels = np.array([lab.point for lab in scene.labels])
    if scale != 1.0:
        image, labels, _ = as_camera(image, labels, scale)
    t1 = time.perf_counter()
    result, judged = localizer.inspect(image)
    t2 = time.perf_counter()
    wrong_judged = wrong_candidates(judged, labels, tol)
    wrong_logits = [c.logit for c in wrong_judged]
    past_checks = [c.logit for c in wrong_judged if c.checks == ()]
    own = [c for c in wrong_judged if c.threshold is not None]
    gaps = [c.logit - c.threshold for c in own]
    gaps_past = [c.logit - c.threshold for c in own if c.checks == ()]
    stopped = [{"scene": index, **c} for c in stopped_candidates(judged, labels, tol)]
    points = np.array([(p.x, p.y) for p in result.points]).reshape(-1, 2)
    pairs, fps, fns = match_points(points, labels, tol)
    threshold = None if localizer.verifier is None else localizer.verifier.threshold
    causes = miss_causes(result, judged, labels, fns, tol, threshold)
    level = localizer.config.safeguards.saturation_level
    clipped = clipped_shares(image, labels, localizer.templates, level)
    records = miss_records(result, judged, labels, fns, clipped, causes, tol)
    missed = [{"scene": index, **m} for m in records]
    wrong = []
    for j in fps:
        p = result.points[j]
        dist = float(np.min(np.hypot(*(labels - points[j]).T)))
        path = None
        if gallery is not None:
            name = f"{family}-{look}-{index:05d}-{j}.png"
            caption = f"{family}/{look} seed {seed} scene {index}: {dist:.1f} px off"
            png = _gallery_png(image, result, [tuple(v) for v in labels], p.x, p.y, caption)
            atomic_write_bytes(Path(gallery) / name, png)
            path = f"gallery/{name}"
        wrong.append(
            Wrong(index, p.x, p.y, dist, p.score, p.confidence, result.ok, result.alarm, path)
        )
    return SceneOutcome(
        index,
        len(pairs),
        len(fps),
        len(fns),
        [d for _, _, d in pairs],
        result.ok,
        (t1 - t0) * 1000,
        (t2 - t1) * 1000,
        wrong,
        len(wrong_logits),
        max(wrong_logits, default=None),
        max(past_checks, default=None),
        causes,
        max(gaps, default=None),
        max(gaps_past, default=None),
        missed,
        _by_exposure(clipped),
        stopped,
    )


def _outcomes(
    jobs: list[tuple], model: str | None, workers: int, threads: int, desc: str
) -> Iterator[SceneOutcome]:
    if workers <= 1:
        _init_worker(model, threads)
        for job in progress(jobs, desc=desc, enabled=True):
            yield _run_scene(job)
        return
    with ProcessPoolExecutor(workers, initializer=_init_worker, initargs=(model, threads)) as ex:
        yield from progress(
            ex.map(_run_scene, jobs, chunksize=4),
            desc=desc,
            total=len(jobs),
            enabled=True,
        )


def summarize(
    family: str,
    look: str,
    outcomes: Sequence[SceneOutcome],
    wall_s: float,
    threshold: float | None = None,
) -> Summary:
    """Aggregate scene outcomes into the figures of one family and look."""
    tp = sum(o.tp for o in outcomes)
    fp = sum(o.fp for o in outcomes)
    fn = sum(o.fn for o in outcomes)
    points = tp + fn
    errors = [e for o in outcomes for e in o.errors]
    wrong = [w for o in outcomes for w in o.wrong]
    n = len(outcomes)
    top = [o.top_wrong_logit for o in outcomes if o.top_wrong_logit is not None]
    top_past = [
        o.top_wrong_logit_past_checks for o in outcomes if o.top_wrong_logit_past_checks is not None
    ]
    gaps = [o.top_wrong_gap for o in outcomes if o.top_wrong_gap is not None]
    gaps_past = [
        o.top_wrong_gap_past_checks for o in outcomes if o.top_wrong_gap_past_checks is not None
    ]
    return Summary(
        family=family,
        look=look,
        scenes=n,
        points=points,
        tp=tp,
        fp=fp,
        fn=fn,
        fp_per_1000=1000.0 * fp / points if points else float("nan"),
        fp_per_1000_upper95=1000.0 * fp_upper_bound(min(fp, points), points) if points else 1e3,
        recall=tp / points if points else float("nan"),
        mean_error_px=float(np.mean(errors)) if errors else None,
        fp_ok=sum(1 for w in wrong if w.result_ok),
        fp_alarmed=sum(1 for w in wrong if not w.result_ok),
        ok_share=sum(o.ok for o in outcomes) / n if n else float("nan"),
        render_ms_per_scene=float(np.mean([o.render_ms for o in outcomes])) if n else 0.0,
        localize_ms_per_scene=float(np.mean([o.localize_ms for o in outcomes])) if n else 0.0,
        wall_s=wall_s,
        wrong=wrong,
        wrong_candidates=sum(o.wrong_candidates for o in outcomes),
        top_wrong_logit=max(top, default=None),
        top_wrong_logit_past_checks=max(top_past, default=None),
        threshold=threshold,
        top_wrong_gap=max(gaps, default=None),
        top_wrong_gap_past_checks=max(gaps_past, default=None),
        misses=count_causes(c for o in outcomes for c in o.miss_causes),
        misses_by_exposure=_by_exposure(m["clipped"] for o in outcomes for m in o.missed),
        missed=[m for o in outcomes for m in o.missed],
        labels_by_exposure={
            name: sum(o.labels_by_exposure.get(name, 0) for o in outcomes)
            for name, _, _ in EXPOSURE_CLASSES
        },
        stopped=[c for o in outcomes for c in o.stopped],
    )


def _by_exposure(shares) -> dict[str, int]:
    """How many of the clipped `shares` fall in each exposure class (all named)."""
    counts = dict.fromkeys((name for name, _, _ in EXPOSURE_CLASSES), 0)
    for share in shares:
        counts[EXPOSURE_CLASSES[exposure_class(share)][0]] += 1
    return counts


def _gap(gap: float) -> str:
    """A logit's distance to its threshold in words (`gap` = logit - threshold)."""
    return threshold_gap(gap, 0.0, above="ABOVE")


def format_table(rows: Sequence[Summary], tol: float) -> str:
    """The summaries as a plain-text table."""
    head = (
        f"{'family':<7} {'look':<9} {'scenes':>6} {'TP':>6} {'FP':>4} {'FN':>5} "
        f"{'FP/1k':>6} {'<=95%':>6} {'recall':>7} {'err px':>6} {'FP ok':>5} "
        f"{'FP alarm':>8} {'ok':>6} {'render':>7} {'localize':>8}"
    )
    lines = [f"FP: a point of Result.points with no label within {tol:g} px", head]
    for r in rows:
        err = f"{r.mean_error_px:.2f}" if r.mean_error_px is not None else "-"
        lines.append(
            f"{r.family:<7} {r.look:<9} {r.scenes:>6} {r.tp:>6} {r.fp:>4} {r.fn:>5} "
            f"{r.fp_per_1000:>6.2f} {r.fp_per_1000_upper95:>6.2f} {r.recall:>7.4f} {err:>6} "
            f"{r.fp_ok:>5} {r.fp_alarmed:>8} {r.ok_share:>6.3f} "
            f"{r.render_ms_per_scene:>5.0f}ms {r.localize_ms_per_scene:>6.0f}ms"
        )
    for r in rows:
        if r.top_wrong_logit is not None and r.threshold is not None:
            side = threshold_gap(r.top_wrong_logit, r.threshold, above="ABOVE")
            line = (
                f"  {r.family}/{r.look}: {r.wrong_candidates} wrong candidates judged, the "
                f"highest at logit {r.top_wrong_logit:.2f}, {side} the threshold {r.threshold:.2f}"
            )
            if r.top_wrong_logit_past_checks is None:
                line += "; the other safeguards turn every one down"
            elif r.top_wrong_logit_past_checks == r.top_wrong_logit:
                line += "; the other safeguards let it past"
            else:
                side = threshold_gap(r.top_wrong_logit_past_checks, r.threshold, above="ABOVE")
                line += (
                    f"; of those the other safeguards let past, the highest at "
                    f"{r.top_wrong_logit_past_checks:.2f}, {side}"
                )
            lines.append(line)
            if r.top_wrong_gap is not None:
                line = (
                    f"  {r.family}/{r.look}: against the threshold of its own ROI (a fill ROI's "
                    f"margin included), the closest at {_gap(r.top_wrong_gap)}"
                )
                if r.top_wrong_gap_past_checks is not None:
                    line += f"; past the other safeguards {_gap(r.top_wrong_gap_past_checks)}"
                lines.append(line)
        else:
            lines.append(f"  {r.family}/{r.look}: {r.wrong_candidates} wrong candidates judged")
    for r in rows:
        if r.stopped:
            lines.append(
                f"  {r.family}/{r.look}: {len(r.stopped)} wrong candidate(s) the rule alone "
                f"would accept: {format_stopped(r.stopped)}"
            )
    for r in rows:
        if r.fn:
            lines.append(f"  {r.family}/{r.look}: {r.fn} misses: {format_causes(r.misses)}")
            if any(r.misses_by_exposure.values()):
                shares = ", ".join(f"{n} {k}" for k, n in r.misses_by_exposure.items() if n)
                lines.append(f"  {r.family}/{r.look}: misses by the tip's clipped share: {shares}")
                by_class: dict[str, list[str]] = {}
                for m in r.missed:
                    name = EXPOSURE_CLASSES[exposure_class(m["clipped"])][0]
                    by_class.setdefault(name, []).append(m["cause"])
                for name in r.misses_by_exposure:  # in the classes' order
                    if name in by_class:
                        causes = format_causes(count_causes(by_class[name]))
                        lines.append(f"    {name} clipped: {causes}")
    for r in rows:
        if any(r.labels_by_exposure.values()):
            found = []
            for k, n in r.labels_by_exposure.items():
                if n:
                    got = n - r.misses_by_exposure.get(k, 0)
                    found.append(f"{k} {got:,} of {n:,} ({got / n:.3f})")
            lines.append(
                f"  {r.family}/{r.look}: recall by the tip's clipped share: " + ", ".join(found)
            )
    for r in rows:
        for w in r.wrong:
            state = "ok" if w.result_ok else f"alarm: {w.alarm}"
            lines.append(
                f"  wrong {r.family}/{r.look} scene {w.index}: ({w.x:.1f}, {w.y:.1f}) "
                f"{w.distance_px:.1f} px from a label, ncc {w.score:.3f}, "
                f"conf {w.confidence:.3f}, {state}" + (f" -> {w.gallery}" if w.gallery else "")
            )
    return "\n".join(lines)


def train_model(
    family: str, seed: int, n: int, workdir: Path, look: str = "standard"
) -> tuple[Path, dict]:
    """Render `n` training scenes of `family` and train on them with plain ``fgam train``."""
    data = workdir / f"train-{family}-{look}-seed{seed}"
    model = workdir / f"model-{family}-{look}-seed{seed}"
    ann = write_synthetic_dataset(data, n, seed, family=family, look=look, show_progress=True)
    cmd = [sys.executable, "-m", "fgam.cli", "train", "--data", str(ann), "--out", str(model)]
    print(" ".join(cmd), file=sys.stderr)
    subprocess.run(cmd, check=True)
    return model, {"family": family, "look": look, "seed": seed, "n": n, "data": str(ann)}


def run(args: argparse.Namespace) -> dict:
    """Localize the scenes of every family and look asked for; return the summary."""
    trained = None
    model = str(args.model) if args.model else None
    if args.train:
        family = args.train_family or args.family[0]
        path, trained = train_model(family, args.train_seed, args.train_n, Path(args.workdir))
        model = str(path)
    gallery = None
    if args.report:
        gallery = str(Path(args.report) / "gallery")
        os.makedirs(gallery, exist_ok=True)
    verifier = load_model_dir(model or default_model_dir()).verifier  # files only, no session
    threshold = None if verifier is None else float(verifier.threshold)
    rows = []
    for family in args.family:
        for look in args.look:
            jobs = [
                (family, look, args.glare, args.seed, i, args.tol, gallery, args.scale, args.size)
                for i in range(args.n)
            ]
            t0 = time.perf_counter()
            outcomes = list(
                _outcomes(jobs, model, args.workers, args.threads, desc=f"{family}/{look}")
            )
            rows.append(summarize(family, look, outcomes, time.perf_counter() - t0, threshold))
    summary = {
        "model": model or "bundled",
        "trained": trained,
        "seed": args.seed,
        "n": args.n,
        "tol_px": args.tol,
        "glare": args.glare,
        "scale": args.scale,
        "size": list(args.size),
        "workers": args.workers,
        "results": [asdict(r) for r in rows],
    }
    if args.report:
        atomic_write_text(Path(args.report) / "summary.json", json.dumps(summary, indent=2))
    if args.json:
        print(json.dumps(summary, indent=2))
    else:
        print(format_table(rows, args.tol))
        total = sum(r.wall_s for r in rows)
        print(
            f"wall {total:.1f} s for {sum(r.scenes for r in rows)} scenes, {args.workers} worker(s)"
        )
    return summary


def build_parser() -> argparse.ArgumentParser:
    """The script's arguments."""
    p = argparse.ArgumentParser(
        prog="stress_fp.py", description=__doc__.split("\n\n")[0] if __doc__ else None
    )
    src = p.add_mutually_exclusive_group()
    src.add_argument("--model", type=Path, help="model directory (default: the bundled model)")
    src.add_argument("--train", action="store_true", help="train a model with fgam train first")
    p.add_argument("--family", nargs="+", choices=FAMILIES, default=list(FAMILIES))
    p.add_argument("--look", nargs="+", choices=LOOKS, default=list(LOOKS))
    p.add_argument("--n", type=int, default=1500, help="scenes per family and look")
    p.add_argument("--seed", type=int, default=1000, help="seed of the test scenes")
    p.add_argument("--glare", type=float, help="share of scenes with glare (default: the look's)")
    p.add_argument("--tol", type=float, default=7.0, help="tolerance in px (default 7)")
    p.add_argument(
        "--scale",
        type=float,
        default=1.0,
        help="resize each scene by this factor, as a finer or coarser camera sees it "
        "(fgam.synth.as_camera; default 1)",
    )
    p.add_argument(
        "--size",
        type=size_arg,
        default=IMAGE_SIZE,
        metavar="HxW",
        help="image size to render the scenes at (default 1024x1280, the camera's)",
    )
    p.add_argument("--workers", type=int, default=1, choices=(1, 2, 3, 4))
    p.add_argument("--threads", type=int, default=1, help="onnxruntime threads per worker")
    p.add_argument("--report", type=Path, help="directory for summary.json and the gallery")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.add_argument("--train-family", choices=FAMILIES, help="default: the first --family")
    p.add_argument("--train-seed", type=int, default=0)
    p.add_argument("--train-n", type=int, default=100)
    p.add_argument("--workdir", type=Path, default=Path("runs/stress"), help="for --train")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.n < 1 or args.seed < 0 or args.tol <= 0 or args.threads < 1 or args.train_n < 1:
        parser.error("need --n >= 1, --seed >= 0, --tol > 0, --threads >= 1, --train-n >= 1")
    if args.glare is not None and not 0.0 <= args.glare <= 1.0:
        parser.error("--glare must be from 0 to 1")
    if not 0.1 <= args.scale <= 4.0:
        parser.error("--scale must be from 0.1 to 4")
    if min(args.size) < 400:
        parser.error(f"--size must be at least 400x400, got {args.size[0]}x{args.size[1]}")
    if args.train and args.seed == args.train_seed:
        parser.error("--seed must differ from --train-seed: test on scenes not trained on")
    run(args)
    return 0


if __name__ == "__main__":
    sys.exit(main())
