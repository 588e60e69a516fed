"""Benchmark of fgam.matcher against the plain OpenCV pipeline (prints figures; not a test).

The bundled model's templates (8 orientations, 40 x 30 and 30 x 40) on 2 ROIs of 100 x 100 of
a 1024 x 1280 textured uint8 image, median over N calls:

(a) ``fgam.matcher.locate`` with 2x2 pooling and sub-pixel refinement (all templates, both
    ROIs, one call), on each kernel path asked for;
(b) the OpenCV pipeline in Python: per ROI and template ``cv2.matchTemplate`` ->
    ``cv2.blur`` 2x2 -> ``cv2.minMaxLoc``, keeping the best;
(c) ``fgam.matcher.match_template`` alone against ``cv2.matchTemplate`` alone, one ROI and
    one 40 x 30 template;
(d) (a) with ``mask_level=250`` (masked NCC), on the same ROIs (no pixel clipped: the fast
    path) and on a copy of the image with a saturated disc of radius 25 in each ROI;
(e) (a) with ``preselect=1`` and ``preselect=2``: a half-resolution pass keeps the best one or
    two of the 8 templates per ROI for the full match (against the same OpenCV pipeline of all
    8 templates).

``--agreement N`` adds what the preselection costs in accuracy: on N synthetic ROIs of the
bench's kind, each holding one of the 8 templates pasted at a random place (turned by up to
15 degrees either way, contrast x0.7..1.3, offset -20..20, Gaussian noise of sigma 10), how
often ``preselect=1`` and ``2`` return the full match's template and point, and how often
each returns the pasted template within 1.5 px of its place.

Each is timed warm (back-to-back: the cases take turns, and each turn times the last of
``--burst`` calls in a row); ``--paced-calls`` adds frame-paced figures (one call after a 33 ms
pause, as when a camera delivers frames). The whole measurement is repeated ``--repeat``
times: the figures are the medians of the repeats' medians, with their spread, since a shared
machine is noisy.
Run: ``python benchmarks/bench_matcher.py [--path NAME ...] [--calls N] [--repeat R]
[--burst B] [--paced-calls N] [--agreement N]``.
"""

from __future__ import annotations

import argparse
import platform
import time
from collections.abc import Callable

import cv2
import numpy as np

from fgam.matcher import available_paths, locate, match_template
from fgam.modeldir import default_model_dir, load_model_dir


def median_us(
    cases: dict[str, Callable[[], object]], calls: int, pause_s: float, burst: int = 1
) -> dict:
    """Median wall time of each case in microseconds, `pause_s` of sleep before each call.

    The cases take turns, so that load from other processes hits all alike; each turn makes
    `burst` calls in a row and times the last, so that a warm figure is one of back-to-back
    calls rather than one after another case has run.
    """
    times = {name: np.empty(calls) for name in cases}
    for i in range(calls):
        for name, fn in cases.items():
            for _ in range(burst - 1):
                fn()
            if pause_s:
                time.sleep(pause_s)
            t0 = time.perf_counter()
            fn()
            times[name][i] = time.perf_counter() - t0
    return {name: float(np.median(t) * 1e6) for name, t in times.items()}


