"""Tests of the learned sub-pixel refiner (fgam.refine)."""

from __future__ import annotations

import numpy as np
import pytest

from fgam.errors import InvalidModel
from fgam.matcher import locate
from fgam.refine import (
    Refiner,
    _offset_map,
    _to_template_frames,
    fit_refiner,
    load_refiner,
    save_refiner,
)
from fgam.templates import _dihedral, find_orientations

SIZE = 120


def _lit_bar(tip: tuple[float, float], tilt: float, rng: np.random.Generator) -> np.ndarray:
    """A 32 px bar from the left ending at `tip`, lit unevenly across (by `tilt`), noisy.

    The shading's asymmetry pulls an averaged template's NCC peak across the bar, by an
    amount that depends on `tilt`: the error a refiner should learn to undo.
    """
    xs = np.arange(SIZE, dtype=np.float64)[None, :]
    ys = np.arange(SIZE, dtype=np.float64)[:, None]
    u = np.clip((ys - tip[1]) / 16.0, -1, 1)
    sd = np.maximum(np.abs(ys - tip[1]) - 16.0, xs - tip[0])
    cov = np.clip(0.5 - sd, 0.0, 1.0)
    glint = 30.0 * np.exp(-((u - tilt) ** 2) / 0.05)
    shade = 110.0 + 50.0 * np.cos(u * 1.2) + 45.0 * tilt * u + glint
    img = 40.0 + cov * (shade - 40.0) + rng.normal(0.0, 1.5, (SIZE, SIZE))
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


def _rotate(img: np.ndarray, point: tuple[float, float], k: int):
    """`img` turned by ``np.rot90(img, k)`` and where `point` lands."""
    x, y = point
    for _ in range(k % 4):
        x, y = y, img.shape[1] - 1 - x
        img = np.rot90(img)
    return np.ascontiguousarray(img), (x, y)


def _scenes(n: int, seed: int, turns: bool = True):
    rng = np.random.default_rng(seed)
    images, points = [], []
    for i in range(n):
        tip = (SIZE / 2 + rng.uniform(-4, 4), SIZE / 2 + rng.uniform(-4, 4))
        img, p = _rotate(_lit_bar(tip, rng.uniform(-1, 1), rng), tip, i % 4 if turns else 0)
        images.append(img)
        points.append(np.array([p]))
    return images, points


@pytest.fixture(scope="module")
def fitted():
    images, points = _scenes(48, seed=0)
    orientations = find_orientations(images, points)
    return images, points, orientations, fit_refiner(images, points, orientations)


def _ncc_points(images, points, orientations):
    templates = [o.template for o in orientations]
    out = []
    for img, p in zip(images, points, strict=True):
        x, y = p[0]
        res = locate(img, templates, [(x - 40, y - 40, x + 40, y + 40)], pool=2)
        assert res.status[0] == 0
        out.append((tuple(res.points[0]), int(res.template_index[0])))
    return out


def test_refiner_undoes_the_shading_error_on_new_images(fitted):
    _, _, orientations, fit = fitted
    assert len(orientations) >= 4  # the four turns
    assert fit.refiner is not None
    assert fit.refined_error_px < 0.7 * fit.ncc_error_px
    images, points = _scenes(24, seed=1)
    before, after = [], []
    for (p, t), label in zip(_ncc_points(images, points, orientations), points, strict=True):
        img = images[len(before)]
        (x, y), step = fit.refiner.refine(img, p, t)
        assert step <= fit.max_step
        before.append(np.hypot(*(np.subtract(p, label[0]))))
        after.append(np.hypot(x - label[0][0], y - label[0][1]))
    assert np.mean(before) > 0.25  # the shading does bias NCC
    assert np.mean(after) < 0.6 * np.mean(before)


def test_every_orientation_corrects_in_its_own_frame(fitted):
    """A patch cut beside the label is sent back to it, whatever the tip's orientation."""
    images, points, orientations, fit = fitted
    for t, o in enumerate(orientations):
        for i, j in o.members[:3]:
            label = points[i][j]
            for delta in ((1.0, 0.0), (0.0, -1.0), (-0.7, 0.7)):
                start = (label[0] + delta[0], label[1] + delta[1])
                (x, y), step = fit.refiner.refine(images[i], start, t)
                assert np.hypot(x - label[0], y - label[1]) < 0.4
                assert step == pytest.approx(np.hypot(*delta), abs=0.4)


def test_template_frames_agree_with_the_reference_frame():
    rng = np.random.default_rng(3)
    ref_shape = (6, 4)
    w = rng.normal(size=(24, 2))
    b = rng.normal(size=2)
    ws, bs = _to_template_frames(w, b, ref_shape, range(8))
    for t in range(8):
        patch_ref = rng.normal(size=ref_shape)
        patch = _dihedral(patch_ref, t)  # the same patch seen in orientation t's frame
        want = _offset_map(t) @ (patch_ref.ravel() @ w + b)
        got = ws[t].reshape(2, -1) @ patch.ravel() + bs[t]
        np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)


def test_offset_map_follows_the_pixels():
    a = np.zeros((9, 9))
    a[4, 4 + 2] = 1.0  # two px right of the centre (x = +2)
    a[4 - 1, 4] = 2.0  # one px up (y = -1)
    for t in range(8):
        b = _dihedral(a, t)
        (i1, j1), (i2, j2) = np.argwhere(b == 1.0)[0], np.argwhere(b == 2.0)[0]
        m = _offset_map(t)
        np.testing.assert_array_equal(m @ (2, 0), (j1 - 4, i1 - 4))
        np.testing.assert_array_equal(m @ (0, -1), (j2 - 4, i2 - 4))


