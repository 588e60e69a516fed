"""The accept rule's fit judges every candidate the runtime's search could give."""

import dataclasses

import numpy as np
import pytest

pytest.importorskip("torch")


class _Scenes:
    """The few members of :class:`fgam.dataset.Dataset` that the fit reads, over scenes."""

    def __init__(self, scenes):
        self.images = list(range(len(scenes)))
        self._scenes = scenes

    def read(self, rec):
        return self._scenes[rec].image

    def points(self, rec):
        return np.array([lab.point for lab in self._scenes[rec].labels], np.float64)


def _fit(localizer, scenes, preselect):
    from fgam.modeldir import default_model_dir, load_model_dir
    from fgam.train.acceptance import fit_acceptance

    files = load_model_dir(default_model_dir())
    config = dataclasses.replace(files.config, preselect=preselect)
    return fit_acceptance(
        localizer.attention,
        _Scenes(scenes),
        config,
        files.templates,
        files.refiner,
        files.verifier.contexts,
    )


def test_a_preselecting_model_is_judged_on_the_full_search_too(localizer, scenes):
    full = _fit(localizer, scenes, 0).summary["verifier"]
    pre = _fit(localizer, scenes, 2).summary["verifier"]
    # the preselecting fit holds the full search's candidates and its own beside them
    assert pre["positives"] > full["positives"]
    assert pre["negatives"] >= full["negatives"]
    assert pre["false_accepts"] == 0 and full["false_accepts"] == 0
