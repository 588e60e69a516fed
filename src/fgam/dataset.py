"""COCO keypoints datasets: load and check, save, split.

The format is the one CVAT and Label Studio export: ``images`` (``id``, ``file_name``
relative to the JSON file's folder, or as CVAT exports them to ``images/<subset>/`` beside
its ``annotations/`` folder; ``height``, ``width``), ``annotations`` (``id``, ``image_id``,
``category_id``, ``bbox`` ``[x, y, w, h]`` = the ROI, ``keypoints`` ``[x, y, v]`` = the one
point inside it) and ``categories`` (e.g. ``{"id": 1, "name": "joint", "keypoints":
["tip"]}``). Points follow OpenCV: ``x`` = column, ``y`` = row, pixel centres at integers,
sub-pixel floats allowed; boxes are in the same frame.

:func:`load_coco` checks everything before anything is trained and raises one
:class:`~fgam.errors.DatasetError` listing every problem it found, each naming the image
(id and file name) and the annotation id. It rejects:

* a file that is not JSON, or lacks the ``images``, ``annotations`` or ``categories`` lists;
* an image record with a missing, non-integer or duplicate ``id``, an empty or duplicate
  ``file_name``, a non-positive ``height``/``width``; an image file that is missing or that
  OpenCV cannot read, or whose size differs from the record;
* a category with a duplicate id, or that an annotation uses and that does not declare
  exactly one keypoint (fgam locates one point per ROI);
* an annotation with a missing, non-integer or duplicate ``id``, an unknown ``image_id``
  or ``category_id``, a ``bbox`` that is not 4 finite numbers, has a non-positive size or
  leaves the image (beyond a 0.5 px tolerance for rounding), ``keypoints`` that are not
  3 finite numbers per declared keypoint, a point outside its box or the image, or a
  visibility ``v = 0``: an unlabelled point cannot be a training target, so it is an error
  rather than silently dropped (``v = 1``, labelled but occluded, and ``v = 2`` are kept).

Images without annotations are allowed (scenes with nothing to find).

Image files are read with OpenCV and returned as uint8 2-D arrays: colour is converted to
grey; 16-bit images are scaled as ``round(v * 255 / (2**b - 1))`` by one bit depth ``b``
for the whole dataset, :attr:`Dataset.bit_depth`, which :func:`load_coco` finds as it
checks the files: the camera depth (10, 12, 14 or 16; :func:`fgam.imageio.camera_bit_depth`)
that holds the most bits any of its 16-bit images uses (:func:`fgam.imageio.used_bit_depth`).
So 10-, 12- and 16-bit data fill the 8-bit range, and one camera's images keep one gain:
the detector sees grey levels as they are (``I / 255``), and the clip level of the
safeguards is a grey level, so a gain that changed with each image's brightest pixel
would change what both see. A model keeps the depth it was trained at (``bit_depth`` in
``fgam.json``) and reads 16-bit images at it (:func:`fgam.imageio.to_uint8`: a value
beyond it is clipped). Rounding loses less than half a grey level.
"""

from __future__ import annotations

import json
import math
import os
from collections import Counter
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from fgam._atomic import atomic_write_text
from fgam.errors import DatasetError, InvalidArgument, InvalidImage
from fgam.imageio import camera_bit_depth, read_gray, read_image, used_bit_depth
from fgam.types import is_finite_number

__all__ = [
    "CATEGORY",
    "Annotation",
    "ImageRecord",
    "Dataset",
    "load_coco",
    "save_coco",
    "REVIEW_DESCRIPTION",
    "check_not_review",
    "merge_datasets",
    "split_dataset",
    "split_paths",
]

CATEGORY: dict[str, Any] = {"id": 1, "name": "joint", "keypoints": ["tip"], "skeleton": []}
"""The category fgam writes: a weld joint with one keypoint, its tip."""

_BOX_TOLERANCE = 0.5


@dataclass(frozen=True)
class Annotation:
    """One ROI with its point of interest.

    Attributes
    ----------
    id, image_id, category_id : int
        COCO ids.
    bbox : tuple of float
        COCO ``(x, y, w, h)`` of the ROI.
    point : tuple of float
        ``(x, y)`` of the point (pixel centres at integers).
    visibility : int
        COCO keypoint visibility, 1 (occluded) or 2 (visible).
    """

    id: int
    image_id: int
    category_id: int
    bbox: tuple[float, float, float, float]
    point: tuple[float, float]
    visibility: int = 2


