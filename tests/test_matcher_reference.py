"""A float64 reference of TM_CCOEFF_NORMED and of the ROI search, checked against OpenCV and
scikit-image; the other matcher tests compare the compiled kernels with it."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from numpy.lib.stride_tricks import sliding_window_view
from skimage.feature import match_template as sk_match_template

FLAT_REL = 1e-6  # fgam.matcher: a window with std <= 1e-6 * |mean| scores 0


def ncc_reference(image: np.ndarray, template: np.ndarray) -> np.ndarray:
    """TM_CCOEFF_NORMED in float64, straight from the formula (centred sums per window)."""
    img = np.asarray(image, dtype=np.float64)
    tpl = np.asarray(template, dtype=np.float64)
    h, w = tpl.shape
    tc = tpl - tpl.mean()
    win = sliding_window_view(img, (h, w))
    mean = win.mean(axis=(2, 3))
    dev = win - mean[..., None, None]
    ssd = np.einsum("ijkl,ijkl->ij", dev, dev)
    num = np.einsum("ijkl,kl->ij", dev, tc)
    flat = (ssd <= 0) | (ssd <= FLAT_REL**2 * h * w * mean**2)
    out = np.where(flat, 0.0, num / np.sqrt((tc * tc).sum() * np.where(flat, 1.0, ssd)))
    return np.clip(out, -1.0, 1.0)


def masked_ncc_reference(image: np.ndarray, template: np.ndarray, level: int) -> np.ndarray:
    """Masked NCC in float64 (Padfield 2012): each window scored on its pixels below `level`
    only, from centred sums over those pixels; 0 where they or the template's pixels under
    them have (near) zero variance."""
    img = np.asarray(image, dtype=np.float64)
    tpl = np.asarray(template, dtype=np.float64)
    h, w = tpl.shape
    win = sliding_window_view(img, (h, w))
    valid = win < level
    nm = valid.sum(axis=(2, 3)).astype(np.float64)
    safe = np.maximum(nm, 1.0)[..., None, None]
    mi = np.where(valid, win, 0.0).sum(axis=(2, 3))[..., None, None] / safe
    mt = np.einsum("ijkl,kl->ij", valid.astype(np.float64), tpl)[..., None, None] / safe
    di = np.where(valid, win - mi, 0.0)
    dt = np.where(valid, tpl[None, None] - mt, 0.0)
    num = (di * dt).sum(axis=(2, 3))
    ssi, sst = (di * di).sum(axis=(2, 3)), (dt * dt).sum(axis=(2, 3))
    m_i, m_t = mi[..., 0, 0], mt[..., 0, 0]
    flat = (nm == 0) | (ssi <= FLAT_REL**2 * nm * m_i**2) | (sst <= FLAT_REL**2 * nm * m_t**2)
    flat |= (ssi <= 0) | (sst <= 0)
    out = np.where(flat, 0.0, num / np.sqrt(np.where(flat, 1.0, ssi * sst)))
    return np.clip(out, -1.0, 1.0)


def pool_reference(ncc: np.ndarray, pool: int) -> np.ndarray:
    """Mean over every pool x pool block (stride 1, valid part only)."""
    if pool == 1:
        return ncc
    return sliding_window_view(ncc, (pool, pool)).mean(axis=(2, 3))


def local_maxima(pooled: np.ndarray) -> np.ndarray:
    """Mask of the elements not exceeded by any of their 8 neighbours."""
    padded = np.pad(pooled, 1, constant_values=-np.inf)
    h, w = pooled.shape
    neighbours = [
        padded[1 + a : 1 + a + h, 1 + b : 1 + b + w] for a in (-1, 0, 1) for b in (-1, 0, 1)
    ]
    return pooled >= np.max(neighbours, axis=0)


def candidates_reference(pooled_maps, shapes, excl, m, pool):
    """Greedy candidates ``[(score, template, i, j), ...]`` over several pooled maps.

    Every local maximum of every map, by decreasing score (ties: lower template index, then
    row order), is kept if its template centre lies farther than `excl` from each one kept.
    """
    half = (pool - 1) / 2
    peaks = []
    for t, (pooled, (h, w)) in enumerate(zip(pooled_maps, shapes, strict=True)):
        if pooled is None:
            continue
        for i, j in zip(*np.nonzero(local_maxima(pooled)), strict=True):
            peaks.append((-float(pooled[i, j]), t, i * pooled.shape[1] + j, i, j, h, w))
    peaks.sort()
    kept, centres = [], []
    for neg, t, _, i, j, h, w in peaks:
        cx, cy = j + half + (w - 1) / 2, i + half + (h - 1) / 2
        if all((cx - x) ** 2 + (cy - y) ** 2 > excl**2 for x, y in centres):
            kept.append((-neg, t, int(i), int(j)))
            centres.append((cx, cy))
            if len(kept) == m:
                break
    return kept


def locate_reference(image, template, roi, pool=2):
    """(x, y, score) of the integer pooled peak in one ROI, or None if the ROI holds nothing."""
    x0, y0 = max(roi[0], 0), max(roi[1], 0)
    x1, y1 = min(roi[2], image.shape[1]), min(roi[3], image.shape[0])
    h, w = template.shape
    if x1 - x0 < w + pool - 1 or y1 - y0 < h + pool - 1:
        return None
    pooled = pool_reference(ncc_reference(image[y0:y1, x0:x1], template), pool)
    i, j = np.unravel_index(np.argmax(pooled), pooled.shape)
    half = (pool - 1) / 2
    return x0 + j + half + (w - 1) / 2, y0 + i + half + (h - 1) / 2, pooled[i, j], pooled


def _blurred(rng, shape, k=5):
    return cv2.GaussianBlur(rng.integers(0, 256, shape, dtype=np.uint8), (k, k), 0)


@pytest.mark.parametrize("seed", range(3))
def test_reference_agrees_with_opencv_and_skimage(seed):
    rng = np.random.default_rng(seed)
    img = _blurred(rng, (48, 56))
    tpl = img[10:25, 20:40].copy()
    ref = ncc_reference(img, tpl)
    assert np.abs(ref - cv2.matchTemplate(img, tpl, cv2.TM_CCOEFF_NORMED)).max() < 1e-3
    sk = sk_match_template(img.astype(np.float64), tpl.astype(np.float64))
    assert np.abs(ref - sk).max() < 1e-6


def test_reference_scores_constant_windows_zero_like_opencv():
    img = np.full((20, 20), 7, np.uint8)
    img[:, 10:] = np.arange(10, dtype=np.uint8) * 20
    tpl = np.arange(12, dtype=np.uint8).reshape(3, 4) * 9
    ref = ncc_reference(img, tpl)
    assert (ref[:, :6] == 0).all()
    assert np.abs(ref - cv2.matchTemplate(img, tpl, cv2.TM_CCOEFF_NORMED)).max() < 1e-3
