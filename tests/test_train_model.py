"""Architectures: output layout, strides, cost, configuration errors."""

from __future__ import annotations

import pytest

torch = pytest.importorskip("torch")

from fgam.train.model import ArchConfig, build_model, profile_model  # noqa: E402
from fgam.train.options import DEFAULT_INPUT, DEFAULT_WIDTH  # noqa: E402


@pytest.mark.parametrize("keypoints", [0, 1])
@pytest.mark.parametrize(
    ("arch", "size", "strides"),
    [("fgam", (64, 80), (8, 4)), ("yolov3-tiny", (64, 96), (32, 16))],
)
def test_heads_follow_the_modeldir_layout(arch, size, strides, keypoints):
    config = ArchConfig(arch, 0.25, size, num_anchors=3, num_classes=1, keypoints=keypoints)
    model = build_model(config)
    assert model.strides == strides
    outs = model(torch.zeros(2, 1, *size))
    assert len(outs) == 2
    for out, s in zip(outs, strides, strict=True):
        assert out.shape == (2, 3 * (6 + 2 * keypoints), size[0] // s, size[1] // s)


def test_old_checkpoints_have_no_keypoints():
    old = ArchConfig().to_dict()
    del old["keypoints"]
    assert ArchConfig.from_dict(old).keypoints == 0
    assert ArchConfig().keypoints == 1
    with pytest.raises(ValueError, match="keypoints"):
        ArchConfig(keypoints=2)


def test_default_fgam_costs_at_most_2_gflops_and_keeps_4_to_5():
    size = DEFAULT_INPUT["fgam"]
    assert size[0] * 5 == size[1] * 4
    model = build_model(ArchConfig("fgam", DEFAULT_WIDTH["fgam"], size))
    params, macs = profile_model(model, size)
    assert 2 * macs <= 2e9
    tiny = build_model(ArchConfig("yolov3-tiny", 1.0, (416, 416)))
    _, tiny_macs = profile_model(tiny, (416, 416))
    # darknet reports 5.56 BFLOPs for 80 classes; with 1 class about 5.3
    assert 5.0e9 < 2 * tiny_macs < 5.6e9
    assert macs < 0.25 * tiny_macs


def test_width_multiplier_scales_the_cost():
    size = (64, 80)
    _, m1 = profile_model(build_model(ArchConfig("fgam", 1.0, size)), size)
    _, m2 = profile_model(build_model(ArchConfig("fgam", 0.5, size)), size)
    assert 0.2 < m2 / m1 < 0.35


def test_fgam_has_1x1_layers_before_upsample_concat_and_heads():
    model = build_model(ArchConfig("fgam", 1.0, (64, 80)))
    assert model.pre_upsample[0].kernel_size == (1, 1)
    assert model.pre_concat[0].kernel_size == (1, 1)
    assert model.deep[-1][0].kernel_size == (1, 1)
    assert model.shallow[-1][0].kernel_size == (1, 1)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"arch": "resnet"}, "unknown architecture"),
        ({"width": 0.0}, "width"),
        ({"input_size": (100, 80)}, "multiples of 8"),
        ({"arch": "yolov3-tiny", "input_size": (256, 336)}, "multiples of 32"),
    ],
)
def test_bad_config_raises(kwargs, match):
    with pytest.raises(ValueError, match=match):
        ArchConfig(**kwargs)


def test_config_round_trips():
    c = ArchConfig("fgam", 0.75, (320, 400))
    assert ArchConfig.from_dict(c.to_dict()) == c