@dataclass(frozen=True)
class ImageRecord:
    """One image of a dataset and its annotations.

    Attributes
    ----------
    id : int
        COCO image id.
    file_name : str
        Path relative to the dataset root (the JSON file's folder), ``/``-separated.
    height, width : int
        Image size in pixels.
    annotations : tuple of Annotation
        The ROIs of this image, in file order.
    """

    id: int
    file_name: str
    height: int
    width: int
    annotations: tuple[Annotation, ...] = ()


@dataclass
class Dataset:
    """A checked COCO keypoints dataset.

    Attributes
    ----------
    root : pathlib.Path
        Folder that ``file_name`` values are relative to.
    images : list of ImageRecord
        The images, in file order.
    categories : list of dict
        The COCO categories as found in the file.
    info : dict
        The COCO ``info`` block (empty if the file had none).
    bit_depth : int or None
        The bits per pixel that 16-bit images are read at (see the module docstring):
        its camera's, as :func:`load_coco` found it from its 16-bit files, or a model's;
        None where it holds no 16-bit file or its files were not read (each 16-bit image
        then at its own).
    """

    root: Path
    images: list[ImageRecord]
    categories: list[dict]
    info: dict = field(default_factory=dict)
    bit_depth: int | None = None

    def path(self, rec: ImageRecord) -> Path:
        """The file of `rec`."""
        return Path(self.root) / rec.file_name

    def read(self, rec: ImageRecord) -> np.ndarray:
        """Read the image of `rec` as uint8 2-D (see the module docstring for conversions).

        Raises
        ------
        InvalidImage
            If the file cannot be read or its size differs from the record.
        """
        img = read_image(self.path(rec), self.bit_depth)
        if img.shape != (rec.height, rec.width):
            raise InvalidImage(
                f"image {rec.id} {rec.file_name!r}: file is {img.shape[1]}x{img.shape[0]} "
                f"(WxH), the dataset says {rec.width}x{rec.height}"
            )
        return img

    def points(self, rec: ImageRecord) -> np.ndarray:
        """The points of `rec` as a float64 ``(m, 2)`` array of ``(x, y)``."""
        return np.array([a.point for a in rec.annotations], np.float64).reshape(-1, 2)

    def visible(self) -> Dataset:
        """The dataset without its occluded labels (COCO visibility 1), or itself where it
        has none, or where every label is occluded (an export that marks them all so).

        What a tip looks like (templates, the refiner, the safeguards' floors) is learned
        from the tips that can be seen; every label still trains the detector and the
        accept rule.
        """
        labels = [a for r in self.images for a in r.annotations]
        if all(a.visibility == 2 for a in labels) or all(a.visibility != 2 for a in labels):
            return self
        images = [
            replace(r, annotations=tuple(a for a in r.annotations if a.visibility == 2))
            for r in self.images
        ]
        return replace(self, images=images)

    def usual_label_count(self) -> int:
        """How many points an image of this line shows: the most common count among the
        images that hold any (0 where none does)."""
        counts = Counter(len(r.annotations) for r in self.images if r.annotations)
        return counts.most_common(1)[0][0] if counts else 0

    def __len__(self) -> int:
        return len(self.images)


#: Two labels of one image this close (px) are one joint labelled twice.
DUPLICATE_PX = 2.0


