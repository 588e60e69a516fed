"""The localizer with the bundled model, on synthetic scenes it was not trained on."""

import dataclasses
import json
import subprocess
import sys
import threading

import cv2
import numpy as np
import pytest

import fgam
from fgam.attention import preprocess
from fgam.errors import InvalidImage
from fgam.localizer import LocalizationAlarm, Result


def _errors(result, scene):
    labels = np.array([lab.point for lab in scene.labels])
    pts = np.array([(p.x, p.y) for p in result.points]).reshape(-1, 2)
    d = np.hypot(*(pts[:, None, :] - labels[None]).transpose(2, 0, 1))
    return d.min(axis=1)


def test_points_on_unseen_scenes(localizer, scenes):
    found = 0
    for scene in scenes:
        result = localizer.localize(scene.image)
        # Never a wrong point: every point given lies on a labelled tip.
        assert np.all(_errors(result, scene) <= 2.0), result
        if not scene.overexposed:
            assert result.ok, result.alarm
        found += len(result.points)
    assert found >= 2 * len(scenes) - 1


def test_result_fields_and_json(localizer, scenes):
    result = localizer.localize(scenes[0].image)
    assert isinstance(result, Result) and result.ok and result.alarm is None
    assert result.k == 2 and len(result.points) == 2 and result.image_size == (1024, 1280)
    for p in result.points:
        x0, y0, x1, y1 = p.box
        assert 0.85 <= p.confidence <= 1.0
        assert x0 - 40 <= p.x <= x1 + 40 and y0 - 40 <= p.y <= y1 + 40
        assert -1.0 <= p.score <= 1.0
    stages = {"read", "attention", "decode", "match", "refine", "verify", "total"}
    assert set(result.timings_ms) == stages
    parts = sum(v for k, v in result.timings_ms.items() if k != "total")
    assert parts == pytest.approx(result.timings_ms["total"], rel=1e-6)
    data = json.loads(result.to_json())
    assert data["ok"] is True and len(data["points"]) == 2
    assert data["points"][0]["x"] == pytest.approx(result.points[0].x)


def test_points_are_ordered_along_their_spread(localizer, scenes):
    for scene in scenes[:3]:
        pts = localizer.localize(scene.image).points
        if len(pts) == 2:
            dx, dy = abs(pts[1].x - pts[0].x), abs(pts[1].y - pts[0].y)
            key = "x" if dx >= dy else "y"
            assert getattr(pts[0], key) <= getattr(pts[1], key)


def test_blank_and_noise_images_raise_an_alarm_not_a_point(localizer, rng):
    for img in (
        np.full((1024, 1280), 90, np.uint8),
        rng.integers(0, 256, (1024, 1280), dtype=np.uint8),
    ):
        result = localizer.localize(img)
        assert not result.ok and result.points == ()
        assert "0 of 2 points" in result.alarm
        assert "overexposed" not in result.alarm and "underexposed" not in result.alarm


def test_an_alarm_names_an_image_clipped_or_dark(localizer, scenes):
    # A scene as a 12-bit camera sends it, passed on wrongly: shifted into the top bits
    # of 16 and read at 12 (mostly clipped), or cut to its top 8 bits of 16 (dark).
    level = localizer.config.safeguards.saturation_level
    twelve = scenes[0].image.astype(np.uint16) << 4
    for image, said in (
        (np.minimum(scenes[0].image.astype(np.int32) * 6, 255).astype(np.uint8), "overexposed"),
        ((twelve >> 8).astype(np.uint8), "underexposed"),
    ):
        result = localizer.localize(image)
        assert not result.ok
        assert said in result.alarm, result.alarm
    clipped = np.full((1024, 1280), level, np.uint8)
    assert f"100% of the image is at the clip level {level}" in localizer.localize(clipped).alarm


