"""The runtime's search: one function for the localizer and the accept rule's fit."""

from __future__ import annotations

import dataclasses

import numpy as np

from fgam.matcher import locate
from fgam.modeldir import load_model_dir
from fgam.search import search_rois
from fgam.types import ROI, largest_shape


def _scene():
    rng = np.random.default_rng(1)
    img = rng.integers(40, 80, (300, 400)).astype(np.uint8)
    model = load_model_dir("models/default")
    t = model.templates[0]
    img[100 : 100 + t.shape[0], 200 : 200 + t.shape[1]] = t
    centre = (200 + (t.shape[1] - 1) / 2, 100 + (t.shape[0] - 1) / 2)
    roi = ROI((150.0, 60.0, 290.0, 180.0), 0.9, (centre[0] + 3, centre[1] - 2))
    return img, model, roi, centre


def test_the_search_is_the_matcher_on_each_roi_window_with_the_model_settings():
    img, model, roi, centre = _scene()
    config = dataclasses.replace(model.config, preselect=2)
    windows, res = search_rois(img, [roi], model.templates, config, point_radius=12.0, candidates=3)
    assert windows == [
        roi.search_window(config.search_margin, largest_shape(model.templates), 12.0)
    ]
    ref = locate(
        img,
        model.templates,
        np.asarray(windows, np.float64),
        pool=config.pool,
        exclusion=config.safeguards.exclusion_px,
        candidates=3,
        mask_level=config.safeguards.mask_level,
        preselect=2,
    )
    np.testing.assert_array_equal(res.points, ref.points)
    np.testing.assert_array_equal(res.candidate_scores, ref.candidate_scores)
    np.testing.assert_allclose(res.points[0], centre, atol=0.5)
    assert res.template_index[0] == 0


def test_preselect_reaches_the_matcher():
    img, model, roi, _ = _scene()
    full = search_rois(img, [roi], model.templates, model.config, candidates=4)[1]
    one = search_rois(
        img, [roi], model.templates, dataclasses.replace(model.config, preselect=1), candidates=4
    )[1]
    # the planted template wins either way, but with one template kept every candidate is its
    assert full.template_index[0] == one.template_index[0] == 0
    kept = one.candidate_templates[0][one.candidate_scores[0] > -np.inf]
    assert set(kept.tolist()) == {0}
    assert len(set(full.candidate_templates[0].tolist())) > 1


def test_no_roi_no_search():
    img, model, _, _ = _scene()
    assert search_rois(img, [], model.templates, model.config) == ([], None)
