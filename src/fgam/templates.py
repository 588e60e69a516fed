"""Tip templates from labelled images, one per tip orientation.

The paper's template is the average of the ``40 x 30`` (H x W) patches centred on the
labelled points. Real lines show tips in several orientations (rods arriving from the
left, right, top or bottom of a sleeve), and one average of all of them is a blur, so
:func:`find_orientations` discovers the orientations without extra labels:

1. Cut a square ``S x S`` patch (``S = max(size)``) centred on every point with bilinear
   sub-pixel interpolation (``cv2.getRectSubPix``: patch pixel ``(j, i)`` samples
   ``(x - (S - 1) / 2 + j, y - (S - 1) / 2 + i)``, so the patch centre is the point).
2. Take as reference the medoid: the patch that, allowing each other patch its best
   right-angle rotation or flip (the 8 transforms of the square), correlates best with
   all the others.
3. Align every patch to the reference: it gets the transform ``t`` for which
   ``t(reference)`` has the highest normalized cross-correlation with it. Average the
   aligned patches into a new reference and repeat until no assignment changes.
4. Patches with the same transform form one orientation. Orientations whose image-frame
   means correlate at ``merge_ncc`` or more are merged (a tip symmetric about its rod's
   axis matches the reference equally well under two transforms).
   Members that correlate with their orientation's mean below ``min_member_ncc`` (a tip
   drowned in glare, say) are left out of the mean.
5. Orientations with fewer than ``max(min_count, ceil(min_fraction * n))`` members are
   dropped as too small to trust (with the defaults, at least 3 patches and 5 % of
   them); if none is that large, the largest is kept.
6. Each template is the mean of its members cut to ``size`` in the reference frame, then
   mapped into the orientation's frame, so a quarter-turned orientation has shape
   ``(w, h)``. A tip is nearly mirror-symmetric about its rod's axis; in the reference
   frame the crop is ``size`` or its transpose, whichever puts the long side across that
   axis (the axis is horizontal when the reference correlates better with its up-down
   flip than with its left-right flip). So ``size = (40, 30)`` gives ``40 x 30`` templates
   for rods arriving from the left or right and ``30 x 40`` ones for rods from the top
   or bottom, as in the paper, where the rods are horizontal.

7. Within an orientation the tips may also turn by a few degrees (a part lying askew, a
   camera on a robot's wrist). Each member's turn is measured against the orientation's
   mean (the angle, in steps of :data:`TURN_STEP` up to :data:`MAX_TURN`, at which the
   member turned back best matches the mean of the members turned back), and where the
   turns spread by more than :data:`TURN_SPREAD` (their standard deviation), one mean
   blurs the tip: the members, each turned back, are averaged into a sharp mean, and that
   mean is turned to every :data:`TURN_BIN` across the members' turns (their 5th to 95th
   percentile), one template per angle, each member counted in the nearest angle's. An
   angle with fewer members than step 5 asks for is dropped. Tips that turn less keep the
   one template of step 6.

Mirror images are different orientations unless their means correlate at ``merge_ncc``:
the two rods ending against one side of a sleeve touch it at mirrored places, so a
scene with rods from four sides typically yields eight templates.

Results are ordered by decreasing number of members, ties by transform index.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from fgam.errors import InvalidArgument

__all__ = [
    "DIHEDRAL_NAMES",
    "OrientationTemplate",
    "cut_patch",
    "find_orientations",
    "build_templates",
    "ncc",
    "ncc_with_unit",
    "unit_dot",
    "unit_vector",
]

DIHEDRAL_NAMES = (
    "identity",
    "rot90",
    "rot180",
    "rot270",
    "flip",
    "flip+rot90",
    "flip+rot180",
    "flip+rot270",
)
"""The 8 transforms: ``t < 4`` is ``np.rot90(a, t)``, else ``np.rot90(a[:, ::-1], t - 4)``."""


@dataclass(frozen=True)
class OrientationTemplate:
    """One discovered tip orientation.

    Attributes
    ----------
    template : numpy.ndarray
        uint8 template, ``size`` or its transpose.
    transform : int
        Index into :data:`DIHEDRAL_NAMES` of the transform from the reference frame to
        this orientation.
    members : tuple of tuple of int
        ``(image_index, point_index)`` of the patches averaged into the template.
    mean_ncc : float
        Mean NCC of the members with the template (how consistent they are).
    angle : float
        Degrees (counter-clockwise on screen) by which the template turns the
        orientation's mean (step 7 of the module docstring); 0 for an orientation whose
        tips do not turn.
    """

    template: np.ndarray
    transform: int
    members: tuple[tuple[int, int], ...]
    mean_ncc: float
    angle: float = 0.0


#: Degrees of the turns searched for each member of an orientation, and their step.
MAX_TURN = 30.0
TURN_STEP = 2.0
#: An orientation whose members' turns spread by more (standard deviation, degrees) gets one
#: template per :data:`TURN_BIN` degrees of turn.
TURN_SPREAD = 5.0
TURN_BIN = 10.0


def _centre_cut(a: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """The `shape` crop of square `a` centred exactly on its centre (sub-pixel where the
    sides' parities differ)."""
    c = (a.shape[0] - 1) / 2
    return cv2.getRectSubPix(a.astype(np.float32), (shape[1], shape[0]), (c, c)).astype(a.dtype)


def _turned(a: np.ndarray, degrees: float) -> np.ndarray:
    """Square `a` turned by `degrees` (counter-clockwise on screen) about its centre."""
    s = a.shape[0]
    m = cv2.getRotationMatrix2D(((s - 1) / 2, (s - 1) / 2), float(degrees), 1.0)
    return cv2.warpAffine(a, m, (s, s), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)


def _member_turns(
    patches: np.ndarray, shape: tuple[int, int], rounds: int = 3
) -> tuple[np.ndarray, np.ndarray]:
    """Each square patch's turn from the mean of them all (degrees), and that mean with
    every patch turned back (step 7 of the module docstring)."""
    angles = np.arange(-MAX_TURN, MAX_TURN + TURN_STEP / 2, TURN_STEP)
    turns = np.zeros(len(patches))
    mean = patches.mean(axis=0)
    for _ in range(rounds):
        ref = unit_vector(_centre_cut(mean, shape))
        for i, patch in enumerate(patches):
            back = np.stack([_centre_cut(_turned(patch, -a), shape) for a in angles])
            turns[i] = angles[int(np.argmax(_normalized(back) @ ref))]
        turns -= np.median(turns)
        mean = np.mean([_turned(q, -a) for q, a in zip(patches, turns, strict=True)], axis=0)
    return turns, mean


def _dihedral(a: np.ndarray, t: int) -> np.ndarray:
    return np.rot90(a if t < 4 else a[:, ::-1], t % 4)


def _inverse(t: int) -> int:
    probe = np.arange(6).reshape(2, 3)
    target = _dihedral(probe, t)
    for u in range(8):
        back = _dihedral(target, u)
        if back.shape == probe.shape and np.array_equal(back, probe):
            return u
    raise AssertionError("the dihedral group is closed")  # pragma: no cover


def cut_patch(image: np.ndarray, point: Sequence[float], size: tuple[int, int]) -> np.ndarray:
    """Cut a float32 ``size`` (h, w) patch centred on `point` (x, y) with bilinear interpolation.

    The patch pixel ``(i, j)`` samples the image at ``(x - (w - 1) / 2 + j, y - (h - 1) / 2 + i)``;
    outside the image the border is replicated.

    Raises
    ------
    ValueError
        A point that is not finite.
    """
    h, w = size
    x, y = float(point[0]), float(point[1])
    if not (math.isfinite(x) and math.isfinite(y)):
        raise InvalidArgument(f"cut_patch: the point must be finite, got {(x, y)}")
    # Beyond a patch's size outside the image every sample is the border: the same patch
    # as further out, which OpenCV's float arithmetic would no longer give.
    rh, rw = image.shape[0] + h, image.shape[1] + w
    centre = (min(max(x, -float(rw)), 2.0 * rw), min(max(y, -float(rh)), 2.0 * rh))
    if image.dtype == np.uint8:  # interpolated straight to float32, no copy of the image
        return cv2.getRectSubPix(image, (int(w), int(h)), centre, patchType=cv2.CV_32F)
    src = image if image.dtype == np.float32 else image.astype(np.float32)
    return cv2.getRectSubPix(src, (int(w), int(h)), centre)


def _normalized(stack: np.ndarray) -> np.ndarray:
    """Rows of `stack` (n, ...) flattened, zero-mean and unit-norm (zero rows stay zero)."""
    flat = stack.reshape(len(stack), -1).astype(np.float64)
    flat = flat - flat.mean(axis=1, keepdims=True)
    norm = np.linalg.norm(flat, axis=1, keepdims=True)
    return np.divide(flat, norm, out=np.zeros_like(flat), where=norm > 1e-9)


def unit_vector(a: np.ndarray) -> np.ndarray:
    """`a` flattened, zero-mean and unit-norm (float64); a constant `a` gives zeros.

    The same bits as a row of :func:`_normalized` (the same reductions, in the same order),
    without its per-stack overhead: a third of the time on one patch.
    """
    flat = np.asarray(a).astype(np.float64).reshape(-1)
    if flat.size == 0:
        return flat
    flat = flat - np.add.reduce(flat) / flat.size
    norm = np.sqrt(np.add.reduce(flat * flat))
    return flat / norm if norm > 1e-9 else np.zeros_like(flat)


def ncc_with_unit(a: np.ndarray, unit: np.ndarray) -> float:
    """:func:`ncc` of `a` with a patch given as its :func:`unit_vector` (of `a`'s size).

    For a reference that is scored against many patches: normalise it once.
    """
    return unit_dot(unit_vector(a), np.ravel(unit))


def unit_dot(a: np.ndarray, b: np.ndarray) -> float:
    """The dot product of two 1-D float64 vectors, on this thread: BLAS spreads one of more
    than about 10,000 values (a large template's context) over threads, whose hand-offs
    cost milliseconds on a busy CPU."""
    return float(np.einsum("i,i->", a, b))


def ncc(a: np.ndarray, b: np.ndarray) -> float:
    """Normalized cross-correlation of two patches of one size, in [-1, 1].

    The zero-mean, unit-norm patches' dot product (``TM_CCOEFF_NORMED`` at one place);
    0 when either is constant. :mod:`fgam.matcher` computes the same over whole images.

    Examples
    --------
    >>> a = np.array([[0, 1], [2, 3]], np.uint8)
    >>> ncc(a, 2 * a + 7), ncc(a, 3 - a), ncc(a, np.ones((2, 2)))
    (1.0, -1.0, 0.0)
    """
    return ncc_with_unit(a, unit_vector(b))


def _crop_centre(a: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    top, left = (a.shape[0] - shape[0]) // 2, (a.shape[1] - shape[1]) // 2
    return a[top : top + shape[0], left : left + shape[1]]


def _check_inputs(
    images, points, size
) -> tuple[list[np.ndarray], list[np.ndarray], tuple[int, int]]:
    if len(images) != len(points):
        raise InvalidArgument(f"got {len(images)} images but {len(points)} point arrays")
    if (
        len(size) != 2
        or not all(isinstance(v, (int, np.integer)) and not isinstance(v, bool) for v in size)
        or min(size) < 3
    ):
        raise InvalidArgument(f"size must be two integers >= 3 (height, width), got {size!r}")
    imgs, pts = [], []
    for k, (img, p) in enumerate(zip(images, points, strict=True)):
        img = np.asarray(img)
        if img.ndim != 2 or img.dtype != np.uint8 or img.size == 0:
            raise InvalidArgument(
                f"image {k}: expected a non-empty uint8 2-D array, got {img.dtype} {img.shape}"
            )
        p = np.asarray(p, dtype=np.float64)
        if p.size == 0:
            p = p.reshape(0, 2)
        if p.ndim != 2 or p.shape[1] != 2 or not np.all(np.isfinite(p)):
            raise InvalidArgument(
                f"points {k}: expected a finite (m, 2) array of (x, y), got {p.shape}"
            )
        imgs.append(img)
        pts.append(p)
    if sum(len(p) for p in pts) == 0:
        raise InvalidArgument(
            "no points: at least one labelled point is needed to build a template"
        )
    return imgs, pts, (int(size[0]), int(size[1]))


def find_orientations(
    images: Sequence[np.ndarray],
    points: Sequence[np.ndarray],
    size: tuple[int, int] = (40, 30),
    *,
    merge_ncc: float = 0.8,
    min_member_ncc: float = 0.3,
    min_count: int = 3,
    min_fraction: float = 0.05,
    max_iter: int = 10,
) -> list[OrientationTemplate]:
    """Discover the tip orientations present and build one template for each.

    Parameters
    ----------
    images : sequence of numpy.ndarray
        uint8 2-D images.
    points : sequence of array_like
        For each image, an ``(m_i, 2)`` array of labelled ``(x, y)`` points.
    size : tuple of int
        ``(h, w)`` of a template in the reference frame.
    merge_ncc, min_member_ncc, min_count, min_fraction, max_iter
        The rules of the module docstring.

    Returns
    -------
    list of OrientationTemplate
        Ordered by decreasing number of members, ties by transform index.

    Raises
    ------
    ValueError
        If the inputs are malformed or hold no point.
    """
    imgs, pts, size = _check_inputs(images, points, size)
    s = max(size)
    patches, owners = [], []
    for k, (img, p) in enumerate(zip(imgs, pts, strict=True)):
        src = img.astype(np.float32)
        for j, xy in enumerate(p):
            patches.append(cut_patch(src, xy, (s, s)))
            owners.append((k, j))
    stack = np.stack(patches).astype(np.float64)  # (n, s, s)
    n = len(stack)
    z = _normalized(stack)  # (n, s*s)
    variants = np.stack([_normalized(np.stack([_dihedral(q, t) for q in stack])) for t in range(8)])

    # Medoid over at most 256 evenly spaced candidates.
    cand = np.unique(np.linspace(0, n - 1, min(n, 256)).round().astype(int))
    sims = np.einsum("tcd,nd->tcn", variants[:, cand], z).max(axis=0)
    reference = stack[cand[int(np.argmax(sims.sum(axis=1)))]]

    inverse = [_inverse(t) for t in range(8)]
    assign = np.full(n, -1)
    for _ in range(max_iter):
        refs = _normalized(np.stack([_dihedral(reference, t) for t in range(8)]))
        new = np.argmax(z @ refs.T, axis=1)
        if np.array_equal(new, assign):
            break
        assign = new
        aligned = np.stack([_dihedral(stack[i], inverse[assign[i]]) for i in range(n)])
        reference = aligned.mean(axis=0)

    # Crop shape in the reference frame: the long side runs across the tips' mirror axis.
    axis_horizontal = ncc(reference, reference[::-1]) >= ncc(reference, reference[:, ::-1])
    ref_shape = size if (size[0] >= size[1]) == axis_horizontal else (size[1], size[0])

    groups = {int(t): list(np.flatnonzero(assign == t)) for t in np.unique(assign)}
    order = sorted(groups, key=lambda t: (-len(groups[t]), t))
    merged: list[tuple[int, list[int]]] = []
    for t in order:
        mean = stack[groups[t]].mean(axis=0)
        for entry in merged:
            if ncc(stack[entry[1]].mean(axis=0), mean) >= merge_ncc:
                entry[1].extend(groups[t])
                break
        else:
            merged.append((t, list(groups[t])))

    threshold = max(int(min_count), math.ceil(min_fraction * n))
    results = []
    for t, members in merged:
        mean = stack[members].mean(axis=0)
        member_ncc = _normalized(stack[members]) @ _normalized(mean[None])[0]
        kept = [m for m, c in zip(members, member_ncc, strict=True) if c >= min_member_ncc]
        kept = kept or members
        if len(kept) < threshold:
            continue
        shape = _dihedral(np.empty(ref_shape), t).shape
        turned = _turned_templates(imgs, pts, owners, kept, shape, threshold)
        if turned:
            results.extend((len(m), t, tmpl, m, score, a) for tmpl, m, score, a in turned)
            continue
        mean = stack[kept].mean(axis=0)
        template = _crop_centre(mean, shape)
        tmpl_u8 = np.clip(np.rint(template), 0, 255).astype(np.uint8)
        cuts = np.stack([_crop_centre(stack[m], shape) for m in kept])
        score = float(np.mean(_normalized(cuts) @ _normalized(template[None])[0]))
        results.append((len(kept), t, tmpl_u8, tuple(owners[m] for m in sorted(kept)), score, 0.0))
    if not results:
        t, members = max(merged, key=lambda e: len(e[1]))
        mean = stack[members].mean(axis=0)
        template = _crop_centre(mean, _dihedral(np.empty(ref_shape), t).shape)
        cuts = np.stack([_crop_centre(stack[m], template.shape) for m in members])
        score = float(np.mean(_normalized(cuts) @ _normalized(template[None])[0]))
        tmpl_u8 = np.clip(np.rint(template), 0, 255).astype(np.uint8)
        members_of = tuple(owners[m] for m in sorted(members))
        results.append((len(members), t, tmpl_u8, members_of, score, 0.0))
    results.sort(key=lambda r: (-r[0], r[1], r[5]))
    return [
        OrientationTemplate(np.ascontiguousarray(r[2]), int(r[1]), r[3], r[4], float(r[5]))
        for r in results
    ]


def _turned_templates(
    imgs: list[np.ndarray],
    pts: list[np.ndarray],
    owners: list[tuple[int, int]],
    kept: list[int],
    shape: tuple[int, int],
    threshold: int,
) -> list[tuple[np.ndarray, tuple[tuple[int, int], ...], float, float]]:
    """The turned templates of one orientation (step 7 of the module docstring): for each
    angle, ``(template, members, mean NCC of the members with it, angle)``; empty where
    its members turn by :data:`TURN_SPREAD` or less, or too few of them to split."""
    if len(kept) < 2 * threshold:
        return []
    side = int(math.ceil(math.hypot(*shape))) + 2  # a turned crop stays inside the patch
    floats = {k: imgs[k].astype(np.float32) for k in sorted({owners[m][0] for m in kept})}
    patches = np.stack(
        [cut_patch(floats[k], pts[k][j], (side, side)) for k, j in (owners[m] for m in kept)]
    ).astype(np.float64)
    turns, mean = _member_turns(patches, shape)
    if float(np.std(turns)) <= TURN_SPREAD:
        return []
    lo, hi = np.percentile(turns, [5, 95])
    centres = np.linspace(lo, hi, int(round((hi - lo) / TURN_BIN)) + 1)
    nearest = np.argmin(np.abs(turns[:, None] - centres[None]), axis=1)
    out = []
    for b, angle in enumerate(centres):
        group = np.flatnonzero(nearest == b)  # positions in `kept`, ascending
        if len(group) < threshold:
            continue
        template = _centre_cut(_turned(mean, angle), shape)
        cuts = np.stack([_centre_cut(patches[i], shape) for i in group])
        score = float(np.mean(_normalized(cuts) @ _normalized(template[None])[0]))
        tmpl_u8 = np.ascontiguousarray(np.clip(np.rint(template), 0, 255).astype(np.uint8))
        members = tuple(sorted(owners[kept[i]] for i in group))
        out.append((tmpl_u8, members, score, float(angle)))
    return out


def build_templates(
    images: Sequence[np.ndarray], points: Sequence[np.ndarray], size: tuple[int, int] = (40, 30)
) -> list[np.ndarray]:
    """Average the labelled tips into uint8 templates, one per orientation present.

    Parameters
    ----------
    images : sequence of numpy.ndarray
        uint8 2-D images.
    points : sequence of array_like
        For each image, an ``(m_i, 2)`` float array of labelled ``(x, y)`` points.
    size : tuple of int
        ``(h, w)`` of the template; a quarter-turned orientation gets ``(w, h)``.

    Returns
    -------
    list of numpy.ndarray
        The templates, most frequent orientation first (see :func:`find_orientations`).
        The labelled point is the template centre ``((w - 1) / 2, (h - 1) / 2)``.

    Examples
    --------
    >>> import numpy as np
    >>> img = np.zeros((64, 64), np.uint8); img[16:48, 10:33] = 200
    >>> [t.shape for t in build_templates([img] * 3, [[(32.5, 31.5)]] * 3)]
    [(40, 30)]
    """
    return [o.template for o in find_orientations(images, points, size)]
