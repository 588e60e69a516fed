"""Synthetic labelled scenes of welding jobs, in several families and looks.

The factory images of the paper are confidential, so fgam renders its own: 8-bit grayscale
``1024 x 1280`` images, two labelled weld points each, as a camera above the job would see
them. Each *family* is another job, with its own parts, surfaces, distractors, light and
camera:

- ``shelf`` (:mod:`fgam.scenes.shelf`): two rods ending against a sleeve, ring light; the
  bundled model's dataset.
- ``plate`` (:mod:`fgam.scenes.plate`): rods, flat bars or square tubes ending against the
  edge of a plate, a tube or an angle bracket on a welding table, under a directional light.

Each family has two *looks*: ``standard``, and ``harsh`` with more distractors, stronger
light gradients and vignetting, more blur and noise, and a glare in most scenes.

Every shape is drawn from its exact signed distance with a one-pixel box filter (coverage
``clip(0.5 - d, 0, 1)``, pixel centres at integers), so an edge sits where the geometry puts
it to a small fraction of a pixel and the labels are sub-pixel exact. The labelled point is
the middle of a part's end face where it meets what it is welded to. The boxes are drawn as
a person draws them in a labelling tool: loose, of varying size, their centres off the point.

Everything an image shows is a function of ``(seed, index)`` alone (:func:`scene_rng`),
with the family, the look and the glare share.
"""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path

import cv2
import numpy as np

from fgam._progress import progress
from fgam.dataset import CATEGORY, Annotation, Dataset, ImageRecord, save_coco, split_paths
from fgam.errors import InvalidArgument, InvalidOutput
from fgam.imageio import write_image
from fgam.scenes import plate, shelf
from fgam.scenes._scene import IMAGE_SIZE, SIDES, Scene, SceneLabel, check_glare, scene_rng

__all__ = [
    "IMAGE_SIZE",
    "SIDES",
    "FAMILIES",
    "LOOKS",
    "GLARE_DEFAULT",
    "SceneLabel",
    "Scene",
    "scene_rng",
    "check_glare",
    "default_glare",
    "render_scene",
    "as_camera",
    "write_synthetic_dataset",
]

_FAMILY_MODULES = {"shelf": shelf, "plate": plate}

FAMILIES = tuple(_FAMILY_MODULES)
"""The scene families; the first is the default."""

LOOKS = ("standard", "harsh")
"""The looks every family has; the first is the default."""

GLARE_DEFAULT = shelf.LOOKS["standard"].glare
"""Default share of scenes with an overexposed glare (the bundled model's dataset has it)."""


def _check_choice(name: str, value: str, choices: tuple[str, ...]) -> str:
    if value not in choices:
        raise InvalidArgument(f"{name} must be one of {', '.join(choices)}, got {value!r}")
    return value


def default_glare(family: str = "shelf", look: str = "standard") -> float:
    """The share of scenes with a glare that `family` draws in `look` unless told otherwise."""
    _check_choice("family", family, FAMILIES)
    _check_choice("look", look, LOOKS)
    return float(_FAMILY_MODULES[family].LOOKS[look].glare)


def render_scene(
    rng: np.random.Generator,
    size: tuple[int, int] = IMAGE_SIZE,
    *,
    family: str = "shelf",
    look: str = "standard",
    glare: float | None = None,
) -> Scene:
    """Render one scene.

    Parameters
    ----------
    rng : numpy.random.Generator
        Source of every random choice (see :func:`scene_rng`).
    size : tuple of int
        ``(height, width)``; the default is the camera's ``(1024, 1280)``. Smaller sizes
        (at least 400 x 400) are for tests.
    family : str
        One of :data:`FAMILIES`.
    look : str
        One of :data:`LOOKS`.
    glare : float, optional
        Probability, in ``[0, 1]``, that the scene gets an overexposed glare; by default
        the look's (:func:`default_glare`; 0.05 for the standard shelf). One uniform draw
        ``u`` decides (glare if ``u < glare``), so a scene whose decision is the same under
        two values of `glare` is the same image under both: raising `glare` adds glares and
        leaves the other scenes as they are.

    Returns
    -------
    Scene
        The uint8 image, its two labelled points with their boxes, and where the
        distractor part ends are.

    Raises
    ------
    ValueError
        For an unknown family or look, a glare outside ``[0, 1]``, or a size outside 400
        to 8192 px a side.
    """
    glare = default_glare(family, look) if glare is None else check_glare(glare)
    h, w = _check_size(size)
    module = _FAMILY_MODULES[family]
    scene = module.render(rng, (h, w), module.LOOKS[look], glare)
    return dataclasses.replace(scene, family=family, look=look)


def _check_size(size: tuple[int, int]) -> tuple[int, int]:
    """`size` as ``(h, w)``; ValueError unless both lie from 400 to 8192 px (the largest
    image :func:`fgam.imageio.read_image` reads is 8192 x 8192)."""
    h, w = int(size[0]), int(size[1])
    if not (400 <= h <= 8192 and 400 <= w <= 8192):
        raise InvalidArgument(
            f"size must be at least (400, 400) and at most (8192, 8192), got {size}"
        )
    return h, w