def _is_int(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _image_tag(img: dict | None, image_id: Any = None) -> str:
    if img is None:
        return f"image {image_id!r} (unknown)"
    return f"image {img.get('id')!r} {str(img.get('file_name'))!r}"


def image_root(path: Path, names: list[Any]) -> Path:
    """The folder that a COCO file's ``file_name`` values are relative to: its own, or,
    as CVAT exports, ``../images/<subset>`` or ``../images`` beside its ``annotations/``
    folder, where the images lie there and not beside the file.

    The folder that holds the most of the first :data:`ROOT_SAMPLE` names wins; the
    file's own folder where none holds more.
    """
    own = path.parent
    sample = [n for n in names if isinstance(n, str) and n][:ROOT_SAMPLE]
    images = own.parent / "images"
    if own.name != "annotations" or not sample or not images.is_dir():
        return own
    subset = path.stem.rsplit("_", 1)[-1]  # person_keypoints_<subset>.json
    best, found = own, sum((own / n).is_file() for n in sample)
    for folder in (images / subset, images):
        n = sum((folder / name).is_file() for name in sample)
        if n > found:
            best, found = folder, n
    return best


#: Image names :func:`image_root` looks for in each folder it tries.
ROOT_SAMPLE = 20


def load_coco(path: str | os.PathLike, check_files: bool = True) -> Dataset:
    """Load a COCO keypoints JSON file and check all of it.

    Parameters
    ----------
    path : path
        The JSON file; ``file_name`` values are relative to its folder (or to the images
        folder of a CVAT export, :func:`image_root`).
    check_files : bool
        Also open every image file and compare its size with the record (the default),
        and find the dataset's ``bit_depth``.

    Returns
    -------
    Dataset

    Raises
    ------
    DatasetError
        Listing every problem found (see the module docstring), each naming the image
        (id and file name) and the annotation id concerned.
    """
    path = Path(path)
    try:
        doc = json.loads(path.read_text(encoding="utf-8-sig"))  # a BOM is allowed
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise DatasetError([f"{path}: cannot read the JSON file: {exc}"]) from exc
    if not isinstance(doc, dict):
        raise DatasetError([f"{path}: the top level must be a JSON object"])
    problems: list[str] = []
    depth: int | None = None  # the largest bit depth a 16-bit file uses
    lists = {}
    for key in ("images", "annotations", "categories"):
        value = doc.get(key)
        if not isinstance(value, list):
            problems.append(f"{path}: '{key}' must be a list, got {type(value).__name__}")
            value = []
        lists[key] = value
    root = image_root(path, [i.get("file_name") for i in lists["images"] if isinstance(i, dict)])

    categories: dict[int, dict] = {}
    for i, cat in enumerate(lists["categories"]):
        if not isinstance(cat, dict) or not _is_int(cat.get("id")):
            problems.append(f"category #{i}: needs an integer 'id'")
            continue
        if cat["id"] in categories:
            problems.append(f"category {cat['id']}: duplicate category id")
            continue
        categories[cat["id"]] = cat

    images: dict[int, dict] = {}
    names: dict[str, Any] = {}
    for i, img in enumerate(lists["images"]):
        if not isinstance(img, dict):
            problems.append(f"image #{i}: not a JSON object")
            continue
        tag = _image_tag(img)
        if not _is_int(img.get("id")):
            problems.append(f"{tag}: 'id' must be an integer")
            continue
        if img["id"] in images:
            problems.append(f"{tag}: duplicate image id (also {_image_tag(images[img['id']])})")
            continue
        ok = True
        name = img.get("file_name")
        if not isinstance(name, str) or not name:
            problems.append(f"{tag}: 'file_name' must be a non-empty string")
            ok = False
        elif name in names:
            problems.append(f"{tag}: duplicate file_name (also image {names[name]!r})")
        else:
            names[name] = img["id"]
        for key in ("height", "width"):
            value = img.get(key)
            if isinstance(value, float) and value.is_integer():  # 1024.0, as some tools write
                img[key] = value = int(value)
            if not _is_int(value) or value <= 0:
                problems.append(f"{tag}: '{key}' must be a positive integer, got {value!r}")
                ok = False
        images[img["id"]] = img
        if ok and check_files:
            try:
                arr = read_gray(root / name)
            except InvalidImage as exc:
                posix, hint = name.replace("\\", "/"), ""
                if posix != name and (root / posix).is_file():  # a Windows export's name
                    hint = f" (file names are '/'-separated: {posix!r} exists)"
                problems.append(f"{tag}: {exc}{hint}")
                continue
            if arr.dtype == np.uint16:
                depth = max(depth or 8, used_bit_depth(arr))
            if arr.shape != (img["height"], img["width"]):
                problems.append(
                    f"{tag}: file is {arr.shape[1]}x{arr.shape[0]} (WxH), "
                    f"the record says {img['width']}x{img['height']}"
                )

    used_categories: set[int] = set()
    ann_ids: set[Any] = set()
    per_image: dict[int, list[Annotation]] = {k: [] for k in images}
    for i, ann in enumerate(lists["annotations"]):
        if not isinstance(ann, dict):
            problems.append(f"annotation #{i}: not a JSON object")
            continue
        img = images.get(ann.get("image_id")) if _is_int(ann.get("image_id")) else None
        tag = f"{_image_tag(img, ann.get('image_id'))}, annotation {ann.get('id')!r}"
        ok = True
        if not _is_int(ann.get("id")):
            problems.append(f"{tag}: 'id' must be an integer")
            ok = False
        elif ann["id"] in ann_ids:
            problems.append(f"{tag}: duplicate annotation id")
            ok = False
        else:
            ann_ids.add(ann["id"])
        if img is None:
            problems.append(f"{tag}: unknown image_id {ann.get('image_id')!r}")
            ok = False
        cat_id = ann.get("category_id")
        cat = categories.get(cat_id) if _is_int(cat_id) else None
        n_kp = None
        if cat is None:
            problems.append(f"{tag}: unknown category_id {cat_id!r}")
            ok = False
        else:
            used_categories.add(cat_id)
            declared = cat.get("keypoints")
            n_kp = len(declared) if isinstance(declared, list) else None
        bbox = ann.get("bbox")
        if not (isinstance(bbox, list) and len(bbox) == 4 and all(map(is_finite_number, bbox))):
            problems.append(f"{tag}: 'bbox' must be 4 finite numbers [x, y, w, h], got {bbox!r}")
            ok = False
            bbox = None
        elif bbox[2] <= 0 or bbox[3] <= 0:
            hint = ""
            if bbox[2] == 0 and bbox[3] == 0:  # what a point labelled without a box exports
                hint = (
                    " (a point labelled without a box?): draw a box around each tip, the"
                    " ROI the detector learns to find"
                )
            problems.append(f"{tag}: bbox {bbox} has a non-positive width or height{hint}")
            ok = False
            bbox = None
        elif img is not None and _is_int(img.get("width")) and _is_int(img.get("height")):
            t = _BOX_TOLERANCE
            if (
                bbox[0] < -t
                or bbox[1] < -t
                or bbox[0] + bbox[2] > img["width"] + t
                or bbox[1] + bbox[3] > img["height"] + t
            ):
                problems.append(
                    f"{tag}: bbox {bbox} leaves the {img['width']}x{img['height']} image"
                )
                ok = False
                bbox = None
        kps = ann.get("keypoints")
        point = None
        vis = 2
        if not (isinstance(kps, list) and kps and len(kps) % 3 == 0):
            problems.append(f"{tag}: 'keypoints' must be a list [x, y, v], got {kps!r}")
            ok = False
        elif not all(is_finite_number(v) for v in kps):
            problems.append(f"{tag}: 'keypoints' must be finite numbers, got {kps!r}")
            ok = False
        elif n_kp is not None and len(kps) != 3 * n_kp:
            problems.append(
                f"{tag}: {len(kps) // 3} keypoint(s), category {cat_id} declares {n_kp}"
            )
            ok = False
        elif len(kps) != 3:
            problems.append(f"{tag}: {len(kps) // 3} keypoints, fgam needs exactly one")
            ok = False
        else:
            x, y, v = kps
            if v not in (0, 1, 2):
                problems.append(f"{tag}: keypoint visibility must be 0, 1 or 2, got {v!r}")
                ok = False
            elif v == 0:
                problems.append(f"{tag}: keypoint is not labelled (v = 0)")
                ok = False
            vis = int(v)
            point = (float(x), float(y))
            in_image = True
            if img is not None and _is_int(img.get("width")) and _is_int(img.get("height")):
                if not (-0.5 <= x <= img["width"] - 0.5 and -0.5 <= y <= img["height"] - 0.5):
                    problems.append(
                        f"{tag}: keypoint ({x}, {y}) is outside the "
                        f"{img['width']}x{img['height']} image"
                    )
                    ok = in_image = False
            # A box already rejected, or a point outside the image, says enough.
            if (
                in_image
                and bbox is not None
                and not (bbox[0] <= x <= bbox[0] + bbox[2] and bbox[1] <= y <= bbox[1] + bbox[3])
            ):
                problems.append(f"{tag}: keypoint ({x}, {y}) is outside its bbox {bbox}")
                ok = False
        if ok:
            per_image[img["id"]].append(
                Annotation(
                    id=ann["id"],
                    image_id=img["id"],
                    category_id=cat_id,
                    bbox=tuple(float(v) for v in bbox),
                    point=point,
                    visibility=vis,
                )
            )

    for anns in per_image.values():  # one joint labelled twice
        for i, a in enumerate(anns):
            for b in anns[i + 1 :]:
                if math.dist(a.point, b.point) <= DUPLICATE_PX:
                    problems.append(
                        f"{_image_tag(images[a.image_id])}: annotations {a.id} and {b.id} "
                        f"label the same point {a.point} (within {DUPLICATE_PX} px): one "
                        "joint labelled twice?"
                    )

    for cat_id in sorted(used_categories):
        declared = categories[cat_id].get("keypoints")
        if not isinstance(declared, list) or len(declared) != 1:
            problems.append(
                f"category {cat_id}: declares keypoints {declared!r}; fgam needs exactly one"
            )

    if problems:
        raise DatasetError(problems)
    records = [
        ImageRecord(
            id=img["id"],
            file_name=img["file_name"],
            height=img["height"],
            width=img["width"],
            annotations=tuple(per_image[img["id"]]),
        )
        for img in images.values()
    ]
    info = doc.get("info") if isinstance(doc.get("info"), dict) else {}
    depth = None if depth is None else camera_bit_depth(depth)
    return Dataset(root, records, list(categories.values()), dict(info), depth)


def _relative_name(dataset: Dataset, rec: ImageRecord, folder: Path) -> str:
    target = os.path.abspath(dataset.path(rec))
    return Path(os.path.relpath(target, os.path.abspath(folder))).as_posix()


def save_coco(dataset: Dataset, path: str | os.PathLike, info: dict | None = None) -> Path:
    """Write `dataset` as COCO keypoints JSON to `path`, atomically.

    Each ``file_name`` is rewritten relative to the folder of `path`, so the file may be
    saved anywhere and still find its images. Points are written with visibility from
    the annotation and boxes as given; ``area`` is ``w * h``.

    Parameters
    ----------
    dataset : Dataset
    path : path
        Output JSON file; its folder is created if needed.
    info : dict, optional
        COCO ``info`` block; by default the dataset's own.

    Returns
    -------
    pathlib.Path
        `path`.
    """
    path = Path(path)
    folder = path.parent
    images, annotations = [], []
    for rec in dataset.images:
        images.append(
            {
                "id": rec.id,
                "file_name": _relative_name(dataset, rec, folder),
                "height": rec.height,
                "width": rec.width,
            }
        )
        for a in rec.annotations:
            x, y, w, h = (float(v) for v in a.bbox)
            annotations.append(
                {
                    "id": a.id,
                    "image_id": rec.id,
                    "category_id": a.category_id,
                    "bbox": [x, y, w, h],
                    "area": w * h,
                    "iscrowd": 0,
                    "keypoints": [float(a.point[0]), float(a.point[1]), int(a.visibility)],
                    "num_keypoints": 1,
                }
            )
    doc = {
        "info": dict(dataset.info if info is None else info),
        "images": images,
        "annotations": annotations,
        "categories": [dict(c) for c in dataset.categories],
    }
    return atomic_write_text(path, json.dumps(doc, indent=1) + "\n")


def split_dataset(dataset: Dataset, n_test: int, seed: int) -> tuple[Dataset, Dataset]:
    """Split `dataset` at random into ``(train, test)`` with `n_test` images in test.

    The draw depends only on `seed` and the number of images; both parts keep the
    original order of their images and share the root and categories of `dataset`.

    Raises
    ------
    ValueError
        Unless ``1 <= n_test < len(dataset.images)`` (both parts must be non-empty).
    """
    n = len(dataset.images)
    if isinstance(n_test, bool) or not isinstance(n_test, (int, np.integer)):
        raise InvalidArgument(f"n_test must be an integer, got {n_test!r}")
    if not 1 <= n_test < n:
        raise InvalidArgument(f"n_test must be between 1 and {n - 1} for {n} images, got {n_test}")
    order = np.random.default_rng(seed).permutation(n)
    test_idx = set(int(i) for i in order[:n_test])
    parts = ([], [])
    for i, rec in enumerate(dataset.images):
        parts[i in test_idx].append(rec)
    return _with_images(dataset, parts[0]), _with_images(dataset, parts[1])


def split_paths(data: str | os.PathLike) -> tuple[Path, Path]:
    """The files ``fgam split`` writes for the dataset file `data` by default:
    ``<stem>-train.json`` and ``<stem>-test.json`` beside it."""
    stem = Path(data).with_suffix("")
    return Path(f"{stem}-train.json"), Path(f"{stem}-test.json")


REVIEW_DESCRIPTION = "fgam review: alarm images and their candidates, to correct"
"""The ``info.description`` of the COCO file ``fgam review`` writes: a file whose labels
are the model's own candidates, right and wrong, until a person corrects them."""


def check_not_review(dataset: Dataset, path: str | os.PathLike) -> None:
    """Refuse `dataset`, read from `path`, where it is the file ``fgam review`` wrote, not
    yet corrected: its labels are the model's candidates, wrong ones among them.

    Raises
    ------
    DatasetError
        Where its ``info.description`` is :data:`REVIEW_DESCRIPTION`.
    """
    if dataset.info.get("description") == REVIEW_DESCRIPTION:
        raise DatasetError(
            [
                f"{path}: this is fgam review's file of candidates, right and wrong, to "
                "correct: import it into CVAT or Label Studio, correct the boxes and points, "
                "and use the COCO keypoints file exported from there (`fgam merge` adds it "
                "to a training set)"
            ]
        )


def merge_datasets(
    datasets: Sequence[Dataset], root: str | os.PathLike, names: Sequence[str] | None = None
) -> Dataset:
    """One dataset of the images and labels of `datasets`, in their order.

    Image and annotation ids are numbered afresh from 1. Categories of the same name are
    one (the first dataset's id); a name new to the ones before gets the next free id.
    ``file_name`` values are made relative to `root` (the folder of the file it is to be
    saved in). `names` (one per dataset, e.g. its file) name them in the errors.

    Raises
    ------
    DatasetError
        One image file in more than one dataset, or twice in one, each named.
    """
    if not datasets:
        raise InvalidArgument("no dataset to merge")
    root = Path(root)
    categories: list[dict] = []
    by_name: dict[str, int] = {}
    images: list[ImageRecord] = []
    seen: dict[str, int] = {}  # image file -> the dataset (index) that holds it
    problems: list[str] = []
    ann_id = 1
    names = [f"dataset {n + 1}" for n in range(len(datasets))] if names is None else names
    for n, dataset in enumerate(datasets):
        ids = {}
        for cat in dataset.categories:
            name = str(cat.get("name"))
            if name not in by_name:
                by_name[name] = max((c["id"] for c in categories), default=0) + 1
                categories.append({**cat, "id": by_name[name]})
            ids[cat["id"]] = by_name[name]
        for rec in dataset.images:
            target = os.path.abspath(dataset.path(rec))
            if target in seen:
                problems.append(
                    f"{names[n]}: image {rec.id} {rec.file_name!r} is the file {target!r}, "
                    f"already in {names[seen[target]]}"
                )
                continue
            seen[target] = n
            anns = []
            for a in rec.annotations:
                anns.append(
                    replace(a, id=ann_id, image_id=len(images) + 1, category_id=ids[a.category_id])
                )
                ann_id += 1
            relative = Path(os.path.relpath(target, os.path.abspath(root))).as_posix()
            images.append(
                replace(rec, id=len(images) + 1, file_name=relative, annotations=tuple(anns))
            )
    if problems:
        raise DatasetError(problems)
    return Dataset(root, images, categories)


def _with_images(dataset: Dataset, images: Iterable[ImageRecord]) -> Dataset:
    return replace(dataset, images=list(images), categories=[dict(c) for c in dataset.categories])
