"""benchmarks/rescale_coco.py: labels follow the pixels, and bad arguments are refused."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
from _scripts import benchmark_script

from fgam.dataset import Annotation, Dataset, ImageRecord, load_coco, save_coco


@pytest.fixture(scope="module")
def script():
    with benchmark_script("rescale_coco") as module:
        yield module


def _blob_set(tmp_path: Path) -> Path:
    """One 120x160 image with a smooth blob centred on (61.0, 47.0), its label there."""
    yy, xx = np.mgrid[0:120, 0:160]
    image = (200 * np.exp(-((xx - 61.0) ** 2 + (yy - 47.0) ** 2) / (2 * 6.0**2))).astype(np.uint8)
    (tmp_path / "images").mkdir(parents=True)
    cv2.imwrite(str(tmp_path / "images" / "a.png"), image)
    ann = Annotation(1, 1, 1, (41.0, 27.0, 40.0, 40.0), (61.0, 47.0))
    cat = {"id": 1, "name": "joint", "keypoints": ["tip"], "skeleton": []}
    ds = Dataset(tmp_path, [ImageRecord(1, "images/a.png", 120, 160, (ann,))], [cat])
    return save_coco(ds, tmp_path / "labels.json")


def _centroid(image: np.ndarray) -> tuple[float, float]:
    w = image.astype(np.float64)
    yy, xx = np.mgrid[0 : image.shape[0], 0 : image.shape[1]]
    return float((xx * w).sum() / w.sum()), float((yy * w).sum() / w.sum())


@pytest.mark.parametrize("scale", [0.5, 1.6])
def test_points_and_boxes_move_with_the_pixels(script, tmp_path, scale):
    src = _blob_set(tmp_path / "src")
    assert (
        script.main(["--data", str(src), "--scale", str(scale), "--out", str(tmp_path / "o")]) == 0
    )
    ds = load_coco(tmp_path / "o" / "labels.json")
    rec = ds.images[0]
    assert (rec.height, rec.width) == (round(120 * scale), round(160 * scale))
    image = ds.read(rec)
    a = rec.annotations[0]
    cx, cy = _centroid(image)
    assert a.point == pytest.approx((cx, cy), abs=0.1)  # the blob's centre, where the label is
    x, y, w, h = a.bbox
    assert (w, h) == pytest.approx((40 * scale, 40 * scale))
    assert (x + w / 2, y + h / 2) == pytest.approx(a.point, abs=1e-6)  # the centre stays
    assert ds.info["rescaled"] == {"scale": scale}


def test_bad_arguments_give_one_line_and_exit_2(script, tmp_path, capsys):
    src = _blob_set(tmp_path / "src")
    assert script.main(["--data", str(src), "--scale", "9", "--out", str(tmp_path / "o")]) == 2
    assert "--scale must lie in [0.1, 4]" in capsys.readouterr().err
    assert script.main(["--data", str(src), "--scale", "2", "--out", str(src.parent)]) == 2
    assert "must not be the dataset's own folder" in capsys.readouterr().err
    missing = tmp_path / "none.json"
    assert script.main(["--data", str(missing), "--scale", "2", "--out", str(tmp_path / "o")]) == 2
    assert not (tmp_path / "o").exists()
