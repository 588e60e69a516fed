"""Every kernel path of fgam.matcher gives the same bits on uint8 inputs, and the path can be
forced (FGAM_KERNEL_PATH, ``fgam bench --path``)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from test_matcher_reference import ncc_reference

from fgam import cli
from fgam.matcher import KERNEL_PATH_ENV, available_paths, kernel_path, locate, match_template

PATHS = available_paths()

# (image, template) shapes: the bundled model's two template shapes, one-row and one-column
# templates, templates wider than one AMX chunk (49 columns), and a map 37 wide (AVX2 blocks
# of one vector across).
SHAPES = [
    ((100, 100), (40, 30)),
    ((100, 100), (30, 40)),
    ((50, 66), (12, 30)),
    ((23, 31), (1, 7)),
    ((23, 31), (9, 1)),
    ((37, 45), (6, 33)),
    ((37, 90), (5, 34)),
    ((70, 150), (17, 60)),
    ((41, 120), (3, 99)),
    ((200, 37), (77, 20)),
]


@pytest.mark.parametrize(("ishape", "tshape"), SHAPES)
def test_all_paths_give_the_same_bits_on_uint8(ishape, tshape):
    rng = np.random.default_rng(ishape[0] * 1000 + tshape[1])
    img = cv2.GaussianBlur(rng.integers(0, 256, ishape, dtype=np.uint8), (3, 3), 0)
    img[: ishape[0] // 3, : ishape[1] // 4] = 255  # a flat, clipped corner
    tpl = rng.integers(0, 256, tshape, dtype=np.uint8)
    maps = {p: match_template(img, tpl, path=p) for p in PATHS}
    for p, got in maps.items():
        assert np.array_equal(got, maps["scalar"]), p
    assert np.abs(maps["scalar"] - ncc_reference(img, tpl)).max() < 1e-6
    rois = [[0, 0, ishape[1], ishape[0]], [3, 2, ishape[1] - 1, ishape[0] - 2]]
    results = {p: locate(img, [tpl, tpl[::-1].copy()], rois, candidates=3, path=p) for p in PATHS}
    for p, res in results.items():
        for field in (
            "points",
            "scores",
            "template_index",
            "second_scores",
            "candidate_points",
            "candidate_scores",
            "candidate_templates",
        ):
            assert np.array_equal(
                getattr(res, field), getattr(results["scalar"], field), equal_nan=True
            ), (p, field)


def test_the_environment_forces_the_path(monkeypatch):
    img = np.arange(400, dtype=np.uint8).reshape(20, 20) ** 2 % 251
    monkeypatch.setenv(KERNEL_PATH_ENV, "scalar")
    assert kernel_path() == "scalar"
    monkeypatch.setenv(KERNEL_PATH_ENV, "sse9")
    with pytest.raises(ValueError, match=KERNEL_PATH_ENV):
        kernel_path()
    with pytest.raises(ValueError, match=KERNEL_PATH_ENV):
        locate(img, img[3:9, 4:12], [[0, 0, 20, 20]])
    from fgam.localizer import Localizer

    with pytest.raises(ValueError, match=KERNEL_PATH_ENV):  # at once, not at some image
        Localizer.load()
    monkeypatch.delenv(KERNEL_PATH_ENV)
    assert kernel_path() == [p for p in PATHS if p != "avx512bw"][-1]


def test_bench_rejects_an_unknown_path(capsys, monkeypatch):
    monkeypatch.delenv(KERNEL_PATH_ENV, raising=False)
    assert cli.main(["bench", "--path", "sse9"]) == 2
    err = capsys.readouterr().err
    assert "sse9" in err and "scalar" in err and len(err.strip().splitlines()) == 1


def test_extreme_templates_stay_exact():
    # 0/255 templates put both bytes of every pair at the int8 limits: the AVX2 kernel's
    # 16-bit pair sums would saturate without its residual words.
    rng = np.random.default_rng(3)
    img = (rng.integers(0, 2, (60, 70)) * 255).astype(np.uint8)
    for tpl in (
        (rng.integers(0, 2, (13, 21)) * 255).astype(np.uint8),
        np.where(np.arange(22)[None, :] % 4 < 2, 0, 255).repeat(9, axis=0).astype(np.uint8),
        np.array([[0, 255] * 8, [255, 0] * 8], dtype=np.uint8),
    ):
        ref = ncc_reference(img, tpl)
        for p in PATHS:
            got = match_template(img, tpl, path=p)
            assert np.abs(got - ref).max() < 1e-6, p
            assert np.array_equal(got, match_template(img, tpl, path="scalar")), p
