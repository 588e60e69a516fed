"""The check under glare (fgam.glare) and how the safeguards use it."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from fgam.glare import GlareCheck, GlareMatch, flatten_brightest
from fgam.matcher import locate
from fgam.safeguards import PointEvidence, assess, saturated_fraction
from fgam.templates import cut_patch
from fgam.types import FORMAT_VERSION, ROI, Safeguards

TIP = (100.3, 80.6)
SHAPE = (40, 30)


def _scene(glare: float) -> np.ndarray:
    """A rod from the left ending at TIP beside a ring, with a glare blob on its end."""
    yy, xx = np.mgrid[0:160, 0:200].astype(float)
    img = np.full(xx.shape, 70.0)
    ring = np.hypot(xx - (TIP[0] + 30), yy - TIP[1])
    img += 60 * np.exp(-(((ring - 22) / 4) ** 2))
    end = TIP[0] - 12
    side = np.where(
        xx <= end, np.abs(yy - TIP[1]) - 12, np.hypot(np.maximum(xx - end, 0), yy - TIP[1]) - 12
    )
    img += 120 / (1 + np.exp(side / 1.2))
    img += glare * np.exp(-((xx - 100) ** 2 + (yy - 80) ** 2) / (2 * 15.0**2))
    img = cv2.GaussianBlur(img, (0, 0), 1.0)
    return np.clip(np.round(img), 0, 255).astype(np.uint8)


@pytest.fixture(scope="module")
def template() -> np.ndarray:
    return np.round(cut_patch(_scene(0.0), TIP, SHAPE)).astype(np.uint8)


def _plain_peak(gray: np.ndarray, template: np.ndarray) -> tuple[float, float]:
    box = (TIP[0] - 35, TIP[1] - 40, TIP[0] + 36, TIP[1] + 41)
    x, y = locate(gray, template, [box], pool=2).points[0]
    return float(x), float(y)


def _error(point: tuple[float, float]) -> float:
    return float(np.hypot(point[0] - TIP[0], point[1] - TIP[1]))


def test_flatten_brightest_caps_the_brightest_share_and_keeps_the_rest():
    t = np.random.default_rng(0).integers(0, 256, (40, 30)).astype(np.uint8)
    flat = flatten_brightest(t, 0.4)
    level = flat.max()
    assert flat.dtype == np.uint8 and flat.shape == t.shape
    assert np.array_equal(flat[t < level], t[t < level])
    assert np.all(flat[t >= level] == level)
    assert 0.4 <= np.mean(t >= level) < 0.4 + 0.02  # ties flatten a few more
    assert flatten_brightest(t, 0.0) is t
    with pytest.raises(ValueError, match="share"):
        flatten_brightest(t, 1.5)


@pytest.mark.parametrize("glare", [200.0, 250.0])
def test_the_clipped_template_finds_a_washed_out_tip_that_plain_ncc_misses(template, glare):
    gray = _scene(glare)
    assert 0.4 < saturated_fraction(gray, TIP, SHAPE, 250) < 0.8
    plain = _plain_peak(gray, template)
    match = GlareCheck((template,), 0.25)(gray, plain, 0)
    assert match is not None
    assert _error(plain) > 1.4
    assert _error(match.point) < 0.5
    assert 0.6 < match.score <= 1.0 and match.agree == 3.5


def test_no_check_for_an_unclipped_or_wholly_clipped_patch(template):
    assert GlareCheck((template,), 0.25)(_scene(0.0), TIP, 0) is None
    white = np.full((160, 200), 255, np.uint8)
    assert GlareCheck((template,), 0.0)(white, TIP, 0) is None  # nothing left to match
    edge = _scene(250.0)
    assert GlareCheck((template,), 0.25)(edge, (10.0, 80.0), 0) is None  # window off the image


def _reasons(template, point, glare: GlareMatch | None) -> list[str]:
    ev = PointEvidence(
        point=point,
        score=0.3,  # plain NCC of a clipped patch, which the NCC floor never judges
        second_score=float("-inf"),
        template=template,
        window=(40, 30, 160, 130),
        net_point=TIP,
        point_radius=10.0,
        glare=glare,
    )
    roi = ROI((70.0, 50.0, 130.0, 110.0), 0.95, TIP)
    return assess(ev, roi, _scene(250.0), Safeguards(ncc_floor=0.7, saturation_fraction=0.8), 2)


def test_a_clipped_point_must_agree_with_the_clipped_template_and_reach_its_floor(template):
    near = (TIP[0] + 2.0, TIP[1])
    assert _reasons(template, near, GlareMatch(TIP, 0.8, 3.5, 0.7)) == []
    assert _reasons(template, near, None) == []
    assert _reasons(template, near, GlareMatch(TIP, 0.5, 3.5, 0.7)) == ["glare_low_ncc"]
    assert _reasons(template, near, GlareMatch(TIP, 0.5, 3.5, 0.4)) == []
    assert _reasons(template, near, GlareMatch(TIP, 0.5, 3.5)) == []  # no floor
    off = (TIP[0] + 5.0, TIP[1])  # 5 px from the clipped template's peak
    assert _reasons(template, off, GlareMatch(TIP, 0.8, 3.5)) == ["glare_shift"]
    assert _reasons(template, off, GlareMatch(TIP, 0.8, 6.0)) == []


def _config(**kw) -> dict:
    from fgam.types import ModelConfig

    cfg = ModelConfig(
        arch="fgam",
        input_size=(256, 320),
        strides=(8, 4),
        anchors=[[(10.0, 10.0)], [(5.0, 5.0)]],
        templates=["template_0.png"],
    )
    d = json.loads(cfg.to_json())
    d.update(kw)
    return d


def test_the_model_file_reads_and_checks_the_glare_fields():
    from fgam.errors import InvalidModel
    from fgam.modeldir import parse_config

    cfg = parse_config(_config(glare_check=0.25, glare_radius=8, glare_agree=3.5))
    assert (cfg.glare_check, cfg.glare_radius, cfg.glare_agree) == (0.25, 8, 3.5)
    assert cfg.glare_floor is None  # no floor: the accept rule weighs that score
    assert parse_config(_config(glare_check=0.25, glare_floor=0.6)).glare_floor == 0.6
    six = _config(format_version=6, glare_check=0.25)
    six["safeguards"]["ncc_floor"] = 0.69
    assert parse_config(six).glare_floor == 0.69  # formats 5 and 6 held it to the NCC floor
    assert GlareCheck.for_model(parse_config(six), [np.zeros((3, 3), np.uint8)]).floor == 0.69
    # written again (the current format), each keeps its floor, or none
    for d, floor in ((six, 0.69), (_config(glare_check=0.25), None)):
        again = json.loads(parse_config(d).to_json())
        assert again["format_version"] == FORMAT_VERSION and again["glare_floor"] == floor
        assert parse_config(again).glare_floor == floor
    old = _config(format_version=4)
    for key in ("glare_check", "glare_radius", "glare_agree"):
        del old[key]
    assert parse_config(old).glare_check is None  # models written before: no check
    for bad in (
        dict(glare_check=1.5),
        dict(glare_radius=0),
        dict(glare_agree=-1.0),
        dict(glare_floor=1.5),
        dict(glare_floor="0.5"),
    ):
        with pytest.raises(InvalidModel, match="glare_"):
            parse_config(_config(**bad))
    masked = _config(glare_check=0.25)
    masked["safeguards"]["mask_clipped"] = True
    with pytest.raises(InvalidModel, match="plain matching"):
        parse_config(masked)
