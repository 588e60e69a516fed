"""Compiled NCC kernels of fgam (C++, pybind11). Call them through :mod:`fgam.matcher`."""

import numpy as np
import numpy.typing as npt

MAX_ROI_PIXELS: int
"""Most pixels of one ROI clipped to the image that ``locate`` matches."""

MAX_POOL: int
"""Largest ``pool`` of ``locate``."""

MAX_AREA_FACTOR: int
"""Largest ``fy * fx`` of ``area_downscale`` (its column sums are uint16)."""

def area_downscale(
    image: npt.NDArray[np.uint8], fy: int, fx: int, path: str = ""
) -> npt.NDArray[np.float32]:
    """Box averages of fy x fx pixels rounded as ``cv2.INTER_AREA``, times 1 / 255 (float32)."""

def kernel_path() -> str:
    """Name of the fastest kernel path this CPU supports (never ``avx512bw``)."""

def available_paths() -> list[str]:
    """Names of the kernel paths this CPU supports, slowest first."""

def match_template(
    image: npt.NDArray[np.uint8] | npt.NDArray[np.float32],
    template: npt.NDArray[np.uint8] | npt.NDArray[np.float32],
    path: str = "",
    mask_level: int = -1,
) -> npt.NDArray[np.float32]:
    """Full TM_CCOEFF_NORMED map, float32 (H - h + 1, W - w + 1); masked NCC over the pixels
    below `mask_level` where it is >= 1 (uint8 only)."""

def locate(
    image: npt.NDArray[np.uint8] | npt.NDArray[np.float32],
    templates: list[npt.NDArray[np.uint8] | npt.NDArray[np.float32]],
    rois: npt.NDArray[np.int64],
    pool: int,
    subpixel: bool,
    exclusion: float,
    path: str = "",
    candidates: int = 1,
    mask_level: int = -1,
    preselect: int = 0,
) -> tuple[
    npt.NDArray[np.float64],
    npt.NDArray[np.float64],
    npt.NDArray[np.int64],
    npt.NDArray[np.float64],
    npt.NDArray[np.int8],
    npt.NDArray[np.float64],
    npt.NDArray[np.float64],
    npt.NDArray[np.int64],
]:
    """Per-ROI peak search: (points, scores, template_index, second_scores, status,
    candidate_points (n, m, 2), candidate_scores (n, m), candidate_templates (n, m)).

    `exclusion` < 0 means half the smaller side of the winning template; m = `candidates`;
    `preselect` > 0: only that many templates, the best of a half-resolution pass, are matched.
    """