def test_overexposed_tip_is_an_alarm(localizer, scenes):
    scene = next(s for s in scenes if not s.overexposed)
    img = scene.image.copy()
    x, y = scene.labels[0].point
    cv2.circle(img, (int(x), int(y)), 45, 255, -1)
    result = localizer.localize(img)
    assert not result.ok
    assert np.all(_errors(result, scene) <= 2.0)
    assert "1 of 2 points" in result.alarm or "0 of 2 points" in result.alarm


def test_other_image_sizes_map_back(localizer, scenes):
    scene = scenes[1]
    padded = cv2.copyMakeBorder(scene.image, 0, 96, 0, 120, cv2.BORDER_REFLECT)
    base = localizer.localize(scene.image)
    result = localizer.localize(padded)
    assert result.image_size == (1120, 1400)
    assert result.ok, result.alarm
    for a, b in zip(base.points, result.points, strict=True):
        assert abs(a.x - b.x) < 0.5 and abs(a.y - b.y) < 0.5


def test_paths_and_colour_arrays_give_the_same_points(localizer, scenes, tmp_path):
    img = scenes[2].image
    base = localizer.localize(img)
    png = tmp_path / "s.png"
    cv2.imwrite(str(png), img)
    tif = tmp_path / "s16.tif"
    cv2.imwrite(str(tif), img.astype(np.uint16) << 8)
    bmp = tmp_path / "s.bmp"
    cv2.imwrite(str(bmp), img)
    for source in (png, bmp, cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)):
        other = localizer.localize(source)
        assert [(p.x, p.y) for p in other.points] == [(p.x, p.y) for p in base.points]
    # 16 bit is scaled back to 8 with rounding: grey levels may move by one.
    other = localizer.localize(str(tif))
    assert len(other.points) == len(base.points)
    for a, b in zip(other.points, base.points, strict=True):
        assert abs(a.x - b.x) < 0.05 and abs(a.y - b.y) < 0.05


def test_bad_inputs_raise_invalid_image(localizer, tmp_path):
    for bad in (
        np.zeros((1024, 1280), np.float32),
        np.zeros((10, 10), np.uint8),
        np.zeros((1024, 1280, 2), np.uint8),
        tmp_path / "missing.png",
        42,
    ):
        with pytest.raises(InvalidImage):
            localizer.localize(bad)


def test_shared_between_threads(localizer, scenes):
    expected = [[(p.x, p.y) for p in localizer.localize(s.image).points] for s in scenes]
    got: dict[int, list] = {}
    errors = []

    def work(t):
        try:
            got[t] = [[(p.x, p.y) for p in localizer.localize(s.image).points] for s in scenes]
        except Exception as exc:  # pragma: no cover - reported below
            errors.append(exc)

    threads = [threading.Thread(target=work, args=(t,)) for t in range(4)]
    for th in threads:
        th.start()
    for th in threads:
        th.join()
    assert not errors
    assert all(v == expected for v in got.values())


def test_module_level_localize(scenes, rng):
    pts = fgam.localize(scenes[0].image)
    assert len(pts) == 2 and all(isinstance(p, fgam.Point) for p in pts)
    with pytest.raises(LocalizationAlarm) as exc:
        fgam.localize(np.full((1024, 1280), 90, np.uint8))
    assert exc.value.result.ok is False and exc.value.result.alarm


def test_runtime_never_imports_torch(tmp_path, scenes):
    png = tmp_path / "s.png"
    cv2.imwrite(str(png), scenes[0].image)
    code = (
        "import sys, fgam; pts = fgam.localize(sys.argv[1]); "
        "import fgam.evaluate, fgam.bench, fgam.cli; "
        "assert 'torch' not in sys.modules, 'torch was imported'; print(len(pts))"
    )
    out = subprocess.run(
        [sys.executable, "-c", code, str(png)], capture_output=True, text=True, timeout=120
    )
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "2"


