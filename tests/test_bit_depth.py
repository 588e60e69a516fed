"""16-bit images read at one bit depth: the training set's, kept by the model."""

from __future__ import annotations

import json
import shutil

import cv2
import numpy as np
import pytest

from fgam.dataset import load_coco
from fgam.errors import InvalidModel
from fgam.imageio import as_gray, camera_bit_depth, read_image, to_uint8, used_bit_depth
from fgam.modeldir import default_model_dir, load_model_dir, parse_config, save_model_dir
from fgam.serve.decode import decode_image
from fgam.synth import write_synthetic_dataset


def _as_16_bit(dataset_json, gains):
    """Rewrite each image of a synthetic dataset as a 16-bit PNG of ``v * gain``."""
    doc = json.loads(dataset_json.read_text())
    root = dataset_json.parent
    originals = []
    for img, gain in zip(doc["images"], gains, strict=True):
        path = root / img["file_name"]
        gray = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        originals.append(gray)
        if gain:
            assert cv2.imwrite(str(path), gray.astype(np.uint16) * gain)
    return originals


def test_to_uint8_scales_at_the_cameras_depth_and_clips_nothing():
    dark = np.array([[0, 1000, 2000]], np.uint16)  # a dark image of a 12-bit camera
    assert used_bit_depth(dark) == 11
    assert to_uint8(dark).tolist() == [[0, 125, 249]]  # each image at its own depth
    assert to_uint8(dark, 12).tolist() == [[0, 62, 125]]
    # beyond the camera's depth (a hot pixel): clipped, the rest keeps its gain
    assert to_uint8(np.array([[0, 2000, 4095, 65535]], np.uint16), 12).tolist() == [
        [0, 125, 255, 255]
    ]
    assert [camera_bit_depth(b) for b in (8, 9, 11, 12, 13, 16)] == [8, 10, 12, 12, 14, 16]
    eight = np.array([[0, 7, 255]], np.uint8)
    assert to_uint8(eight, 12) is eight
    for bad in (7, 17):
        with pytest.raises(ValueError, match="bit_depth"):
            to_uint8(dark, bad)


def test_a_dataset_reads_its_16_bit_images_at_the_most_bits_any_uses(tmp_path):
    data = write_synthetic_dataset(tmp_path / "s", 3, seed=5)
    assert load_coco(data).bit_depth is None  # 8-bit files
    # a 12-bit camera: two images reach past 2048, one dark one does not
    originals = _as_16_bit(data, [16, 8, 0])
    dataset = load_coco(data)
    assert dataset.bit_depth == 12
    bright, dark, eight = (dataset.read(r) for r in dataset.images)
    assert np.abs(bright.astype(int) - originals[0]).max() <= 1
    # the dark image keeps the camera's gain: half as bright, not stretched to the range
    np.testing.assert_array_equal(
        dark, np.rint(originals[1].astype(np.uint16) * 8 * (255 / 4095)).astype(np.uint8)
    )
    # read alone, at its own used depth (11), it would be stretched to the 8-bit range
    own = read_image(dataset.path(dataset.images[1]))
    assert np.abs(own.astype(int) - originals[1]).max() <= 1
    np.testing.assert_array_equal(eight, originals[2])
    assert load_coco(data, check_files=False).bit_depth is None


def test_the_model_keeps_its_depth_and_reads_16_bit_input_at_it(tmp_path, scenes):
    files = load_model_dir(default_model_dir())
    assert files.config.bit_depth is None  # trained on 8-bit images
    out = tmp_path / "m"
    shutil.copytree(default_model_dir(), out)
    doc = json.loads((out / "fgam.json").read_text())
    (out / "fgam.json").write_text(json.dumps({**doc, "format_version": 8, "bit_depth": 12}))
    from fgam.localizer import Localizer

    loc = Localizer.load(out)
    assert loc.config.bit_depth == 12
    dark = scenes[0].image.astype(np.uint16) * 8  # its brightest under 2048
    expected = to_uint8(dark, 12)
    assert not np.array_equal(expected, to_uint8(dark))
    path = tmp_path / "dark.tif"
    assert cv2.imwrite(str(path), dark)
    np.testing.assert_array_equal(as_gray(path, bit_depth=12), expected)
    np.testing.assert_array_equal(as_gray(dark, bit_depth=12), expected)
    np.testing.assert_array_equal(decode_image(path.read_bytes(), bit_depth=12).gray, expected)
    base = [(p.x, p.y) for p in loc.localize(expected).points]
    for source in (path, str(path), dark, cv2.merge([dark, dark, dark])):
        assert [(p.x, p.y) for p in loc.localize(source).points] == base
    # written again: format 8, the depth kept
    again = tmp_path / "again"
    save_model_dir(again, files.onnx_path, loc.config, files.templates, files.refiner,
                   files.verifier)  # fmt: skip
    written = json.loads((again / "fgam.json").read_text())
    assert written["format_version"] == 8 and written["bit_depth"] == 12