def scene(seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """A 1024 x 1280 textured uint8 image and 2 ROIs of 100 x 100."""
    rng = np.random.default_rng(seed)
    img = cv2.GaussianBlur(rng.integers(0, 256, (1024, 1280), dtype=np.uint8), (7, 7), 0)
    rois = np.array([[560, 470, 660, 570], [200, 300, 300, 400]], dtype=np.int64)
    return img, rois


def with_glare(img: np.ndarray, rois: np.ndarray) -> np.ndarray:
    """A copy of `img` with a saturated disc of radius 25 in each ROI."""
    out = img.copy()
    y, x = np.mgrid[0 : img.shape[0], 0 : img.shape[1]]
    for x0, y0, x1, y1 in rois:
        out[(x - (x0 + x1) / 2 - 10) ** 2 + (y - (y0 + y1) / 2) ** 2 < 25**2] = 255
    return out


def opencv_pipeline(img: np.ndarray, templates: list[np.ndarray], rois: np.ndarray) -> list:
    """Best pooled peak per ROI over all templates, with OpenCV calls only."""
    out = []
    for x0, y0, x1, y1 in rois:
        best = (-2.0, None)
        for t in templates:
            ncc = cv2.matchTemplate(img[y0:y1, x0:x1], t, cv2.TM_CCOEFF_NORMED)
            _, mx, _, loc = cv2.minMaxLoc(cv2.blur(ncc, (2, 2)))
            best = max(best, (mx, loc), key=lambda b: b[0])
        out.append(best)
    return out


def agreement(templates: list[np.ndarray], n: int, path: str | None, seed: int = 1) -> None:
    """Prints how often ``preselect=1`` and ``2`` agree with the full match (same template and
    point) and find the pasted template, on `n` synthetic ROIs of 100 x 100 (see the
    module's docstring)."""
    rng = np.random.default_rng(seed)
    same = {1: 0, 2: 0}
    found = {0: 0, 1: 0, 2: 0}
    for _ in range(n):
        img, _ = scene(int(rng.integers(1 << 30)))
        k = int(rng.integers(len(templates)))
        t = templates[k]
        x0, y0 = 200, 300
        ty, tx = int(rng.integers(0, 100 - t.shape[0])), int(rng.integers(0, 100 - t.shape[1]))
        turn = cv2.getRotationMatrix2D(
            ((t.shape[1] - 1) / 2, (t.shape[0] - 1) / 2), float(rng.uniform(-15, 15)), 1.0
        )
        turned = cv2.warpAffine(t, turn, t.shape[::-1], borderMode=cv2.BORDER_REFLECT)
        gain, offset = rng.uniform(0.7, 1.3), rng.uniform(-20, 20)
        patch = gain * turned.astype(np.float64) + offset + rng.normal(0, 10, t.shape)
        img[y0 + ty : y0 + ty + t.shape[0], x0 + tx : x0 + tx + t.shape[1]] = np.clip(
            patch, 0, 255
        ).astype(np.uint8)
        want = np.array([x0 + tx + (t.shape[1] - 1) / 2, y0 + ty + (t.shape[0] - 1) / 2])
        roi = [[x0, y0, x0 + 100, y0 + 100]]
        res = {m: locate(img, templates, roi, preselect=m, path=path) for m in (0, 1, 2)}
        for m, r in res.items():
            found[m] += int(r.template_index[0] == k and np.hypot(*(r.points[0] - want)) <= 1.5)
            if m:
                same[m] += int(
                    r.template_index[0] == res[0].template_index[0]
                    and np.array_equal(r.points, res[0].points)
                )
    print(f"\npreselect agreement on {n} synthetic ROIs (one turned, noisy template each):")
    print(f"  full match (8 templates) finds the pasted one: {found[0] / n:6.1%}")
    for m in (1, 2):
        print(
            f"  preselect={m}: same template and point as the full match {same[m] / n:6.1%};"
            f" finds the pasted one {found[m] / n:6.1%}"
        )


def cpu_model() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--path",
        action="append",
        choices=available_paths(),
        help="kernel path to time (repeatable; default: every path this CPU has)",
    )
    parser.add_argument("--calls", type=int, default=300, help="calls per figure")
    parser.add_argument("--repeat", type=int, default=5, help="repeats of the measurement")
    parser.add_argument("--burst", type=int, default=3, help="calls in a row per warm turn")
    parser.add_argument(
        "--paced-calls", type=int, default=0, help="calls per paced figure (33 ms each)"
    )
    parser.add_argument(
        "--agreement", type=int, default=0, help="synthetic ROIs for the preselect accuracy"
    )
    args = parser.parse_args()
    paths = args.path or list(reversed(available_paths()))
    img, rois = scene()
    glare = with_glare(img, rois)
    model = load_model_dir(default_model_dir())
    templates = model.templates
    roi = np.ascontiguousarray(img[470:570, 560:660])
    tpl = next(t for t in templates if t.shape == (40, 30))
    print(f"CPU: {cpu_model()}; OpenCV {cv2.__version__}, threads {cv2.getNumThreads()}")
    print(f"kernel paths timed: {', '.join(paths)} (available: {', '.join(available_paths())})")
    shapes = ", ".join(f"{t.shape[0]}x{t.shape[1]}" for t in templates)
    print(f"2 ROIs of 100x100 uint8, {len(templates)} templates ({shapes}); microseconds")
    cases: dict[str, Callable[[], object]] = {
        "(b) OpenCV pipeline": lambda: opencv_pipeline(img, templates, rois),
        "(c) cv2.matchTemplate, 1 ROI": lambda: cv2.matchTemplate(roi, tpl, cv2.TM_CCOEFF_NORMED),
    }
    for p in paths:
        cases[f"(a) locate [{p}]"] = lambda p=p: locate(img, templates, rois, path=p)
        cases[f"(c) match_template [{p}]"] = lambda p=p: match_template(roi, tpl, path=p)
        for n in (1, 2):
            cases[f"(e) locate preselect={n} [{p}]"] = lambda p=p, n=n: locate(
                img, templates, rois, preselect=n, path=p
            )
        cases[f"(d) masked, no clipping [{p}]"] = lambda p=p: locate(
            img, templates, rois, mask_level=250, path=p
        )
        cases[f"(d) masked, clipped disc [{p}]"] = lambda p=p: locate(
            glare, templates, rois, mask_level=250, path=p
        )
    for fn in cases.values():  # warm up
        for _ in range(min(20, args.calls)):
            fn()
    modes = [("warm", args.calls, 0.0, args.burst)]
    if args.paced_calls:
        modes.append(("paced", args.paced_calls, 0.033, 1))
    for mode, calls, pause, burst in modes:
        runs = [median_us(cases, calls, pause, burst) for _ in range(args.repeat)]
        med = {name: float(np.median([r[name] for r in runs])) for name in cases}
        print(f"\n{mode}: median of {args.repeat} repeats x {calls} calls")
        print(f"  {'case':40s} {'median':>9s}   {'min..max of repeats':>21s}")
        for name in cases:
            vals = [r[name] for r in runs]
            print(f"  {name:40s} {med[name]:9.1f}   {min(vals):9.1f}..{max(vals):<9.1f}")
        print("  ratios (OpenCV time / fgam time; per-repeat ratios' median and range):")
        for p in paths:
            ra = [r["(b) OpenCV pipeline"] / r[f"(a) locate [{p}]"] for r in runs]
            rc = [r["(c) cv2.matchTemplate, 1 ROI"] / r[f"(c) match_template [{p}]"] for r in runs]
            rd = [r[f"(d) masked, clipped disc [{p}]"] / r[f"(a) locate [{p}]"] for r in runs]
            re = {
                n: [r["(b) OpenCV pipeline"] / r[f"(e) locate preselect={n} [{p}]"] for r in runs]
                for n in (1, 2)
            }
            print(
                f"    {p:12s} (b)/(a) {np.median(ra):5.2f}x ({min(ra):.2f}..{max(ra):.2f})"
                f"   (c) {np.median(rc):5.2f}x ({min(rc):.2f}..{max(rc):.2f})"
                f"   masked clipped / (a) {np.median(rd):4.2f}"
            )
            print(
                f"    {'':12s} (b)/(e) preselect=1 {np.median(re[1]):5.2f}x"
                f" ({min(re[1]):.2f}..{max(re[1]):.2f})"
                f"   preselect=2 {np.median(re[2]):5.2f}x ({min(re[2]):.2f}..{max(re[2]):.2f})"
            )
    if args.agreement:
        agreement(templates, args.agreement, paths[0])


if __name__ == "__main__":
    main()