def as_camera(
    image: np.ndarray, points: np.ndarray, scale: float
) -> tuple[np.ndarray, np.ndarray, tuple[float, float]]:
    """`image` and its `points` as a camera `scale` times as fine would see them.

    The image is resized to ``round(scale * size)`` (area averaging when shrinking,
    bilinear when enlarging) and the points move with its pixels (pixel centres at
    integers: ``x' = (x + 0.5) * s - 0.5`` on each axis).

    Returns
    -------
    image : numpy.ndarray
        The resized image.
    points : numpy.ndarray
        ``(m, 2)`` float64, the mapped points.
    factors : (float, float)
        The exact ``(sx, sy)`` of the resize (box sides scale by them).

    Examples
    --------
    >>> img, pts, f = as_camera(np.zeros((10, 20), np.uint8), np.array([[4.5, 2.0]]), 2.0)
    >>> img.shape, pts.tolist(), f
    ((20, 40), [[9.5, 4.5]], (2.0, 2.0))
    """
    h, w = image.shape[:2]
    nw, nh = max(1, round(w * scale)), max(1, round(h * scale))
    interp = cv2.INTER_AREA if scale < 1 else cv2.INTER_LINEAR
    out = cv2.resize(image, (nw, nh), interpolation=interp)
    sx, sy = nw / w, nh / h
    pts = np.asarray(points, np.float64).reshape(-1, 2)
    mapped = np.column_stack([(pts[:, 0] + 0.5) * sx - 0.5, (pts[:, 1] + 0.5) * sy - 0.5])
    return out, mapped, (sx, sy)


def write_synthetic_dataset(
    out_dir: str | os.PathLike,
    n: int,
    seed: int,
    *,
    show_progress: bool = False,
    size: tuple[int, int] = IMAGE_SIZE,
    family: str = "shelf",
    look: str = "standard",
    glare: float | None = None,
) -> Path:
    """Render `n` scenes into ``out_dir/images/NNNN.png`` and write ``out_dir/annotations.json``.

    Parameters
    ----------
    out_dir : path
        Output folder (created if needed). Existing files of the same names are replaced;
        an existing ``annotations.json`` is removed before the first image is written, so
        that an interrupted run leaves no labels out of step with its images, and so are
        the files ``fgam split`` made from it by default (:func:`fgam.dataset.split_paths`).
    n : int
        Number of images (at least 1).
    seed : int
        Non-negative seed; image ``i`` depends only on ``(seed, i)`` (and the options).
    show_progress : bool
        Draw a progress bar on stderr.
    size : tuple of int
        ``(height, width)`` of the images (the camera's by default).
    family, look : str
        The scene family and look (see :func:`render_scene`).
    glare : float, optional
        Share of scenes with an overexposed glare, in ``[0, 1]`` (default: the look's).

    Returns
    -------
    pathlib.Path
        The COCO keypoints JSON written (category ``"joint"``, keypoints ``["tip"]``). Its
        ``info`` block names the family, look and glare share where they are not the
        defaults.
    """
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
        raise InvalidArgument(f"n must be a positive integer, got {n!r}")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise InvalidArgument(f"seed must be a non-negative integer, got {seed!r}")
    look_glare = default_glare(family, look)
    glare = look_glare if glare is None else check_glare(glare)
    _check_size(size)  # before any folder is made
    out = Path(out_dir)
    for folder in (out, out / "images"):
        if folder.exists() and not folder.is_dir():
            raise InvalidOutput(f"{str(folder)!r} is a file, not a folder to write images in")
    (out / "images").mkdir(parents=True, exist_ok=True)
    # The labels of the images about to be replaced, and the split files made from them.
    for stale in (out / "annotations.json", *split_paths(out / "annotations.json")):
        stale.unlink(missing_ok=True)
    records = []
    ann_id = 1
    for i in progress(range(n), desc="synth", enabled=show_progress):
        scene = render_scene(scene_rng(int(seed), i), size, family=family, look=look, glare=glare)
        name = f"images/{i:04d}.png"
        write_image(out / name, scene.image, (cv2.IMWRITE_PNG_COMPRESSION, 1))
        anns = []
        for lab in scene.labels:
            anns.append(Annotation(ann_id, i + 1, CATEGORY["id"], lab.bbox, lab.point))
            ann_id += 1
        records.append(ImageRecord(i + 1, name, size[0], size[1], tuple(anns)))
    dataset = Dataset(out, records, [dict(CATEGORY)])
    info = {"description": f"fgam.synth scenes, seed {int(seed)}", "seed": int(seed), "n": int(n)}
    if family != FAMILIES[0]:
        info["family"] = family
    if look != LOOKS[0]:
        info["look"] = look
    if glare != look_glare:
        info["glare"] = glare
    return save_coco(dataset, out / "annotations.json", info=info)
