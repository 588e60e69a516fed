"""The runtime's NCC search: each ROI's window and the matcher's peaks in it.

One function for the localizer and for fitting the accept rule, so that training judges
exactly the candidates the runtime will see.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from fgam.matcher import LocateResult, locate
from fgam.types import ROI, ModelConfig, Window, largest_shape

__all__ = ["CANDIDATES", "search_rois"]

#: Candidate peaks per ROI that the accept rule chooses among.
CANDIDATES = 4


def search_rois(
    gray: np.ndarray,
    rois: Sequence[ROI],
    templates: Sequence[np.ndarray],
    config: ModelConfig,
    *,
    margin: float | None = None,
    point_radius: float | None = None,
    candidates: int = 1,
) -> tuple[list[Window], LocateResult | None]:
    """Match the templates in every ROI's search window.

    Parameters
    ----------
    gray : numpy.ndarray
        2-D uint8 full-resolution image.
    rois : sequence of ROI
        From the detector.
    templates : sequence of numpy.ndarray
        The model's uint8 templates.
    config : ModelConfig
        Supplies ``pool``, ``preselect`` and the safeguards' ``exclusion_px`` and
        ``mask_level``.
    margin : float, optional
        Search radius around a box centre without a network point (default
        ``config.search_margin``).
    point_radius : float, optional
        The accept rule's agreement radius: windows around the network's points.
    candidates : int, default 1
        Peaks returned per ROI.

    Returns
    -------
    windows : list of (x0, y0, x1, y1)
        One per ROI.
    LocateResult or None
        None when there is no ROI.
    """
    if not rois:
        return [], None
    big = largest_shape(templates)
    m = config.search_margin if margin is None else margin
    windows = [roi.search_window(m, big, point_radius) for roi in rois]
    res = locate(
        gray,
        list(templates),
        np.asarray(windows, dtype=np.float64),
        pool=config.pool,
        subpixel=True,
        exclusion=config.safeguards.exclusion_px,
        candidates=candidates,
        mask_level=config.safeguards.mask_level,
        preselect=config.preselect,
    )
    return windows, res
