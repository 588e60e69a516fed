"""Tests of the COCO keypoints dataset loader, writer and splitter (fgam.dataset)."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from fgam.dataset import (
    CATEGORY,
    Annotation,
    Dataset,
    ImageRecord,
    load_coco,
    save_coco,
    split_dataset,
)
from fgam.errors import DatasetError, InvalidImage
from fgam.imageio import read_image

H, W = 40, 50


def _write_images(folder: Path, n: int) -> list[str]:
    (folder / "img").mkdir(parents=True, exist_ok=True)
    names = []
    for i in range(n):
        img = np.full((H, W), 10 * i, np.uint8)
        img[5:20, 10:30] = 200
        name = f"img/{i}.png"
        assert cv2.imwrite(str(folder / name), img)
        names.append(name)
    return names


def _doc(names: list[str]) -> dict:
    images = [{"id": i + 1, "file_name": n, "height": H, "width": W} for i, n in enumerate(names)]
    annotations = [
        {
            "id": 10 + i,
            "image_id": i + 1,
            "category_id": 1,
            "bbox": [5.0, 2.0, 30.0, 25.5],
            "keypoints": [20.25, 12.5, 2],
            "num_keypoints": 1,
        }
        for i in range(len(names))
    ]
    return {"images": images, "annotations": annotations, "categories": [dict(CATEGORY)]}


def _save(folder: Path, doc: dict) -> Path:
    path = folder / "data.json"
    path.write_text(json.dumps(doc))
    return path


def test_load_valid_dataset(tmp_path):
    names = _write_images(tmp_path, 3)
    data = load_coco(_save(tmp_path, _doc(names)))
    assert len(data) == 3 and data.root == tmp_path
    rec = data.images[1]
    assert rec == ImageRecord(
        2, "img/1.png", H, W, (Annotation(11, 2, 1, (5.0, 2.0, 30.0, 25.5), (20.25, 12.5), 2),)
    )
    img = data.read(rec)
    assert img.dtype == np.uint8 and img.shape == (H, W) and img[0, 0] == 10
    np.testing.assert_array_equal(data.points(rec), [[20.25, 12.5]])
    assert data.path(rec) == tmp_path / "img" / "1.png"


def test_every_problem_is_reported_with_image_and_annotation(tmp_path):
    names = _write_images(tmp_path, 4)
    (tmp_path / "img" / "3.png").write_bytes(b"not a png")
    doc = _doc(names)
    doc["images"].append({"id": 9, "file_name": "img/missing.png", "height": H, "width": W})
    doc["images"].append({"id": 2, "file_name": "img/dup.png", "height": H, "width": W})
    doc["images"][2]["height"] = 41  # wrong size
    anns = doc["annotations"]
    anns[0]["keypoints"] = [40.0, 12.0, 2]  # outside its box
    anns[1]["category_id"] = 7  # unknown category
    anns[2]["keypoints"] = [20.0, 10.0, 0]  # not labelled
    anns.append(dict(anns[3], id=10))  # duplicate annotation id
    anns.append(dict(anns[3], id=20, image_id=99))  # unknown image
    anns.append(dict(anns[3], id=21, bbox=[5, 2, 0, 10]))  # empty box
    anns.append(dict(anns[3], id=22, bbox=[30, 20, 30, 10]))  # box leaves the image
    anns.append(dict(anns[3], id=23, keypoints=[20.0, "x", 2]))  # non-numeric
    anns.append(dict(anns[3], id=24, keypoints=[20.0, 10.0, 2, 21.0, 10.0, 2]))  # two points
    anns.append(dict(anns[3], id=25, keypoints=[60.0, 10.0, 2], bbox=[0, 0, 50, 40]))
    anns.append(dict(anns[3], id=26, keypoints=[20.0, 10.0, 2], bbox=[20.0, 10.0, 0, 0]))
    with pytest.raises(DatasetError) as info:
        load_coco(_save(tmp_path, doc))
    problems = info.value.problems
    expected = [
        ("image 4 'img/3.png'", "not an image"),
        ("image 9 'img/missing.png'", "no such file"),
        ("image 2 'img/dup.png'", "duplicate image id"),
        ("image 3 'img/2.png'", "the record says 50x41"),
        ("image 1 'img/0.png', annotation 10", "outside its bbox"),
        ("image 2 'img/1.png', annotation 11", "unknown category_id 7"),
        ("image 3 'img/2.png', annotation 12", "not labelled"),
        ("image 4 'img/3.png', annotation 10", "duplicate annotation id"),
        ("image 99 (unknown), annotation 20", "unknown image_id 99"),
        ("annotation 21", "non-positive"),
        ("annotation 22", "leaves the 50x40 image"),
        ("annotation 23", "finite numbers"),
        ("annotation 24", "2 keypoint(s), category 1 declares 1"),
        ("annotation 25", "outside the 50x40 image"),
        ("annotation 26", "a point labelled without a box?"),
    ]
    for where, what in expected:
        assert any(where in p and what in p for p in problems), (where, what, problems)
    assert len(problems) == len(expected)
    assert str(len(expected)) in str(info.value)


def test_structural_problems(tmp_path):
    path = tmp_path / "bad.json"
    path.write_text("{not json")
    with pytest.raises(DatasetError, match="cannot read the JSON"):
        load_coco(path)
    with pytest.raises(DatasetError, match="cannot read the JSON"):
        load_coco(tmp_path / "absent.json")
    path.write_text(json.dumps({"images": {}, "categories": []}))
    with pytest.raises(DatasetError) as info:
        load_coco(path)
    assert len(info.value.problems) == 2  # images not a list, annotations missing


def test_category_must_declare_one_keypoint(tmp_path):
    names = _write_images(tmp_path, 1)
    doc = _doc(names)
    doc["categories"] = [{"id": 1, "name": "joint", "keypoints": ["a", "b"]}]
    doc["annotations"][0]["keypoints"] = [20.0, 10.0, 2, 21.0, 11.0, 2]
    with pytest.raises(DatasetError, match="fgam needs exactly one"):
        load_coco(_save(tmp_path, doc))


def test_occluded_points_and_empty_images_are_kept(tmp_path):
    names = _write_images(tmp_path, 2)
    doc = _doc(names)
    doc["annotations"][0]["keypoints"][2] = 1
    doc["annotations"].pop()
    data = load_coco(_save(tmp_path, doc))
    assert data.images[0].annotations[0].visibility == 1
    assert data.images[1].annotations == ()


def test_save_rewrites_file_names_relative_to_the_new_file(tmp_path):
    names = _write_images(tmp_path / "src", 2)
    data = load_coco(_save(tmp_path / "src", _doc(names)))
    out = save_coco(data, tmp_path / "other" / "deeper" / "copy.json")
    doc = json.loads(out.read_text())
    assert [im["file_name"] for im in doc["images"]] == [
        "../../src/img/0.png",
        "../../src/img/1.png",
    ]
    assert doc["annotations"][0]["keypoints"] == [20.25, 12.5, 2]
    assert doc["annotations"][0]["area"] == 30.0 * 25.5
    again = load_coco(out)
    assert again.images[0].annotations == data.images[0].annotations
    assert np.array_equal(again.read(again.images[0]), data.read(data.images[0]))
    assert not list((tmp_path / "other" / "deeper").glob(".*"))  # no temporary file left


def test_split_is_seeded_disjoint_and_complete(tmp_path):
    recs = [ImageRecord(i, f"{i}.png", H, W) for i in range(1, 21)]
    data = Dataset(tmp_path, recs, [dict(CATEGORY)])
    train, test = split_dataset(data, 6, seed=3)
    assert len(train) == 14 and len(test) == 6
    ids_train, ids_test = [r.id for r in train.images], [r.id for r in test.images]
    assert sorted(ids_train + ids_test) == list(range(1, 21))
    assert ids_train == sorted(ids_train) and ids_test == sorted(ids_test)
    assert [r.id for r in split_dataset(data, 6, seed=3)[1].images] == ids_test
    assert [r.id for r in split_dataset(data, 6, seed=4)[1].images] != ids_test
    for bad in (0, 20, -1, 2.0):
        with pytest.raises(ValueError, match="n_test"):
            split_dataset(data, bad, seed=3)


def test_read_converts_colour_and_16_bit(tmp_path):
    bgr = np.zeros((4, 5, 3), np.uint8)
    bgr[..., 2] = 255  # red
    cv2.imwrite(str(tmp_path / "c.png"), bgr)
    assert read_image(tmp_path / "c.png")[0, 0] == round(0.299 * 255)
    twelve = np.array([[0, 4095, 2048]], np.uint16)
    cv2.imwrite(str(tmp_path / "d.png"), twelve)
    np.testing.assert_array_equal(read_image(tmp_path / "d.png"), [[0, 255, 128]])
    sixteen = np.array([[0, 65535, 256]], np.uint16)
    cv2.imwrite(str(tmp_path / "e.tiff"), sixteen)
    np.testing.assert_array_equal(read_image(tmp_path / "e.tiff"), [[0, 255, 1]])
    cv2.imwrite(str(tmp_path / "f.tiff"), np.ones((3, 3), np.float32))
    with pytest.raises(InvalidImage, match="not supported"):
        read_image(tmp_path / "f.tiff")


def test_read_checks_the_size(tmp_path):
    names = _write_images(tmp_path, 1)
    data = load_coco(_save(tmp_path, _doc(names)))
    cv2.imwrite(str(tmp_path / names[0]), np.zeros((10, 10), np.uint8))
    with pytest.raises(InvalidImage, match="10x10"):
        data.read(data.images[0])


def test_the_usual_label_count_is_the_most_common_among_labelled_images(tmp_path):
    def rec(i: int, n: int) -> ImageRecord:
        anns = tuple(Annotation(10 * i + j, i, 1, (0, 0, 4, 4), (2.0, 2.0)) for j in range(n))
        return ImageRecord(i, f"{i}.png", 8, 8, anns)

    # images without labels do not count: 2 is the usual count, not 0
    records = [rec(1, 2), rec(2, 1), rec(3, 0), rec(4, 0), rec(5, 2), rec(6, 0)]
    dataset = Dataset(tmp_path, records, [])
    assert dataset.usual_label_count() == 2
    assert Dataset(tmp_path, [rec(1, 0)], []).usual_label_count() == 0


def test_one_joint_labelled_twice_is_a_problem(tmp_path):
    doc = _doc(_write_images(tmp_path, 2))
    twin = {**doc["annotations"][0], "id": 99, "keypoints": [21.0, 13.0, 2]}
    doc["annotations"].append(twin)
    with pytest.raises(DatasetError) as exc:
        load_coco(_save(tmp_path, doc))
    assert exc.value.problems == [
        "image 1 'img/0.png': annotations 10 and 99 label the same point (20.25, 12.5) "
        "(within 2.0 px): one joint labelled twice?"
    ]
    twin["keypoints"] = [24.0, 12.5, 2]  # 3.75 px away: another joint
    assert len(load_coco(_save(tmp_path, doc)).images[0].annotations) == 2


def test_a_bom_and_integral_float_sizes_are_read(tmp_path):
    doc = _doc(_write_images(tmp_path, 2))
    doc["images"][0]["height"], doc["images"][0]["width"] = float(H), float(W)
    path = tmp_path / "data.json"
    path.write_bytes(b"\xef\xbb\xbf" + json.dumps(doc).encode())
    data = load_coco(path)
    assert (data.images[0].height, data.images[0].width) == (H, W)
    assert isinstance(data.images[0].height, int)
    doc["images"][0]["height"] = 40.5
    with pytest.raises(DatasetError, match="'height' must be a positive integer, got 40.5"):
        load_coco(_save(tmp_path, doc))


def test_visible_leaves_out_occluded_labels_unless_all_are(tmp_path):
    doc = _doc(_write_images(tmp_path, 3))
    doc["annotations"][1]["keypoints"][2] = 1  # occluded
    data = load_coco(_save(tmp_path, doc))
    shown = data.visible()
    assert [len(r.annotations) for r in shown.images] == [1, 0, 1]
    assert [len(r.annotations) for r in data.images] == [1, 1, 1]  # the dataset is unchanged
    assert shown.points(shown.images[0]).tolist() == [[20.25, 12.5]]
    for ann in doc["annotations"]:
        ann["keypoints"][2] = 1
    every = load_coco(_save(tmp_path, doc))
    assert every.visible() is every  # an export that marks every label so


def test_a_windows_file_name_gets_a_hint_where_the_file_is(tmp_path):
    names = _write_images(tmp_path, 2)
    doc = _doc([names[0].replace("/", "\\"), "img\\absent.png"])
    with pytest.raises(DatasetError) as err:
        load_coco(_save(tmp_path, doc))
    found, absent = err.value.problems
    assert "does not exist" in found
    assert "(file names are '/'-separated: 'img/0.png' exists)" in found
    assert "does not exist" in absent and "separated" not in absent


def test_a_cvat_export_finds_its_images_beside_the_annotations_folder(tmp_path):
    for subset in ("default", None):
        export = tmp_path / (subset or "flat")
        images = export / "images" / subset if subset else export / "images"
        names = _write_images(images, 2)  # img/0.png, img/1.png under images/[subset/]
        (export / "annotations").mkdir()
        path = export / "annotations" / f"person_keypoints_{subset or 'x'}.json"
        path.write_text(json.dumps(_doc(names)))
        data = load_coco(path)
        assert data.root == images and data.read(data.images[1]).shape == (H, W)
    # beside the file, the file's own folder wins
    own = tmp_path / "flat" / "annotations"
    _write_images(own, 2)
    assert load_coco(own / "person_keypoints_x.json").root == own