@pytest.mark.parametrize("bad", [7, 17, "12", 12.5, True])
def test_a_bit_depth_outside_8_to_16_is_refused(bad):
    data = {"format_version": 8, "arch": "fgam", "input_size": [64, 80], "strides": [8],
            "anchors": [[[20, 24]]], "templates": ["t.png"]}  # fmt: skip
    assert parse_config(data).bit_depth is None
    assert parse_config({**data, "bit_depth": 12}).bit_depth == 12
    with pytest.raises(InvalidModel, match="bit_depth must be an integer from 8 to 16"):
        parse_config({**data, "bit_depth": bad})


def test_evaluate_reads_16_bit_images_at_the_models_depth(tmp_path):
    from fgam.evaluate import evaluate
    from fgam.localizer import Localizer

    data = write_synthetic_dataset(tmp_path / "g", 4, seed=9, glare=1.0)
    _as_16_bit(data, [8] * 4)  # a dark 12-bit set: its own files reach 11 bits at most
    dataset = load_coco(data)
    assert dataset.bit_depth == 12  # a 12-bit camera's, read at half the 8-bit range
    model = tmp_path / "m"
    shutil.copytree(default_model_dir(), model)
    doc = json.loads((model / "fgam.json").read_text())
    clipped = {}
    for depth in (None, 12):
        (model / "fgam.json").write_text(
            json.dumps({**doc, "format_version": 8, "bit_depth": depth})
        )
        rows = evaluate(dataset, Localizer.load(model), references=False, show_progress=False)
        fgam = rows[-1]
        clipped[depth] = sum(e.labels for e in fgam.by_exposure if e.share != "0 %")
    # at 11 bits the glare reaches the clip level; at the model's 12, half as bright, not
    assert clipped[None] > 0 and clipped[12] == 0


def test_a_hot_pixel_does_not_change_the_gain_of_the_image(tmp_path, scenes):
    dark = scenes[1].image.astype(np.uint16) * 8  # an 11-bit-bright image of a 12-bit camera
    hot = dark.copy()
    hot[0, 0] = 4095
    np.testing.assert_array_equal(to_uint8(hot, 12)[1:], to_uint8(dark, 12)[1:])
    assert to_uint8(hot, 12)[0, 0] == 255
    # a dark training set of a 12-bit camera is read as 12-bit, as its brighter images are
    data = write_synthetic_dataset(tmp_path / "s", 2, seed=5)
    _as_16_bit(data, [8, 8])
    assert load_coco(data).bit_depth == 12


def test_a_baseline_model_reads_the_images_at_its_own_depth(tmp_path):
    from fgam.evaluate import evaluate
    from fgam.localizer import Localizer

    data = write_synthetic_dataset(tmp_path / "g", 6, seed=9, glare=1.0)
    _as_16_bit(data, [8] * 6)  # a dark 12-bit set
    dataset = load_coco(data)
    doc = json.loads((default_model_dir() / "fgam.json").read_text())

    def model(depth):
        out = tmp_path / f"m{depth}"
        shutil.copytree(default_model_dir(), out)
        (out / "fgam.json").write_text(json.dumps({**doc, "format_version": 8, "bit_depth": depth}))
        return Localizer.load(out)

    plain, twelve = model(None), model(12)

    def row(rows, name):
        r = next(r for r in rows if r.model == name)
        return r.tp, r.fp, r.fn, r.mean_error_px

    both = evaluate(dataset, plain, baseline=twelve, show_progress=False)
    alone = evaluate(dataset, twelve, show_progress=False)
    centres = "Modified Tiny-YOLOv3 (box centre)"
    assert row(both, "Original Tiny-YOLOv3 (box centre)") == row(alone, centres)
    assert row(both, centres) != row(alone, centres)  # the two depths do see other images
