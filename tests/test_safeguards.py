import numpy as np
import pytest

from fgam.attention import ROI
from fgam.modeldir import Safeguards
from fgam.safeguards import REASONS, PointEvidence, assess, saturated_fraction, under_ncc_floor

SG = Safeguards(
    ncc_floor=0.6,
    offset_mean=(0.0, 0.0),
    offset_radius=0.3,
    ambiguity_ratio=0.9,
    exclusion_px=15,
    saturation_level=250,
    saturation_fraction=0.2,
)
ROI_ = ROI(box=(100.0, 100.0, 200.0, 200.0), confidence=0.95)


TEMPLATE = np.zeros((40, 30), np.uint8)
TEMPLATE[:, 10:20] = 200  # a bright bar down the middle: the tip's structure


def _evidence(point=(150.0, 150.0), score=0.9, second=0.3, window=(80, 80, 221, 221)):
    return PointEvidence(
        point=point, score=score, second_score=second, template=TEMPLATE, window=window
    )


@pytest.fixture
def gray():
    return np.full((400, 400), 120, np.uint8)


def test_a_good_point_passes(gray):
    assert assess(_evidence(), ROI_, gray, SG, pool=2) == []


@pytest.mark.parametrize(
    "kwargs, reason",
    [
        ({"score": 0.5}, "low_ncc"),
        ({"second": 0.85}, "ambiguous"),
        ({"point": (150.0 + 0.35 * 100, 150.0)}, "off_box"),
        # the template centre can reach x in [80 + 14.5 + 0.5, 220 - 14.5 - 0.5] = [95, 205]
        ({"point": (95.2, 150.0), "window": (80, 80, 221, 221)}, "peak_at_edge"),
    ],
)
def test_each_safeguard_fires(gray, kwargs, reason):
    sg = SG if reason != "peak_at_edge" else Safeguards(**{**SG.__dict__, "offset_radius": 1.0})
    reasons = assess(_evidence(**kwargs), ROI_, gray, sg, pool=2)
    assert reason in reasons
    assert reason in REASONS


def test_overexposure_fires(gray):
    gray[130:170, 135:165] = 255  # the whole template patch
    assert "overexposed" in assess(_evidence(), ROI_, gray, SG, pool=2)


def test_masked_matching_judges_what_is_left_of_the_tip(gray):
    from dataclasses import replace

    from fgam.safeguards import visible_structure

    masked = replace(SG, mask_clipped=True, min_valid_share=0.2, min_structure_share=0.4)
    assert masked.mask_level == 250 and SG.mask_level is None
    # The patch of a point at (150, 150) is rows 130..169 and columns 136..165 (rounded);
    # its bar is columns 146..155.
    half = gray.copy()
    half[130:150, 130:170] = 255  # the top half clipped: half the bar is still seen
    assert visible_structure(half, (150.0, 150.0), TEMPLATE, 250) == pytest.approx((0.5, 0.5))
    assert "overexposed" in assess(_evidence(), ROI_, half, SG, pool=2)  # over 20 % clipped
    assert "overexposed" not in assess(_evidence(), ROI_, half, masked, pool=2)
    bar = gray.copy()
    bar[130:170, 146:156] = 255  # a third of the patch, but all of the bar
    valid, structure = visible_structure(bar, (150.0, 150.0), TEMPLATE, 250)
    assert valid == pytest.approx(2 / 3) and structure == pytest.approx(1 / 3)
    assert "overexposed" in assess(_evidence(), ROI_, bar, masked, pool=2)
    most = gray.copy()
    most[130:164, 130:170] = 255  # 85 % clipped
    assert "overexposed" in assess(_evidence(), ROI_, most, masked, pool=2)
    assert visible_structure(gray, (5.0, 5.0), TEMPLATE, 250) == (0.0, 0.0)  # off the image


def test_saturated_fraction_counts_the_patch():
    img = np.zeros((100, 100), np.uint8)
    img[:, 50:] = 255
    # a 40x30 patch centred on x=49.5 straddles the edge half and half
    assert saturated_fraction(img, (49.5, 50.0), (40, 30), 250) == pytest.approx(0.5)
    assert saturated_fraction(img, (20.0, 50.0), (40, 30), 250) == 0.0


def test_saturated_fraction_counts_only_the_patchs_pixels_in_the_image():
    img = np.zeros((100, 100), np.uint8)
    img[:, :5] = 255
    # the patch spans x = -10 .. 19: its 20 columns in the image hold 5 clipped ones
    assert saturated_fraction(img, (5.0, 50.0), (40, 30), 250) == pytest.approx(0.25)
    assert saturated_fraction(img, (-40.0, 50.0), (40, 30), 250) == 1.0  # wholly outside


