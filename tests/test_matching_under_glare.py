"""Plain NCC, the default of ``fgam train``, on tips that the glare has washed out.

The glare clips the rod's end whole; what the camera still shows is its outline against the
sleeve and the background, which NCC over every pixel matches (the template's rod is bright
where the image clipped).
"""

from __future__ import annotations

import numpy as np
import pytest

from fgam.localizer import Localizer
from fgam.matcher import locate
from fgam.safeguards import clipped_shares
from fgam.synth import render_scene, scene_rng

# (scene of seed 7 with glare in 60 % of the scenes, label index): tips 45-65 % clipped.
WASHED_OUT = [(22, 0), (31, 0), (32, 1), (48, 0), (49, 1), (51, 0), (54, 0)]


@pytest.fixture(scope="module")
def templates():
    return Localizer.load().templates


@pytest.mark.parametrize("scene, label", WASHED_OUT)
def test_plain_ncc_finds_a_washed_out_tip_by_its_outline(templates, scene, label):
    sc = render_scene(scene_rng(7, scene), glare=0.6)
    labels = np.array([lab.point for lab in sc.labels])
    x, y = labels[label]
    share = clipped_shares(sc.image, labels[label : label + 1], templates, 250)[0]
    assert 0.4 < share < 0.8  # much of the tip is clipped, not all of it
    res = locate(sc.image, templates, [[x - 45, y - 45, x + 45, y + 45]])
    px, py = res.points[0]
    assert np.hypot(px - x, py - y) < 3.0
