"""``fgam merge`` and :func:`fgam.dataset.merge_datasets`."""

from __future__ import annotations

import json

import numpy as np
import pytest

from fgam.cli import main
from fgam.dataset import load_coco, merge_datasets
from fgam.errors import DatasetError


@pytest.fixture(scope="module")
def two_sets(tmp_path_factory):
    """Two small synthetic datasets in folders of their own."""
    from fgam.synth import write_synthetic_dataset

    root = tmp_path_factory.mktemp("merge")
    a = write_synthetic_dataset(root / "a", n=3, seed=1, size=(400, 480))
    b = write_synthetic_dataset(root / "b", n=2, seed=2, size=(400, 480))
    return root, a, b


def test_merge_keeps_every_image_and_label_and_finds_the_files(two_sets, capsys):
    root, a, b = two_sets
    out = root / "elsewhere" / "all.json"
    assert main(["merge", str(a), str(b), "--out", str(out)]) == 0
    said = capsys.readouterr().out
    assert said.startswith(f"5 images (3 from {a}, 2 from {b}) and ") and str(out) in said
    merged, parts = load_coco(out), [load_coco(a), load_coco(b)]
    assert [r.id for r in merged.images] == [1, 2, 3, 4, 5]
    ann_ids = [x.id for r in merged.images for x in r.annotations]
    assert ann_ids == list(range(1, len(ann_ids) + 1))
    originals = [(d, r) for d in parts for r in d.images]
    for rec, (d, orig) in zip(merged.images, originals, strict=True):
        assert merged.path(rec).resolve() == d.path(orig).resolve()
        assert np.array_equal(merged.points(rec), d.points(orig))
        assert [x.bbox for x in rec.annotations] == [x.bbox for x in orig.annotations]
        assert all(x.image_id == rec.id for x in rec.annotations)
    assert json.loads(out.read_text())["info"]["sources"] == [str(a), str(b)]


def test_categories_of_one_name_are_one(two_sets, tmp_path):
    root, a, b = two_sets
    doc = json.loads(b.read_text())
    doc["categories"] = [
        dict(doc["categories"][0], id=7),
        {"id": 1, "name": "stud", "keypoints": ["end"]},
    ]
    for ann in doc["annotations"]:
        ann["category_id"] = 7
    doc["annotations"][-1]["category_id"] = 1
    other = b.parent / "renumbered.json"
    other.write_text(json.dumps(doc))
    merged = merge_datasets([load_coco(a), load_coco(other)], tmp_path)
    assert [(c["id"], c["name"]) for c in merged.categories] == [(1, "joint"), (2, "stud")]
    cats = [x.category_id for r in merged.images for x in r.annotations]
    assert cats.count(2) == 1 and set(cats) == {1, 2}


def test_an_image_in_two_datasets_is_refused_and_nothing_written(two_sets, capsys):
    root, a, b = two_sets
    out = root / "twice.json"
    assert main(["merge", str(a), str(b), str(a), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert f"{a}: image 1 'images/0000.png' is the file" in err and f"already in {a}" in err
    assert err.count("already in") == 3
    assert not out.exists()
    with pytest.raises(DatasetError, match="dataset 2: image 1 'images/0000.png'"):
        merge_datasets([load_coco(a), load_coco(a)], root)


def test_merge_refuses_to_overwrite_an_input(two_sets, capsys):
    root, a, b = two_sets
    before = a.read_bytes()
    assert main(["merge", str(a), str(b), "--out", str(a)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "is one of the files to merge" in err[0]
    assert a.read_bytes() == before
