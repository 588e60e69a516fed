"""The accept rule's fit judges every candidate the runtime's search could give."""

import dataclasses

import numpy as np
import pytest

pytest.importorskip("torch")


class _Scenes:
    """The few members of :class:`fgam.dataset.Dataset` that the fit reads, over scenes;
    `unlabelled` maps a scene to the index of a label left out of it."""

    def __init__(self, scenes, unlabelled=None):
        self.images = list(range(len(scenes)))
        self._scenes = scenes
        self._unlabelled = unlabelled or {}

    def read(self, rec):
        return self._scenes[rec].image

    def points(self, rec):
        labels = [lab.point for lab in self._scenes[rec].labels]
        if rec in self._unlabelled:
            del labels[self._unlabelled[rec]]
        return np.array(labels, np.float64).reshape(-1, 2)


def _fit(localizer, scenes, preselect, glare_copies=1, unlabelled=None):
    from fgam.modeldir import default_model_dir, load_model_dir
    from fgam.train.acceptance import fit_acceptance

    files = load_model_dir(default_model_dir())
    config = dataclasses.replace(files.config, preselect=preselect)
    return fit_acceptance(
        localizer.attention,
        _Scenes(scenes, unlabelled),
        config,
        files.templates,
        files.refiner,
        files.verifier.contexts,
        glare_copies=glare_copies,
    )


def test_a_preselecting_model_is_judged_on_the_full_search_too(localizer, scenes):
    full = _fit(localizer, scenes, 0).summary["verifier"]
    pre = _fit(localizer, scenes, 2).summary["verifier"]
    # the preselecting fit holds the full search's candidates and its own beside them
    assert pre["positives"] > full["positives"]
    assert pre["negatives"] >= full["negatives"]
    assert pre["false_accepts"] == 0 and full["false_accepts"] == 0


def test_glare_copies_add_candidates_in_their_images_folds(localizer, scenes):
    plain = _fit(localizer, scenes, 2, glare_copies=0).summary
    glared = _fit(localizer, scenes, 2, glare_copies=1).summary
    assert (plain["glare_copies"], glared["glare_copies"]) == (0, 1)
    # the copies' candidates join the fit, but each copy is judged in its image's fold
    assert glared["verifier"]["positives"] > plain["verifier"]["positives"]
    assert glared["verifier"]["images"] == plain["verifier"]["images"] == len(scenes)
    # the network's points on the copies do not set the agreement radius
    assert glared["point_radius_px"] == plain["point_radius_px"]
    assert glared["network_points"] == plain["network_points"]
    assert glared["verifier"]["false_accepts"] == 0


def test_the_fit_names_the_wrong_candidates_that_set_its_threshold(localizer, scenes):
    fit = _fit(localizer, scenes, 2)
    cv, limiting = fit.summary["verifier"], fit.summary["limiting_negatives"]
    assert 1 <= len(limiting) <= 5
    assert limiting[0]["logit"] == pytest.approx(cv["highest_negative_logit"], abs=1e-3)
    logits = [n["logit"] for n in limiting]
    assert logits == sorted(logits, reverse=True)
    for n in limiting:
        assert n["label_distance_px"] is None or n["label_distance_px"] > 7.0
        assert 0.0 < n["detector_confidence"] <= 1.0
        assert n["logit"] + cv["margin"] <= cv["threshold"] + 1e-3


def test_a_joint_left_unlabelled_sets_the_threshold_and_is_named_with_its_label_count(
    localizer, scenes
):
    fit = _fit(localizer, scenes, 2, glare_copies=0, unlabelled={3: 1})
    limiting = fit.summary["limiting_negatives"]
    # the tip left unlabelled is matched as well as any labelled one: the highest negative
    top = limiting[0]
    tip = scenes[3].labels[1].point
    assert top["image"] == "3"
    assert np.hypot(top["point"][0] - tip[0], top["point"][1] - tip[1]) <= 7.0
    assert top["image_labels"] == 1
    assert all(n["image_labels"] == (1 if n["image"] == "3" else 2) for n in limiting)
    # it holds the threshold above the right candidates' logits of a faithful labelling
    faithful = _fit(localizer, scenes, 2, glare_copies=0).summary["verifier"]
    assert fit.summary["verifier"]["threshold"] > faithful["threshold"] + 1.0


def test_limiting_negatives_skip_positives_and_name_each_place_once():
    from fgam.train.acceptance import CandidateOrigin, limiting_negatives

    origins = [
        CandidateOrigin(0, (100.0, 100.0), 0.9, 3.0),  # a right candidate
        CandidateOrigin(0, (300.0, 100.0), 0.5, 200.0),
        CandidateOrigin(0, (302.0, 101.0), 0.6, 201.0),  # the same peak, another search
        CandidateOrigin(1, (302.0, 101.0), 0.7, float("inf")),  # an image without labels
        CandidateOrigin(1, (302.0, 101.0), 0.4, float("inf"), copy=1),  # under a glare
        CandidateOrigin(1, (50.0, 60.0), 0.2, float("inf")),
    ]
    held = np.array([9.0, 5.0, 4.0, 3.0, 2.5, 2.0])
    labels = np.array([1.0, 0.0, 0.0, 0.0, 0.0, 0.0])
    out = limiting_negatives(held, labels, origins, ["a.png", "b.png"], tolerance=7.0, n=3)
    counted = limiting_negatives(
        held, labels, origins, ["a.png", "b.png"], tolerance=7.0, n=3, label_counts=[1, 0]
    )
    assert [n.pop("image_labels") for n in counted] == [1, 0, 0]
    assert counted == out
    assert out == [
        {
            "image": "a.png",
            "glare_copy": 0,
            "point": [300.0, 100.0],
            "logit": 5.0,
            "detector_confidence": 0.5,
            "label_distance_px": 200.0,
        },
        {
            "image": "b.png",
            "glare_copy": 0,
            "point": [302.0, 101.0],
            "logit": 3.0,
            "detector_confidence": 0.7,
            "label_distance_px": None,
        },
        {
            "image": "b.png",
            "glare_copy": 1,
            "point": [302.0, 101.0],
            "logit": 2.5,
            "detector_confidence": 0.4,
            "label_distance_px": None,
        },
    ]
