"""The darknet weights reader, on files the tests write byte by byte in darknet's layout."""

from __future__ import annotations

import struct

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from fgam.errors import InvalidModel  # noqa: E402
from fgam.train.darknet import (  # noqa: E402
    YOLOV3_TINY_CONVS,
    ConvSpec,
    load_pretrained,
    read_darknet_weights,
    write_darknet_weights,
)
from fgam.train.model import ArchConfig, build_model  # noqa: E402

SMALL = (ConvSpec(4, 3, 3, True), ConvSpec(2, 4, 1, False))


def _raw_file(path, major, minor, seen, specs, rng):
    """Write a weights file by hand; return the arrays in file order per layer."""
    layers = []
    with open(path, "wb") as f:
        f.write(struct.pack("<3i", major, minor, 0))
        wide = major * 10 + minor >= 2 and major < 1000 and minor < 1000
        f.write(struct.pack("<q" if wide else "<i", seen))
        for s in specs:
            parts = [rng.standard_normal(s.filters).astype("<f4")]
            if s.batch_norm:
                parts += [rng.standard_normal(s.filters).astype("<f4") for _ in range(2)]
                parts.append(rng.uniform(0.5, 2, s.filters).astype("<f4"))
            parts.append(rng.standard_normal((s.filters, s.channels, s.size, s.size)).astype("<f4"))
            for p in parts:
                f.write(p.tobytes())
            layers.append(parts)
    return layers


@pytest.mark.parametrize(("major", "minor", "seen"), [(0, 2, 2**40 + 7), (0, 1, 123456)])
def test_reader_parses_header_and_layers(tmp_path, major, minor, seen):
    rng = np.random.default_rng(0)
    path = tmp_path / "w.weights"
    layers = _raw_file(path, major, minor, seen, SMALL, rng)
    w = read_darknet_weights(path, SMALL)
    assert (w.major, w.minor, w.revision, w.seen) == (major, minor, 0, seen)
    bn, plain = w.convs
    np.testing.assert_array_equal(bn.bias, layers[0][0])  # beta
    np.testing.assert_array_equal(bn.gamma, layers[0][1])
    np.testing.assert_array_equal(bn.running_mean, layers[0][2])
    np.testing.assert_array_equal(bn.running_var, layers[0][3])
    np.testing.assert_array_equal(bn.weight, layers[0][4])
    assert bn.weight.shape == (4, 3, 3, 3)
    assert plain.gamma is None
    np.testing.assert_array_equal(plain.bias, layers[1][0])
    np.testing.assert_array_equal(plain.weight, layers[1][1])


def test_writer_round_trips(tmp_path):
    rng = np.random.default_rng(1)
    _raw_file(tmp_path / "a.weights", 0, 2, 99, SMALL, rng)
    w = read_darknet_weights(tmp_path / "a.weights", SMALL)
    write_darknet_weights(tmp_path / "b.weights", w)
    assert (tmp_path / "a.weights").read_bytes() == (tmp_path / "b.weights").read_bytes()


def test_reader_rejects_wrong_sizes(tmp_path):
    rng = np.random.default_rng(2)
    path = tmp_path / "w.weights"
    _raw_file(path, 0, 2, 1, SMALL, rng)
    data = path.read_bytes()
    path.write_bytes(data[:-4])
    with pytest.raises(InvalidModel, match="the cfg needs"):
        read_darknet_weights(path, SMALL)
    path.write_bytes(data + b"\0" * 8)
    with pytest.raises(InvalidModel, match="another architecture"):
        read_darknet_weights(path, SMALL)
    path.write_bytes(b"\0" * 6)
    with pytest.raises(InvalidModel, match="too short"):
        read_darknet_weights(path, SMALL)
    with pytest.raises(InvalidModel, match="cannot read"):
        read_darknet_weights(tmp_path / "missing.weights", SMALL)


def _tiny_file(tmp_path, seed=3):
    path = tmp_path / "yolov3-tiny.weights"
    _raw_file(path, 0, 2, 32013312, YOLOV3_TINY_CONVS, np.random.default_rng(seed))
    return path


@pytest.mark.parametrize("arch", ["fgam", "yolov3-tiny"])
def test_pretrained_front_loads_and_folds_rgb(tmp_path, arch):
    w = read_darknet_weights(_tiny_file(tmp_path))
    model = build_model(ArchConfig(arch, 1.0, (64, 64) if arch == "fgam" else (64, 64)))
    n = load_pretrained(model, w)
    assert n == len(model.pretrained_layers) == (5 if arch == "fgam" else 11)
    first = model.pretrained_layers[0][1]
    np.testing.assert_allclose(
        first[0].weight.detach().numpy(), w.convs[0].weight.sum(axis=1, keepdims=True), rtol=1e-6
    )
    np.testing.assert_array_equal(first[1].running_var.numpy(), w.convs[0].running_var)
    # a gray image through the folded filter == the RGB filters on R = G = B
    gray = torch.rand(1, 1, 8, 8)
    rgb_w = torch.from_numpy(w.convs[0].weight)
    ref = torch.nn.functional.conv2d(gray.expand(1, 3, 8, 8), rgb_w, padding=1)
    got = torch.nn.functional.conv2d(gray, first[0].weight, padding=1)
    torch.testing.assert_close(got, ref, atol=1e-4, rtol=1e-4)
    idx, last = model.pretrained_layers[-1]
    np.testing.assert_array_equal(last[0].weight.detach().numpy(), w.convs[idx].weight)


def test_thinner_model_takes_leading_filters(tmp_path):
    w = read_darknet_weights(_tiny_file(tmp_path))
    model = build_model(ArchConfig("fgam", 0.5, (64, 64)))
    load_pretrained(model, w)
    conv = model.pretrained_layers[2][1][0]
    np.testing.assert_array_equal(conv.weight.detach().numpy(), w.convs[2].weight[:32, :16])


def test_wider_model_is_rejected(tmp_path):
    w = read_darknet_weights(_tiny_file(tmp_path))
    with pytest.raises(InvalidModel, match="darknet convolution 0"):
        load_pretrained(build_model(ArchConfig("fgam", 2.0, (64, 64))), w)
