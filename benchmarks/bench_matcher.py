"""Benchmark of fgam.matcher against the plain OpenCV pipeline (prints figures; not a test).

For 2 ROIs of 100 x 100 uint8 and a 40 x 30 (h x w) template, median over N calls:

(a) ``fgam.matcher.locate`` with 2x2 pooling and sub-pixel refinement (both ROIs, one call);
(b) the OpenCV pipeline per ROI in Python: ``cv2.matchTemplate`` -> ``cv2.blur`` 2x2 ->
    ``cv2.minMaxLoc``;
(c) ``fgam.matcher.match_template`` alone against ``cv2.matchTemplate`` alone on one ROI.

Each is timed warm (back-to-back calls) and frame-paced (a 33 ms pause before each call, as
when a camera delivers frames; 1,000 paced calls of 4 cases take about 2.5 minutes).
Run: ``python benchmarks/bench_matcher.py [--calls N] [--paced-calls N] [--path NAME]``.
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable

import cv2
import numpy as np

from fgam.matcher import available_paths, kernel_path, locate, match_template


def median_us(cases: dict[str, Callable[[], object]], calls: int, pause_s: float) -> dict:
    """Median wall time of each case in microseconds, `pause_s` of sleep before each call.

    The cases take turns call by call, so that load from other processes hits all alike.
    """
    times = {name: np.empty(calls) for name in cases}
    for i in range(calls):
        for name, fn in cases.items():
            if pause_s:
                time.sleep(pause_s)
            t0 = time.perf_counter()
            fn()
            times[name][i] = time.perf_counter() - t0
    return {name: float(np.median(t) * 1e6) for name, t in times.items()}


def scene(seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A 1024 x 1280 textured uint8 image, a 40 x 30 template and 2 ROIs of 100 x 100."""
    rng = np.random.default_rng(seed)
    img = cv2.GaussianBlur(rng.integers(0, 256, (1024, 1280), dtype=np.uint8), (7, 7), 0)
    tpl = img[500:540, 600:630].copy()
    rois = np.array([[560, 470, 660, 570], [200, 300, 300, 400]], dtype=np.int64)
    return img, tpl, rois


def opencv_pipeline(img: np.ndarray, tpl: np.ndarray, rois: np.ndarray) -> list:
    out = []
    for x0, y0, x1, y1 in rois:
        ncc = cv2.matchTemplate(img[y0:y1, x0:x1], tpl, cv2.TM_CCOEFF_NORMED)
        out.append(cv2.minMaxLoc(cv2.blur(ncc, (2, 2)))[3])
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--calls", type=int, default=1000, help="calls per figure (>= 1000)")
    parser.add_argument(
        "--paced-calls", type=int, default=1000, help="calls per paced figure (33 ms each)"
    )
    parser.add_argument("--path", default=None, help="kernel path (default: the fastest)")
    args = parser.parse_args()
    path = args.path or kernel_path()
    img, tpl, rois = scene()
    roi = np.ascontiguousarray(img[470:570, 560:660])
    print(f"kernel path: {path} (available: {', '.join(available_paths())})")
    print(f"OpenCV {cv2.__version__}, threads {cv2.getNumThreads()}")
    print("2 ROIs of 100x100 uint8, template 40x30; median over calls, microseconds")
    cases = {
        "(a) locate, pool 2 + sub-pixel": lambda: locate(img, tpl, rois, path=path),
        "(b) OpenCV matchTemplate+blur+minMaxLoc": lambda: opencv_pipeline(img, tpl, rois),
        "(c) match_template, 1 ROI": lambda: match_template(roi, tpl, path=path),
        "(c) cv2.matchTemplate, 1 ROI": lambda: cv2.matchTemplate(roi, tpl, cv2.TM_CCOEFF_NORMED),
    }
    for fn in cases.values():  # warm up
        for _ in range(50):
            fn()
    results = {}
    for mode, calls, pause in (("warm", args.calls, 0.0), ("paced", args.paced_calls, 0.033)):
        for name, us in median_us(cases, calls, pause).items():
            results[mode, name] = us
    names = list(cases)
    for mode in ("warm", "paced"):
        print(f"\n{mode} ({args.calls if mode == 'warm' else args.paced_calls} calls):")
        for name in names:
            print(f"  {name:42s} {results[mode, name]:9.1f} us")
        a, b = results[mode, names[0]], results[mode, names[1]]
        c, d = results[mode, names[2]], results[mode, names[3]]
        print(f"  ratio (b)/(a) = {b / a:.2f}x   (target >= 3 warm)")
        print(f"  ratio cv2/match_template (c) = {d / c:.2f}x   (target >= 1)")


if __name__ == "__main__":
    main()