def test_refinement_checks(gray):
    from dataclasses import replace

    sg = replace(SG, refine_max_step=1.5)
    near = replace(_evidence(), refined=(150.8, 150.6), step=1.0)
    assert assess(near, ROI_, gray, sg, pool=2) == []
    assert near.final == (150.8, 150.6)
    # A step beyond the trusted one: the NCC peak is reported instead, and judged there.
    far = replace(_evidence(), refined=(151.5, 151.5), step=2.1, max_step=1.5)
    assert far.final == far.point
    assert assess(far, ROI_, gray, sg, pool=2) == []
    assert replace(far, max_step=None).final == (151.5, 151.5)  # no bound, no fall-back
    assert replace(far, step=1.5).final == (151.5, 151.5)  # the bound itself is trusted
    failed = replace(_evidence(), refine_failed=True)
    assert assess(failed, ROI_, gray, sg, pool=2) == ["refine_failed"]
    assert "refine_failed" in REASONS


def test_box_prior_judges_the_refined_point(gray):
    from dataclasses import replace

    moved = replace(_evidence(), refined=(150.0 + 0.35 * 100, 150.0), step=1.0)
    assert "off_box" in assess(moved, ROI_, gray, SG, pool=2)
    assert moved.final == (185.0, 150.0) and _evidence().final == (150.0, 150.0)


def test_overexposed_labels_judge_the_patch_of_the_best_template():
    from fgam.safeguards import overexposed_labels

    rng = np.random.default_rng(0)
    img = rng.integers(60, 140, (200, 300), dtype=np.uint8)
    img[60:140, 150:260] = 255  # a glare over the second label
    templates = [rng.integers(0, 256, (40, 30), dtype=np.uint8)]
    got = overexposed_labels(img, [(60.0, 100.0), (205.0, 100.0)], templates, SG)
    assert got.tolist() == [False, True]
    assert overexposed_labels(img, np.zeros((0, 2)), templates, SG).shape == (0,)


def test_with_the_network_point_the_verifier_replaces_the_positive_only_rules(gray):
    from dataclasses import replace

    # a rival nearly as high and a point far off the box prior: the verifier weighs those
    weak = replace(
        _evidence(score=0.7, second=0.69, point=(150.0 + 0.35 * 100, 150.0)),
        net_point=(187.0, 151.0),
        point_radius=6.0,
    )
    assert assess(weak, ROI_, gray, SG, pool=2) == []
    far = replace(weak, net_point=(195.0, 150.0))
    assert assess(far, ROI_, gray, SG, pool=2) == ["far_from_network"]
    # the refined point is the one judged
    moved = replace(weak, refined=(194.0, 151.0), step=9.0)
    assert "far_from_network" in assess(moved, ROI_, gray, SG, pool=2)
    # the NCC floor stays where nothing is clipped: a rule may weigh NCC at zero
    low = replace(weak, score=0.59)
    assert assess(low, ROI_, gray, SG, pool=2) == ["low_ncc"]
    assert under_ncc_floor(gray, low.final, low.score, TEMPLATE.shape, SG)
    assert not under_ncc_floor(gray, low.final, 0.6, TEMPLATE.shape, SG)
    # a glare lowers a right tip's plain NCC: a patch with clipped pixels is left to the rule
    gray[150, 180:190] = 255
    assert assess(low, ROI_, gray, SG, pool=2) == []
    assert not under_ncc_floor(gray, low.final, low.score, TEMPLATE.shape, SG)


def test_calibrate_fits_its_thresholds_and_keeps_every_stated_field(tmp_path):
    from dataclasses import replace

    from fgam.dataset import load_coco
    from fgam.modeldir import default_model_dir, load_model_dir
    from fgam.safeguards import calibrate
    from fgam.synth import write_synthetic_dataset

    files = load_model_dir(default_model_dir())
    stated = replace(
        files.config.safeguards,
        saturation_fraction=0.7,
        refine_max_step=1.9,
        mask_clipped=False,
        min_valid_share=0.3,
    )
    config = replace(files.config, safeguards=stated)
    dataset = load_coco(write_synthetic_dataset(tmp_path, 3, seed=11))
    fitted = calibrate(dataset, files.templates, config)
    for name in ("saturation_level", "saturation_fraction", "refine_max_step", "mask_clipped",
                 "min_valid_share", "min_structure_share"):  # fmt: skip
        assert getattr(fitted, name) == getattr(stated, name), name
    assert fitted.exclusion_px == min(t.shape[0] for t in files.templates) / 2
    assert 0.3 <= fitted.ncc_floor < 1.0 and 0.8 <= fitted.ambiguity_ratio <= 0.99