def test_refiner_is_dropped_when_it_does_not_beat_ncc(fitted):
    images, points, orientations, _ = fitted
    fit = fit_refiner(images, points, orientations, min_t=1e9, penalties=(300.0,))
    assert fit.refiner is None
    assert fit.ncc_error_px > 0 and fit.refined_error_px < fit.ncc_error_px
    summary = fit.summary()
    assert summary["used"] is False and summary["max_step_px"] is None


def test_fit_is_deterministic(fitted):
    images, points, orientations, _ = fitted
    fit, again = (
        fit_refiner(images, points, orientations, penalties=(100.0, 300.0), samples_per_tip=10)
        for _ in range(2)
    )
    for a, b in zip(fit.refiner.weights, again.refiner.weights, strict=True):
        for u, v in zip(a, b, strict=True):
            np.testing.assert_array_equal(u, v)
    assert fit.summary() == again.summary()


def test_flat_patch_gives_none(fitted):
    _, _, _, fit = fitted
    assert fit.refiner.refine(np.full((SIZE, SIZE), 90, np.uint8), (60.0, 60.0), 0) is None


def test_save_and_load_round_trip(tmp_path, fitted):
    images, _, orientations, fit = fitted
    path = save_refiner(tmp_path / "refine.npz", fit.refiner)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["refine.npz"]
    back = load_refiner(path, [o.template.shape for o in orientations])
    for t in range(len(orientations)):
        assert back.refine(images[0], (60.3, 59.6), t) == fit.refiner.refine(
            images[0], (60.3, 59.6), t
        )


def test_load_refuses_other_templates_and_corrupt_files(tmp_path, fitted):
    _, _, orientations, fit = fitted
    path = save_refiner(tmp_path / "refine.npz", fit.refiner)
    with pytest.raises(InvalidModel, match="shapes"):
        load_refiner(path, [(40, 30)] * (len(orientations) + 1))
    (tmp_path / "bad.npz").write_bytes(b"not a zip")
    with pytest.raises(InvalidModel, match="bad.npz"):
        load_refiner(tmp_path / "bad.npz", [o.template.shape for o in orientations])
    with pytest.raises(InvalidModel, match="missing.npz"):
        load_refiner(tmp_path / "missing.npz", [(40, 30)])
    data = path.read_bytes()
    for cut in (len(data) // 2, len(data) - 30):
        (tmp_path / "cut.npz").write_bytes(data[:cut])
        with pytest.raises(InvalidModel, match="cut.npz"):
            load_refiner(tmp_path / "cut.npz", [o.template.shape for o in orientations])
    arrays = fit.refiner.to_arrays()
    arrays["weight_0_0"] = np.full_like(arrays["weight_0_0"], np.nan)
    with pytest.raises(InvalidModel, match="finite"):
        Refiner.from_arrays(arrays)
    arrays = fit.refiner.to_arrays()
    del arrays["bias_1"]
    with pytest.raises(InvalidModel, match="bias_1"):
        Refiner.from_arrays(arrays)


def test_files_with_the_old_step_bound_still_load(tmp_path, fitted):
    images, _, orientations, fit = fitted
    arrays = {**fit.refiner.to_arrays(), "max_step": np.array(2.5)}
    np.savez(tmp_path / "old.npz", **arrays)
    back = load_refiner(tmp_path / "old.npz", [o.template.shape for o in orientations])
    assert back.refine(images[0], (60.3, 59.6), 0) == fit.refiner.refine(images[0], (60.3, 59.6), 0)


def test_fit_rejects_bad_arguments(fitted):
    images, points, orientations, _ = fitted
    with pytest.raises(ValueError, match="folds"):
        fit_refiner(images, points, orientations, folds=1)
    with pytest.raises(ValueError, match="steps"):
        fit_refiner(images, points, orientations, steps=(1.0, 0.0))


def test_noisy_labels_still_teach_it_the_true_point():
    """Labels clicked by people scatter by a pixel or so; the refiner still pays off."""
    images, exact = _scenes(48, seed=0)
    rng = np.random.default_rng(9)
    noisy = [p + rng.normal(0.0, 0.7, p.shape) for p in exact]
    orientations = find_orientations(images, noisy)
    fit = fit_refiner(images, noisy, orientations, penalties=(100.0, 300.0, 1000.0))
    assert fit.refiner is not None and fit.t_statistic >= 2.0
    new_images, new_points = _scenes(24, seed=1)
    ncc = _ncc_points(new_images, new_points, orientations)
    before = [np.hypot(*np.subtract(p, q[0])) for (p, _), q in zip(ncc, new_points, strict=True)]
    after = []
    for img, (p, t), q in zip(new_images, ncc, new_points, strict=True):
        (x, y), _ = fit.refiner.refine(img, p, t)
        after.append(np.hypot(x - q[0][0], y - q[0][1]))
    assert np.mean(after) < 0.8 * np.mean(before)


def test_a_template_index_out_of_range_is_refused(fitted):
    images, points, orientations, fit = fitted
    n = len(orientations)
    for bad in (-1, n):  # -1: the matcher's "no template"
        with pytest.raises(ValueError, match=f"template must be an index from 0 to {n - 1}"):
            fit.refiner.refine(images[0], points[0][0], bad)
