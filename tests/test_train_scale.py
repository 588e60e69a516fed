"""The tips' scale: network input, template, search and refiner sizes from the labelled boxes."""

import cv2
import numpy as np
import pytest

from fgam.train.options import DEFAULT_INPUT
from fgam.train.scale import (
    BASE_TEMPLATE,
    INPUT_MULTIPLE,
    MAX_INPUT_PIXELS,
    MAX_TEMPLATE_SCALE,
    REFERENCE_IMAGE,
    SNAP,
    box_scale,
    candidate_scales,
    choose_scale,
    network_input,
    scaled_sizes,
)


def _parts(scenes, scale=1.0):
    """Images, points and boxes of `scenes`, as a camera `scale` times finer would see them."""
    images, points, boxes = [], [], []
    for sc in scenes:
        h, w = sc.image.shape
        size = (int(round(w * scale)), int(round(h * scale)))
        images.append(sc.image if scale == 1.0 else cv2.resize(sc.image, size, cv2.INTER_LINEAR))
        points.append(np.array([lab.point for lab in sc.labels]) * scale)
        boxes += [[v * scale for v in lab.bbox] for lab in sc.labels]
    return images, points, boxes


def test_box_scale_is_the_median_side_over_the_papers_roi():
    assert box_scale([[0, 0, 100, 100]]) == pytest.approx(1.0)
    assert box_scale([[0, 0, 50, 200], [0, 0, 300, 300], [0, 0, 60, 60]]) == pytest.approx(1.0)
    with pytest.raises(ValueError, match="no labelled box"):
        box_scale([])


def test_network_input_shows_the_rois_at_the_defaults_size_with_the_images_aspect():
    default = DEFAULT_INPUT["fgam"]
    assert network_input(REFERENCE_IMAGE, 1.0) == default
    # the bundled training boxes (scale 1.03), and the same scenes through a finer or a
    # coarser camera: the same input
    assert network_input((1024, 1280), 1.03) == default
    assert network_input((1638, 2048), 1.65) == default
    assert network_input((614, 768), 0.62) == default
    # a wider field of view at the paper's scale: a wider input, the same resolution
    assert network_input((1080, 1920), 1.0) == (256, 480)
    assert network_input((1024, 1024), 1.0) == (256, 256)
    # tips twice as large: half the resolution
    assert network_input((1024, 1280), 2.0) == (128, 160)
    for image, scale in (((1080, 1920), 0.9), ((700, 3000), 1.3), ((5000, 5000), 1.0)):
        h, w = network_input(image, scale)
        assert h % INPUT_MULTIPLE == 0 and w % INPUT_MULTIPLE == 0
        assert (h / w) == pytest.approx(image[0] / image[1], rel=0.1)
    # a wide field of view with small tips is held to about MAX_INPUT_PIXELS
    h, w = network_input((5000, 5000), 1.0)
    assert (h, w) == (576, 576) and h * w <= MAX_INPUT_PIXELS * 1.1
    assert network_input((2048, 2448), 0.8) == (512, 640)
    assert network_input((100, 100), 3.0) == (INPUT_MULTIPLE, INPUT_MULTIPLE)  # at least one
    for bad in (0.0, -1.0, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="scale"):
            network_input((1024, 1280), bad)


def test_scales_near_one_keep_the_papers_sizes_alone():
    assert candidate_scales(1.0) == (1.0,)
    assert candidate_scales(SNAP) == (1.0,) and candidate_scales(1 / SNAP) == (1.0,)
    assert candidate_scales(1.3) == (1.0, 1.3)
    assert candidate_scales(0.7) == (1.0, 0.7)


def test_scaled_sizes_follow_the_scale_within_the_accepted_sides():
    assert scaled_sizes(1.0) == (BASE_TEMPLATE, 20, (1.5, 0.5))
    assert scaled_sizes(1.3) == ((52, 39), 26, (1.95, 0.65))
    size, margin, steps = scaled_sizes(2.5)  # the template stops growing, the rest goes on
    assert size == scaled_sizes(MAX_TEMPLATE_SCALE)[0] == (64, 48)
    assert margin == 50 and steps == (3.75, 1.25)
    assert scaled_sizes(0.1)[0] == (8, 8)


def test_choose_scale_keeps_the_papers_sizes_for_boxes_of_the_papers_size(scenes):
    images, points, boxes = _parts(scenes)
    choice = choose_scale(images, points, boxes)
    assert 1 / SNAP <= choice.box_scale <= SNAP
    assert [t.scale for t in choice.trials] == [1.0]
    assert choice.chosen.template_size == BASE_TEMPLATE and choice.chosen.search_margin == 20
    assert choice.steps == (1.5, 0.5)
    assert all(
        o.template.shape in (BASE_TEMPLATE, BASE_TEMPLATE[::-1]) for o in choice.orientations
    )
    summary = choice.summary()
    assert summary["chosen"] == 1.0 and summary["trials"][0]["template_size"] == [40, 30]
    fit = choice.refine  # the held-out errors of each compared tip, as its means
    assert len(fit.tip_errors) == fit.n_points > 0
    assert np.mean([b for b, _ in fit.tip_errors.values()]) == pytest.approx(fit.ncc_error_px)
    assert np.mean([a for _, a in fit.tip_errors.values()]) == pytest.approx(fit.refined_error_px)


def test_tips_washed_out_beyond_the_runtimes_limit_leave_the_comparison(scenes):
    from fgam.train.scale import _visible_tips

    images, points, _ = _parts(scenes)
    assert len(_visible_tips(images, points, BASE_TEMPLATE)) == sum(len(p) for p in points)
    glare = images[0].copy()
    x, y = (int(round(v)) for v in points[0][1])
    glare[y - 20 : y + 21, x - 20 : x + 21] = 255
    tips = _visible_tips([glare, *images[1:]], points, BASE_TEMPLATE)
    assert (0, 1) not in tips and (0, 0) in tips
    assert len(tips) == sum(len(p) for p in points) - 1


def test_choose_scale_tries_the_boxes_scale_on_a_coarser_camera_and_keeps_the_closer(scenes):
    images, points, boxes = _parts(scenes, 0.7)
    choice = choose_scale(images, points, boxes)
    assert choice.box_scale == pytest.approx(0.7 * box_scale(_parts(scenes)[2]))
    assert [t.scale for t in choice.trials] == [1.0, pytest.approx(choice.box_scale)]
    paper, scaled = choice.trials
    assert paper.template_size == (40, 30) and paper.search_margin == 20
    assert scaled.template_size == scaled_sizes(choice.box_scale)[0]
    assert scaled.search_margin == scaled_sizes(choice.box_scale)[1]
    assert choice.chosen == min(choice.trials, key=lambda t: t.error_px)
    assert all(0 <= t.error_px <= 7.0 for t in choice.trials)
    shape = choice.chosen.template_size
    assert all(o.template.shape in (shape, shape[::-1]) for o in choice.orientations)
    if choice.refine.refiner is not None:
        assert choice.refine.refiner.shapes == tuple(o.template.shape for o in choice.orientations)


def test_a_given_template_size_is_fitted_alone_with_the_margin_and_steps_of_its_scale(scenes):
    images, points, boxes = _parts(scenes)
    choice = choose_scale(images, points, boxes, template_size=(24, 18))
    assert len(choice.trials) == 1
    assert choice.chosen.template_size == (24, 18)
    assert choice.chosen.scale == pytest.approx(0.6)
    assert choice.chosen.search_margin == 12 and choice.steps == (0.9, 0.3)