def test_json_is_strict_when_a_rejection_has_no_point(localizer):
    from fgam.localizer import Rejection

    result = localizer.localize(np.zeros((1024, 1280), np.uint8))
    nan_rej = Rejection(
        (0.0, 0.0, 10.0, 10.0), 0.9, float("nan"), float("nan"), float("-inf"), ("no_fit",)
    )
    odd = Result(
        points=(),
        ok=False,
        alarm="x",
        rejected=(nan_rej,),
        rois=result.rois,
        timings_ms=result.timings_ms,
        image_size=result.image_size,
        k=2,
    )
    text = odd.to_json()
    assert "NaN" not in text and "Infinity" not in text
    rej = json.loads(text)["rejected"][0]
    assert rej["x"] is None and rej["score"] is None and rej["reasons"] == ["no_fit"]


def test_load_refuses_an_empty_path_and_unbounded_threads():
    from fgam.errors import InvalidArgument, InvalidModel
    from fgam.localizer import Localizer

    with pytest.raises(InvalidModel, match="empty path"):
        Localizer.load("")
    for threads in (0, 100000, True, 2.5):
        with pytest.raises(InvalidArgument, match="threads"):
            Localizer.load(None, threads=threads)
    for margin in (-1, float("nan"), float("inf"), "20", True, 1e6):
        with pytest.raises(InvalidArgument, match="search_margin"):
            Localizer.load(None, search_margin=margin)
    with pytest.raises(InvalidArgument, match="optimization"):
        Localizer.load(None, optimization="x")


def test_repr_names_the_model_in_a_line(localizer):
    text = repr(localizer)
    assert text.startswith("Localizer(k=2, templates=8 of 30x40, 40x30 px (HxW)")
    assert "\n" not in text and len(text) < 200


def test_candidates_hold_every_point_with_its_logit(localizer, scenes, rng):
    threshold = localizer.verifier.threshold
    for scene in scenes:
        result = localizer.localize(scene.image)
        cands = localizer.candidates(scene.image)
        inspected, judged = localizer.inspect(scene.image)  # one pass gives both
        assert inspected.points == result.points and judged == cands
        assert all(0 <= c.roi < len(result.rois) for c in cands)
        judged = {(c.x, c.y): c for c in cands if c.logit is not None}
        for p in result.points:
            # The point given is a candidate the rule accepts, in the ROI of its box.
            c = judged[(p.x, p.y)]
            assert c.logit > threshold and result.rois[c.roi].box == p.box
            assert c.score == p.score and c.template == p.template
        for rej in result.rejected:
            if "verifier" in rej.reasons:
                assert judged[(rej.x, rej.y)].logit <= threshold
    # No ROI, no candidate.
    assert localizer.candidates(np.full((1024, 1280), 90, np.uint8)) == ()


def _with_confidence(tmp_path, name, **fields):
    import shutil

    from fgam.modeldir import default_model_dir

    out = tmp_path / name
    shutil.copytree(default_model_dir(), out)
    path = out / "fgam.json"
    data = json.loads(path.read_text())
    data.update(fields)
    path.write_text(json.dumps(data))
    return fgam.Localizer.load(out)


def test_a_refiner_step_beyond_the_trusted_one_reports_the_ncc_peak(localizer, scenes, tmp_path):
    scene = next(s for s in scenes if not s.overexposed)
    usual = localizer.localize(scene.image)
    from fgam.modeldir import default_model_dir

    safeguards = json.loads((default_model_dir() / "fgam.json").read_text())["safeguards"]
    # Every step longer than the bound: each candidate falls back to its NCC peak, the
    # place a model without a refiner judges its candidates at; none is turned down for it.
    distrust = _with_confidence(
        tmp_path, "distrust", safeguards={**safeguards, "refine_max_step": 1e-6}
    )
    unrefined = _with_confidence(tmp_path, "unrefined", refiner=None)
    result, judged = distrust.inspect(scene.image)
    assert result.ok, result.alarm
    peaks = {(c.x, c.y) for c in unrefined.candidates(scene.image)}
    assert {(c.x, c.y) for c in judged} <= peaks
    assert {(p.x, p.y) for p in result.points} <= peaks
    assert [(p.x, p.y) for p in result.points] != [(p.x, p.y) for p in usual.points]
    assert np.all(_errors(result, scene) <= 2.0)


