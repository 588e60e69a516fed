"""Normalised cross-correlation template matching: the NCC map and the per-ROI peak search.

This module validates its inputs and calls the compiled kernels of :mod:`fgam._matcher`.
Scores are OpenCV's ``TM_CCOEFF_NORMED``::

    R(u, v) = sum(T' * I'_uv) / sqrt(sum(T'^2) * sum(I'_uv^2))

where ``T'`` is the template minus its mean and ``I'_uv`` the image window at ``(u, v)`` minus
the window mean. A uint8 image against a uint8 template is computed with exact integer sums
(error below 1e-6); any float32 input uses a double-accumulated path on centred values, so
that images with a large offset and little contrast are scored correctly (where OpenCV, which
correlates in float32, is not). A window whose standard deviation is at most 1e-6 times its
mean absolute level (constant, up to float32 rounding) scores 0, as in OpenCV, and such a
template is rejected.

Coordinates follow OpenCV: ``x`` = column, ``y`` = row, pixel centres at integers. The
kernel path is chosen at run time from the CPU (one build runs on any x86-64): ``amx``
(Intel AMX tiles, any template width), ``avx512_vnni``, ``avx2`` or ``scalar`` (portable,
vectorised by the compiler); on aarch64 Linux ``neon_dot`` (ARMv8.2 dot product) where the
CPU has it, else ``scalar``. ``avx512bw`` (AVX-512 without VNNI) is only taken when named: it
is slower than ``avx2``. The environment variable ``FGAM_KERNEL_PATH`` names the path used
wherever none is passed (``fgam bench --path`` sets it). On uint8 inputs the paths differ
only in speed: all give the same bits. Constant templates (std at most 1e-6 times the mean
level) are rejected with a ValueError.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from fgam import _matcher
from fgam.errors import InvalidArgument, InvalidImage

__all__ = [
    "STATUS_OK",
    "STATUS_ROI_OUTSIDE",
    "STATUS_ROI_TOO_SMALL",
    "STATUS_ROI_FLAT",
    "STATUS_REASONS",
    "KERNEL_PATH_ENV",
    "LocateResult",
    "MAX_AREA_FACTOR",
    "MAX_CANDIDATES",
    "MAX_POOL",
    "MAX_ROI_PIXELS",
    "area_downscale",
    "available_paths",
    "kernel_path",
    "locate",
    "match_template",
]

STATUS_OK = 0
STATUS_ROI_OUTSIDE = 1
STATUS_ROI_TOO_SMALL = 2
STATUS_ROI_FLAT = 3

#: Environment variable naming the kernel path used where none is passed.
KERNEL_PATH_ENV = "FGAM_KERNEL_PATH"

#: Most candidates :func:`locate` returns per ROI.
MAX_CANDIDATES = 16

#: Largest ``fy * fx`` of :func:`area_downscale` (its column sums are uint16).
MAX_AREA_FACTOR: int = _matcher.MAX_AREA_FACTOR

#: Largest `pool` of :func:`locate` (the pooling costs pool^2 additions per NCC value).
MAX_POOL: int = _matcher.MAX_POOL

#: Most pixels :func:`locate` matches in one ROI clipped to the image (2048 x 2048): its time
#: and memory grow with the ROI's area. At the limit, the 8 bundled templates take about
#: 300 MiB and 2 s on the avx2 path (0.8 s amx; Xeon Sapphire Rapids, shared).
MAX_ROI_PIXELS: int = _matcher.MAX_ROI_PIXELS

#: What each ``LocateResult.status`` code means.
STATUS_REASONS: dict[int, str] = {
    STATUS_OK: "ok",
    STATUS_ROI_OUTSIDE: "the ROI clipped to the image is empty",
    STATUS_ROI_TOO_SMALL: (
        "the ROI clipped to the image cannot hold any template "
        "(it needs template size + pool - 1 in both directions)"
    ),
    STATUS_ROI_FLAT: "the ROI has no texture: every window has zero variance",
}

# Dtypes converted to float32 without loss (at most 16 significant bits).
_LOSSLESS_TO_FLOAT32 = (np.int8, np.uint16, np.int16, np.float16)


@dataclass(frozen=True)
class LocateResult:
    """The best match in each ROI.

    Attributes
    ----------
    points : numpy.ndarray
        ``(n, 2)`` float64 ``(x, y)`` of the matched template's centre in full-image
        coordinates; NaN where the ROI gave no point.
    scores : numpy.ndarray
        ``(n,)`` float64 pooled NCC at the peak; ``-inf`` where no point.
    template_index : numpy.ndarray
        ``(n,)`` int64 index of the best-scoring template; -1 where no point.
    second_scores : numpy.ndarray
        ``(n,)`` float64 score of the rival peak: the best local maximum (in its
        8-neighbourhood) of any template's pooled NCC map whose template centre lies
        farther than ``exclusion`` px from the peak; ``-inf`` if there is none. Being a
        local maximum keeps the flank of the main peak from counting as a rival.
    status : numpy.ndarray
        ``(n,)`` int8, 0 for a point, otherwise a key of :data:`STATUS_REASONS`.
    candidate_points : numpy.ndarray
        ``(n, m, 2)`` float64 ``(x, y)`` of up to ``m = candidates`` peaks per ROI, best
        first, sub-pixel refined like the main peak; NaN padding. Candidate 0 is the main
        peak (``points``); with ``m >= 2`` candidate 1 scores ``second_scores``.
    candidate_scores : numpy.ndarray
        ``(n, m)`` float64 pooled NCC of each candidate, decreasing; ``-inf`` padding.
    candidate_templates : numpy.ndarray
        ``(n, m)`` int64 template index of each candidate; -1 padding.
    """

    points: np.ndarray
    scores: np.ndarray
    template_index: np.ndarray
    second_scores: np.ndarray
    status: np.ndarray
    candidate_points: np.ndarray
    candidate_scores: np.ndarray
    candidate_templates: np.ndarray

    def __len__(self) -> int:
        return int(self.scores.shape[0])


def kernel_path() -> str:
    """Name of the kernel path used by default: ``$FGAM_KERNEL_PATH`` if set, otherwise the
    fastest this CPU supports (never ``avx512bw``, slower than ``avx2``).

    Returns
    -------
    str
        One of ``"amx"``, ``"avx512_vnni"``, ``"avx512bw"``, ``"avx2"``, ``"neon_dot"``,
        ``"scalar"``.

    Raises
    ------
    ValueError
        If ``$FGAM_KERNEL_PATH`` names a path this CPU lacks.
    """
    return _check_path(None) or _matcher.kernel_path()


def available_paths() -> tuple[str, ...]:
    """Names of every kernel path this CPU supports, slowest first (for tests and benchmarks)."""
    return tuple(_matcher.available_paths())


def _check_path(path: str | None) -> str:
    """The path to pass to the kernels ("" for the fastest), checked against this CPU."""
    what = "kernel path"
    if path is None:
        path = os.environ.get(KERNEL_PATH_ENV, "")
        if not path:
            return ""
        what = KERNEL_PATH_ENV
    if path not in available_paths():
        raise InvalidArgument(
            f"{what} {path!r} is not available here; choose from {available_paths()}"
        )
    return path


def _as_plane(array: object, what: str) -> np.ndarray:
    """Return `array` as a 2-D uint8 or float32 ndarray (any strides), or raise InvalidImage."""
    a = np.asarray(array)
    if a.ndim != 2:
        raise InvalidImage(f"{what} must be a 2-D array, got shape {a.shape}")
    if a.size == 0:
        raise InvalidImage(f"{what} is empty (shape {a.shape})")
    if not a.dtype.isnative:  # the same numbers in this machine's byte order
        a = a.astype(a.dtype.newbyteorder("="))
    dt = a.dtype
    if dt == np.bool_:
        a = a.astype(np.uint8)
    elif dt.kind == "f" and dt.itemsize == 4:
        pass
    elif dt == np.uint8:
        pass
    elif any(dt == d for d in _LOSSLESS_TO_FLOAT32):
        a = a.astype(np.float32)
    else:
        raise InvalidImage(
            f"{what} has dtype {dt}; expected uint8 or float32 "
            "(bool, int8, int16, uint16 and float16 are converted; convert others explicitly)"
        )
    if a.dtype == np.float32 and not np.isfinite(a).all():
        raise InvalidImage(f"{what} contains NaN or inf values")
    return a


def _templates(template: object) -> tuple[list[np.ndarray], bool]:
    """Return the templates as a list and whether a single one was given."""
    if isinstance(template, np.ndarray) and template.ndim == 2:
        return [_as_plane(template, "template")], True
    if isinstance(template, np.ndarray) and template.ndim == 3:
        seq: Sequence[object] = list(template)
    elif isinstance(template, Sequence) and not isinstance(template, (str, bytes)):
        if len(template) and np.ndim(template[0]) == 1:  # nested lists: one 2-D template
            return [_as_plane(template, "template")], True
        seq = template
    else:
        return [_as_plane(template, "template")], True
    if len(seq) == 0:
        raise InvalidArgument("no template given (empty sequence)")
    return [_as_plane(t, f"template {i}") for i, t in enumerate(seq)], False


def _mask_level(level: object, image: np.ndarray, templates: list[np.ndarray]) -> int:
    """`level` as the kernels take it (-1: no mask), checked: an integer in [1, 255] with a
    uint8 image and uint8 templates."""
    if level is None:
        return -1
    if isinstance(level, bool) or not isinstance(level, (int, np.integer)) or not 1 <= level <= 255:
        raise InvalidArgument(f"mask_level must be an integer in [1, 255] or None, got {level!r}")
    if image.dtype != np.uint8 or any(t.dtype != np.uint8 for t in templates):
        raise InvalidArgument("mask_level needs a uint8 image and uint8 templates")
    return int(level)


def area_downscale(image: np.ndarray, fy: int, fx: int, path: str | None = None) -> np.ndarray:
    """Shrink a uint8 image by integer factors with box averages, as float32 ``value / 255``.

    Bit for bit ``cv2.resize(image, (W // fx, H // fy), interpolation=cv2.INTER_AREA)``
    (the box averages rounded to nearest, ties to even, from the float32 product of the sum
    and ``1 / (fy * fx)``), converted to float32 and multiplied by ``1 / 255``, in one pass.
    OpenCV rounds its 2 x 2 case otherwise (ties up), so ``(2, 2)`` is refused.

    Parameters
    ----------
    image : numpy.ndarray
        2-D uint8 image whose sides are multiples of the factors.
    fy, fx : int
        Rows and columns per box, at least 1, ``fy * fx`` at most 257, not both 2.
    path : str, optional
        Kernel path (one of :func:`available_paths`); every path gives the same bits.

    Returns
    -------
    numpy.ndarray
        float32 ``(H // fy, W // fx)``.

    Raises
    ------
    ValueError
        Bad factors, or sides that are not multiples of them.
    InvalidImage
        `image` is not a non-empty 2-D uint8 array.

    Examples
    --------
    >>> img = np.arange(16, dtype=np.uint8).reshape(4, 4)
    >>> (area_downscale(img, 4, 4) * 255).round().tolist()
    [[8.0]]
    """
    a = np.asarray(image)
    if a.ndim != 2 or a.dtype != np.uint8 or a.size == 0:
        raise InvalidImage(f"image must be a non-empty 2-D uint8 array, got {a.dtype} {a.shape}")
    for name, f in (("fy", fy), ("fx", fx)):
        if isinstance(f, bool) or not isinstance(f, (int, np.integer)) or f < 1:
            raise InvalidArgument(f"{name} must be an integer >= 1, got {f!r}")
    if (fy, fx) == (2, 2) or fy * fx > MAX_AREA_FACTOR:
        raise InvalidArgument(
            f"factors ({fy}, {fx}) are not supported: not (2, 2), and fy * fx at most "
            f"{MAX_AREA_FACTOR}"
        )
    if a.shape[0] % fy or a.shape[1] % fx:
        raise InvalidArgument(
            f"image sides {a.shape} are not multiples of the factors ({fy}, {fx})"
        )
    return _matcher.area_downscale(a, int(fy), int(fx), _check_path(path))


def match_template(
    image: np.ndarray,
    template: np.ndarray,
    *,
    path: str | None = None,
    mask_level: int | None = None,
) -> np.ndarray:
    """NCC map of `template` over every position of `image` (``cv2.TM_CCOEFF_NORMED``).

    Parameters
    ----------
    image : numpy.ndarray
        2-D ``(H, W)`` uint8 or float32, any strides (bool, int8, int16, uint16 and float16
        are converted to float32 without loss).
    template : numpy.ndarray
        2-D ``(h, w)`` with ``h <= H`` and ``w <= W``, same dtypes; not constant.
    path : str, optional
        Kernel path to use (one of :func:`available_paths`); default :func:`kernel_path`.
    mask_level : int, optional
        Clip level in [1, 255] (uint8 image and template only): image pixels at or above it
        leave the sums of every window that holds them, which is then scored on its other
        pixels only (masked normalised cross-correlation, Padfield 2012; exact integer sums).
        Windows without such pixels score as without the mask, bit for bit.

    Returns
    -------
    numpy.ndarray
        float32 ``(H - h + 1, W - w + 1)``; element ``(v, u)`` scores the template with its
        top-left pixel at column ``u``, row ``v``. Values lie in ``[-1, 1]``; windows with
        (near) zero variance score 0.

    Raises
    ------
    ValueError
        (:class:`fgam.errors.InvalidImage` for the arrays) on a wrong dtype or shape, an empty
        array, NaN or inf, a template larger than the image or a constant template.

    Examples
    --------
    >>> import numpy as np
    >>> img = np.arange(64, dtype=np.uint8).reshape(8, 8) ** 2 % 251
    >>> r = match_template(img, img[2:5, 3:7])
    >>> r.shape, float(r[2, 3])
    ((6, 5), 1.0)
    """
    img = _as_plane(image, "image")
    tpl = _as_plane(template, "template")
    if tpl.shape[0] > img.shape[0] or tpl.shape[1] > img.shape[1]:
        raise InvalidImage(f"template {tpl.shape} is larger than the image {img.shape}")
    level = _mask_level(mask_level, img, [tpl])
    return _matcher.match_template(img, tpl, _check_path(path), level)


def _rois(rois: object) -> np.ndarray:
    """ROIs as a C-contiguous int64 (n, 4) array; the compiled code checks x1 > x0, y1 > y0
    and the clipped area (at most :data:`MAX_ROI_PIXELS`). An empty sequence is (0, 4)."""
    r = rois if isinstance(rois, np.ndarray) else np.asarray(rois)
    if r.size == 0 and r.ndim == 1:
        return np.empty((0, 4), dtype=np.int64)
    if r.ndim != 2 or r.shape[1] != 4:
        raise InvalidArgument(f"rois must have shape (n, 4) as (x0, y0, x1, y1), got {r.shape}")
    if r.dtype == np.int64 and r.flags.c_contiguous:
        return r
    if r.dtype.kind not in "iuf":
        raise InvalidArgument(f"rois must be numbers, got dtype {r.dtype}")
    if r.dtype.kind == "f":
        finite = np.isfinite(r).all(axis=1)
        if not finite.all():
            bad = int(np.flatnonzero(~finite)[0])
            raise InvalidArgument(f"ROI {bad} has a NaN or inf coordinate: {r[bad].tolist()}")
        _check_order(r)
        # Rounded outwards, so the ROI covers every pixel it touches.
        r = np.concatenate([np.floor(r[:, :2]), np.ceil(r[:, 2:])], axis=1)
        return _clamped(np.clip(r, -(2.0**62), 2.0**62))
    if r.dtype == np.uint64:
        _check_order(r)
        return _clamped(np.minimum(r, np.uint64(2**62)))
    return np.ascontiguousarray(r, dtype=np.int64)


def _clamped(r: np.ndarray) -> np.ndarray:
    """Ordered ROIs clamped to +-2**62 as int64: a box clamped to one line (wholly beyond
    the image) keeps an extent of one pixel, so it is outside the image, as given, not
    malformed."""
    r = np.array(r, dtype=np.int64)
    r[:, 2:] = np.maximum(r[:, 2:], r[:, :2] + 1)
    return r


def _check_order(r: np.ndarray) -> None:
    """``x1 > x0`` and ``y1 > y0`` for each ROI, on the coordinates as given."""
    bad = np.flatnonzero((r[:, 2] <= r[:, 0]) | (r[:, 3] <= r[:, 1]))
    if bad.size:
        i = int(bad[0])
        raise InvalidArgument(
            f"ROI {i} {tuple(r[i].tolist())} is malformed: need x1 > x0 and y1 > y0"
        )


def locate(
    image: np.ndarray,
    template: np.ndarray | Sequence[np.ndarray],
    rois: np.ndarray | Sequence[Sequence[float]],
    pool: int = 2,
    subpixel: bool = True,
    exclusion: float | None = None,
    *,
    candidates: int = 1,
    mask_level: int | None = None,
    preselect: int = 0,
    path: str | None = None,
) -> LocateResult:
    """Find the best match of the template(s) in every ROI, in one C++ call without the GIL.

    For each ROI: clip it to the image, compute the NCC map over it, average-pool the map
    with a ``pool x pool`` window (stride 1; pooled element ``(i, j)`` is centred at NCC
    position ``(i + (pool - 1) / 2, j + (pool - 1) / 2)``), take the arg-max (first in row
    order on ties) and, if `subpixel`, refine it with a 2-D quadratic least-squares fit on
    its 3x3 neighbourhood. Where the peak lies on the border of the pooled map, or the fit
    has no maximum within one pixel, the integer peak is returned.

    The candidates of an ROI are the local maxima (no 8-neighbour higher) of every template's
    pooled map, taken by decreasing score (ties: lower template index, then row order) and
    kept greedily: one is kept if its template centre lies farther than the exclusion radius
    from every candidate kept before, up to `candidates` of them. Each is refined like the
    main peak, which is candidate 0.

    With ``preselect = n >= 1``, a coarse pass chooses the templates first: the ROI and every
    template are taken at half resolution (2 x 2 box averages, ``floor(side / 2)`` px, uint8
    rounded half up so that the exact integer kernel applies; with `mask_level`, a coarse
    pixel averages its unclipped pixels and is clipped only where all four are), each
    template that fits the ROI is scored by
    the maximum of its unpooled NCC map there, and only the ``n`` best (ties: lower index)
    get the full-resolution search above: pooling, sub-pixel fit, masked NCC, the rival
    score and the candidates all come from those templates alone. A template that cannot be
    scored at half resolution (a side under 2 px, or constant there) ranks after every
    scored one. Where ``n`` is at least the number of templates that fit, the coarse pass is
    skipped and the result is that of ``preselect=0`` bit for bit. The preselection is the
    same on every kernel path (the same bits).

    Parameters
    ----------
    image : numpy.ndarray
        2-D uint8 or float32 image, any strides (see :func:`match_template`).
    template : numpy.ndarray or sequence of numpy.ndarray
        One template, or several (shapes may differ, e.g. one per orientation): each ROI
        then keeps the best-scoring one. uint8 image and templates use the exact integer
        kernel.
    rois : array_like
        ``(n, 4)`` boxes ``(x0, y0, x1, y1)``, ``x1`` and ``y1`` exclusive. Float boxes are
        rounded outwards. Boxes may reach outside the image; they are clipped, and the
        clipped box may hold at most :data:`MAX_ROI_PIXELS` pixels. No box (``[]`` or a
        ``(0, 4)`` array) gives an empty result.
    pool : int, default 2
        Side of the average pooling window, 1 (no pooling) to :data:`MAX_POOL`.
    subpixel : bool, default True
        Refine the peak to sub-pixel precision (a bool).
    exclusion : float, optional
        Radius in px around the peak that `LocateResult.second_scores` ignores, and the
        least distance between two candidates; default half the smaller side of the
        winning template (one radius per ROI).
    candidates : int, default 1
        Peaks to return per ROI in ``LocateResult.candidate_*``, 1 to
        :data:`MAX_CANDIDATES`.
    mask_level : int, optional
        Clip level in [1, 255]: masked NCC, as in :func:`match_template` (uint8 only).
    preselect : int, default 0
        Templates kept per ROI by the half-resolution pass (see above); 0 matches every
        template at full resolution.
    path : str, optional
        Kernel path (one of :func:`available_paths`); default :func:`kernel_path`.

    Returns
    -------
    LocateResult
        Template centres ``(u + (w - 1) / 2, v + (h - 1) / 2)`` (plus the ROI origin) for a
        template placed with its top-left at ``(u, v)``; status codes per ROI.

    Raises
    ------
    ValueError
        On invalid arrays (as in :func:`match_template`; any template larger than the image
        or constant), a malformed ROI array or ROI (``x1 <= x0`` or ``y1 <= y0``, NaN, more
        than :data:`MAX_ROI_PIXELS` pixels inside the image), or invalid `pool`,
        `subpixel`, `exclusion`, `candidates`, `mask_level` or `preselect`.

    Examples
    --------
    >>> import numpy as np
    >>> img = np.random.default_rng(0).integers(0, 256, (64, 64), dtype=np.uint8)
    >>> tip = img[20:30, 30:44]
    >>> rois = [[16, 16, 56, 48]]
    >>> res = locate(img, [tip.T.copy(), tip], rois, pool=1, subpixel=False, preselect=1)
    >>> res.points.tolist(), res.template_index.tolist(), res.scores.tolist()
    ([[36.5, 24.5]], [1], [1.0])
    """
    img = _as_plane(image, "image")
    templates, single = _templates(template)
    for i, t in enumerate(templates):
        what = "template" if single else f"template {i}"
        if t.shape[0] > img.shape[0] or t.shape[1] > img.shape[1]:
            raise InvalidImage(f"{what} {t.shape} is larger than the image {img.shape}")
    if (
        isinstance(pool, bool)
        or not isinstance(pool, (int, np.integer))
        or not 1 <= pool <= MAX_POOL
    ):
        raise InvalidArgument(f"pool must be an integer in [1, {MAX_POOL}], got {pool!r}")
    if not isinstance(subpixel, (bool, np.bool_)):
        raise InvalidArgument(f"subpixel must be a bool, got {subpixel!r}")
    if (
        isinstance(preselect, (bool, np.bool_))
        or not isinstance(preselect, (int, np.integer))
        or preselect < 0
    ):
        raise InvalidArgument(f"preselect must be an integer >= 0, got {preselect!r}")
    if exclusion is None:
        excl = -1.0
    else:
        excl = float(exclusion)
        if not np.isfinite(excl) or excl < 0:
            raise InvalidArgument(f"exclusion must be a finite number >= 0, got {exclusion!r}")
    if (
        isinstance(candidates, bool)
        or not isinstance(candidates, (int, np.integer))
        or not 1 <= candidates <= MAX_CANDIDATES
    ):
        raise InvalidArgument(
            f"candidates must be an integer in [1, {MAX_CANDIDATES}], got {candidates!r}"
        )
    level = _mask_level(mask_level, img, templates)
    boxes = _rois(rois)
    points, scores, index, second, status, cpoints, cscores, cindex = _matcher.locate(
        img,
        templates,
        boxes,
        int(pool),
        bool(subpixel),
        excl,
        _check_path(path),
        int(candidates),
        level,
        int(min(preselect, len(templates))),
    )
    return LocateResult(
        points=points,
        scores=scores,
        template_index=index,
        second_scores=second,
        status=status,
        candidate_points=cpoints,
        candidate_scores=cscores,
        candidate_templates=cindex,
    )