def test_fewer_than_k_rois_at_the_confidence_are_filled_from_below_it(localizer, scenes, tmp_path):
    assert localizer.config.fill_confidence == 0.25
    scene = next(s for s in scenes if not s.overexposed)
    usual = localizer.localize(scene.image)
    low, high = sorted(r.confidence for r in usual.rois)
    # One tip reaches the confidence, the other does not: without a fill the detector gives
    # one ROI, and says at which confidence; with one, the other tip comes from below it.
    level = round((low + high) / 2, 6)
    strict = _with_confidence(tmp_path, "strict", confidence=level, fill_confidence=None)
    filled = _with_confidence(tmp_path, "filled", confidence=level, fill_confidence=0.25)
    bare, full = strict.localize(scene.image), filled.localize(scene.image)
    assert len(bare.rois) == 1 and not bare.ok
    assert f"1 ROI(s) with confidence >= {level:g}" in bare.alarm
    assert full.ok and [r.confidence for r in full.rois] == [high, low]
    assert [(p.x, p.y) for p in full.points] == [(p.x, p.y) for p in usual.points]
    assert np.all(_errors(full, scene) <= 2.0)
    # a candidate of the ROI below the confidence must clear the rule by a margin more: the
    # whole of FILL_MARGIN at the fill's floor, less the closer the ROI comes to `level`
    from fgam.verify import FILL_MARGIN

    thresholds = {c.roi: c.threshold for c in filled.candidates(scene.image)}
    rule = filled.verifier.threshold
    margin = FILL_MARGIN * (level - low) / (level - 0.25)
    assert 0 < margin < FILL_MARGIN
    assert thresholds == {0: rule, 1: pytest.approx(rule + margin)}
    # the attention stage alone keeps to the model's confidence
    assert strict.detect(scene.image) == filled.detect(scene.image) == list(bare.rois)
    # no ROI at the confidence: both come from below it, each held to its own margin
    above = 0.9999
    none = _with_confidence(tmp_path, "none", confidence=above, fill_confidence=0.25)
    result, judged = none.inspect(scene.image)
    assert [r.confidence for r in result.rois] == [high, low]
    assert {c.roi: c.threshold for c in judged} == {
        i: pytest.approx(rule + FILL_MARGIN * (above - c) / (above - 0.25))
        for i, c in enumerate((high, low))
    }
    assert [(p.x, p.y) for p in result.points] == [(p.x, p.y) for p in usual.points]
    # without a fill the same scene gets no ROI, and the alarm says at which confidence
    bare_none = _with_confidence(tmp_path, "bare", confidence=above, fill_confidence=None)
    result = bare_none.localize(scene.image)
    assert result.rois == () and f"0 ROI(s) with confidence >= {above:g}" in result.alarm


def test_two_rois_on_one_tip_leave_room_for_the_other_tip(localizer, scenes):
    # An NMS that lets every overlapping box through: the top k boxes by confidence lie on
    # one tip. The localizer drops a box whose network point another kept box has, so the
    # k ROIs it searches still hold the k tips.
    loose = dataclasses.replace(localizer.config, nms_iou=0.999)
    loc = dataclasses.replace(localizer, config=loose)
    gray = scenes[0].image
    outputs = loc.attention.forward(preprocess(gray, loose.input_size))
    plain = loc.attention.rois_from_outputs(outputs, gray.shape, 0.25, loose.k, 0.999)
    a, b = (np.array(r.point) for r in plain[:2])
    assert np.hypot(*(a - b)) < 5  # the test's premise: both on one tip
    result = loc.localize(gray)
    assert result.ok, result.alarm
    labels = np.array([lab.point for lab in scenes[0].labels])
    found = np.array([(p.x, p.y) for p in result.points])
    assert (np.hypot(*(labels[:, None] - found[None]).transpose(2, 0, 1)).min(axis=1) < 7).all()
