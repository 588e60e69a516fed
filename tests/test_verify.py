"""The accept rule: features, the cross-validated fit, storage, and its use by the localizer."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from fgam.errors import InvalidModel
from fgam.matcher import locate
from fgam.verify import (
    FEATURES,
    LEGACY_FEATURES,
    MIN_THRESHOLD,
    WEIGHT_SIGNS,
    Verifier,
    best_context_score,
    candidate_features,
    context_score,
    context_shape,
    describe_candidates,
    fit_verifier,
    glare_features,
    load_context,
    save_context,
    unit_context,
)


def _candidates(rng, n_images=40, per_image=6):
    """Features of right candidates (high NCC, near the network's point) and wrong ones."""
    feats, labels, groups = [], [], []
    for img in range(n_images):
        for j in range(per_image):
            right = j < 2
            ncc = rng.uniform(0.8, 0.95) if right else rng.uniform(0.3, 0.75)
            dist = rng.uniform(0.0, 0.4) if right else rng.uniform(0.2, 2.0)
            ctx = rng.uniform(0.6, 0.9) if right else rng.uniform(-0.2, 0.6)
            glare = [ncc + rng.normal(0, 0.02), rng.uniform(0, 0.3)]  # glare NCC, clipped
            feats.append([ncc, rng.uniform(0, 0.9), dist, ctx, rng.uniform(0, 1.0), *glare])
            labels.append(1.0 if right else 0.0)
            groups.append(img)
    return np.array(feats), np.array(labels), np.array(groups)


def _contexts():
    return [np.random.default_rng(1).random(context_shape((40, 30))).astype(np.float32)]


def test_fit_puts_the_threshold_above_every_held_out_negative(rng):
    x, y, g = _candidates(rng)
    fit = fit_verifier(x, y, g, point_radius=6.0, contexts=_contexts())
    v = fit.verifier
    assert v is not None
    cv = v.cv
    assert cv["false_accepts"] == 0
    assert cv["positives"] == int(y.sum()) and cv["negatives"] == int((1 - y).sum())
    assert cv["threshold"] == pytest.approx(cv["highest_negative_logit"] + cv["margin"], abs=1e-3)
    assert 0.0 <= cv["recall"] <= 1.0
    assert cv["false_rejects"] == round((1 - cv["recall"]) * cv["positives"])
    # Separable classes: the rule keeps most right candidates and no wrong one.
    accepted = v.accepts(x)
    assert not accepted[y == 0].any()
    assert accepted[y == 1].mean() > 0.8
    # More NCC, closer to the network: more likely right.
    base = np.array([[0.8, 0.2, 0.3, 0.7, 0.2, 0.8, 0.1]])
    better = base.copy()
    better[0, 0] = 0.9
    farther = base.copy()
    farther[0, 2] = 1.5
    assert v.logit(better)[0] > v.logit(base)[0] > v.logit(farther)[0]
    # The held-out logits are returned in the input's order: the threshold is set from them.
    assert fit.held_out.shape == y.shape
    assert fit.held_out[y == 0].max() + cv["margin"] == pytest.approx(v.threshold)
    assert cv["false_rejects"] == int(np.sum(fit.held_out[y == 1] <= v.threshold))


def test_the_threshold_is_never_below_logit_0_however_few_the_wrong_candidates(rng):
    # Two wrong candidates, far from any right one: the rule scores them very low, and
    # a threshold a margin above them would accept candidates it finds likelier wrong.
    x, y, g = _candidates(rng, n_images=20, per_image=2)  # right candidates only
    x = np.concatenate([x, [[0.2, 0.9, 1.9, -0.2, 1.0, 0.2, 0.0]] * 2])
    y, g = np.concatenate([y, [0.0, 0.0]]), np.concatenate([g, [100, 101]])
    v = fit_verifier(x, y, g, 6.0, _contexts()).verifier
    assert v.cv["highest_negative_logit"] + v.cv["margin"] < MIN_THRESHOLD == v.threshold
    logits = v.logit(x)
    assert (logits <= 0).any() and not v.accepts(x)[logits <= 0].any()


def test_held_out_folds_cost_recall_when_one_image_holds_a_hard_negative(rng):
    x, y, g = _candidates(rng)
    hard = np.array([[0.93, 0.1, 0.1, 0.85, 0.1, 0.93, 0.0]])  # wrong, but looks right
    x2 = np.concatenate([x, hard])
    y2 = np.concatenate([y, [0.0]])
    g2 = np.concatenate([g, [999]])
    easy = fit_verifier(x, y, g, 6.0, _contexts()).verifier.cv
    harder = fit_verifier(x2, y2, g2, 6.0, _contexts()).verifier.cv
    assert harder["false_accepts"] == 0
    assert harder["recall"] < easy["recall"]


def test_weights_keep_their_signs_where_the_data_would_flip_them(rng):
    from fgam.verify import _design, _fit_logistic

    # Right candidates have a high context score; among them NCC runs *against* being
    # right (a quirk of this sample): a free fit gives NCC a negative weight.
    n = 600
    y = (rng.random(n) < 0.3).astype(float)
    context = np.where(y > 0, rng.uniform(0.6, 0.9, n), rng.uniform(0.1, 0.7, n))
    ncc = np.clip(0.5 + 0.6 * context - 0.25 * y + rng.normal(0, 0.02, n), 0, 1)
    x = np.column_stack(
        [ncc, rng.uniform(0, 1, n), rng.uniform(0, 1, n), context, rng.uniform(0, 1, n)]
        + [ncc + rng.normal(0, 0.01, n), rng.uniform(0, 0.5, n)]
    )
    design = _design(x, x.mean(axis=0), x.std(axis=0), FEATURES.index("net_dist"))
    free = _fit_logistic(design, y, 0.1)
    assert free[0] < 0  # the free fit prefers lower NCC
    held = _fit_logistic(design, y, 0.1, signs=WEIGHT_SIGNS)
    assert all(s * w >= 0 for s, w in zip(WEIGHT_SIGNS, held[:-1], strict=True))
    assert held[0] == 0.0 and held[3] > 0
    # The fitted rule never scores a candidate lower for a higher NCC or context.
    v = fit_verifier(x, y, np.arange(n) // 6, 6.0, _contexts()).verifier
    base = np.array([[0.7, 0.5, 0.3, 0.6, 0.5, 0.7, 0.2]])
    for col, step in ((0, 0.2), (3, 0.2), (1, -0.3), (2, -0.2), (4, -0.3), (5, 0.2)):
        moved = base.copy()
        moved[0, col] += step
        assert v.logit(moved)[0] >= v.logit(base)[0]


def test_sign_constraints_change_nothing_where_the_free_fit_keeps_them(rng):
    from fgam.verify import _design, _fit_logistic

    x, y, _ = _candidates(rng)
    design = _design(x, x.mean(axis=0), x.std(axis=0), FEATURES.index("net_dist"))
    free = _fit_logistic(design, y, 1.0)
    signs = np.sign(free[:-1]).astype(int)
    np.testing.assert_array_equal(_fit_logistic(design, y, 1.0, signs=signs), free)


def test_fit_without_positives_gives_no_rule():
    x = np.zeros((4, len(FEATURES)))
    fit = fit_verifier(x, np.zeros(4), np.arange(4), 6.0, _contexts())
    assert fit.verifier is None and "no candidate" in fit.reason


def test_rule_round_trips_and_rejects_malformed_fields(rng, tmp_path):
    x, y, g = _candidates(rng, n_images=10)
    v = fit_verifier(x, y, g, 6.0, _contexts()).verifier
    back = Verifier.from_dict(v.to_dict(), v.contexts)
    np.testing.assert_array_equal(back.logit(x), v.logit(x))
    bad = v.to_dict()
    bad["features"] = ["ncc"]
    with pytest.raises(InvalidModel, match="features"):
        Verifier.from_dict(bad, v.contexts)
    for field, value in (
        ("threshold", True),
        ("bias", "1"),
        ("weights", [1.0]),
        ("scale", [0] * 5),
        ("any_context", 1),
    ):
        bad = v.to_dict()
        bad[field] = value
        with pytest.raises(InvalidModel):
            Verifier.from_dict(bad, v.contexts)
    with pytest.raises(InvalidModel):
        Verifier.from_dict([1, 2], v.contexts)
    # how the context feature is computed travels with the rule; rules without it (fitted
    # before it existed) score the matched template's context alone
    fitted = fit_verifier(x, y, g, 6.0, _contexts(), any_context=True).verifier
    assert Verifier.from_dict(fitted.to_dict(), v.contexts).any_context
    old = v.to_dict()
    del old["any_context"]
    assert not Verifier.from_dict(old, v.contexts).any_context


def test_context_templates_round_trip_and_bad_files_are_invalid_models(tmp_path):
    contexts = _contexts()
    path = save_context(tmp_path / "context.npz", contexts)
    back = load_context(path, [(40, 30)])
    np.testing.assert_array_equal(back[0], contexts[0])
    with pytest.raises(InvalidModel, match="shape"):
        load_context(path, [(30, 40)])
    path.write_bytes(path.read_bytes()[:100])
    with pytest.raises(InvalidModel, match="unreadable"):
        load_context(path, [(40, 30)])


def test_features_follow_their_definitions(rng):
    gray = rng.integers(0, 256, (200, 200), dtype=np.uint8)
    point = (100.0, 90.0)
    from fgam.templates import cut_patch

    context = unit_context(cut_patch(gray, point, context_shape((40, 30))))
    f = candidate_features(gray, point, 0.8, 0.4, (103.0, 94.0), 0.7, [context], 10.0)
    assert f.shape == (len(FEATURES),)
    ncc, rival, dist, ctx, step, glare_ncc, clipped = f
    assert ncc == 0.8 and rival == pytest.approx(0.5) and dist == pytest.approx(0.5)
    assert ctx == pytest.approx(1.0, abs=1e-5) and step == 0.7
    assert np.isnan(glare_ncc) and np.isnan(clipped)  # no template given
    # No rival, no network point
    f = candidate_features(gray, point, 0.8, float("-inf"), None, 0.0, [context], 10.0)
    assert f[1] == 0.0 and f[2] == 1.0


def test_glare_features_compare_the_patch_with_the_template_clipped_alike(rng):
    from fgam.glare import flatten_brightest
    from fgam.templates import cut_patch, ncc

    template = rng.integers(40, 200, (40, 30)).astype(np.uint8)
    gray = rng.integers(0, 60, (120, 120)).astype(np.uint8)
    gray[40:80, 45:75] = template
    point = (59.5, 59.5)  # the template's centre: the patch is the template itself
    glare_ncc, clipped = glare_features(gray, point, template, 250)
    assert clipped == 0.0 and glare_ncc == pytest.approx(1.0)
    # A glare doubles the light on the tip and clips its brightest part: plain NCC drops,
    # the glare NCC, against the template with as much of it flattened, does not.
    lit = gray.copy()
    lit[40:80, 45:75] = np.minimum(2 * template.astype(int), 255)
    glare_ncc, clipped = glare_features(lit, point, template, 250)
    patch = cut_patch(lit, point, template.shape)
    assert clipped == pytest.approx(np.mean(2 * template.astype(int) >= 250))
    assert glare_ncc == pytest.approx(ncc(patch, flatten_brightest(template, clipped)))
    assert glare_ncc > 0.99 > ncc(patch, template)
    features = candidate_features(lit, point, 0.5, 0.1, point, 0.0, [], 10.0, template, 250)
    assert features[5:] == pytest.approx([glare_ncc, clipped])


def _two_tips(rng, gap=24, count=2):
    """An image with the same tip `count` times, `gap` px apart along x, and its template."""
    tip = np.zeros((40, 30), np.uint8)
    tip[5:35, 8:22] = 200
    tip[15:25, 12:18] = 90
    gray = rng.integers(20, 40, (160, 200), dtype=np.uint8)
    for x0 in (60, 60 + gap)[:count]:
        gray[50:90, x0 : x0 + 30] = tip
    return gray, tip


def test_the_context_feature_is_the_best_context_and_any_context_takes_all(rng):
    from fgam.templates import cut_patch

    gray = rng.integers(0, 256, (200, 200), dtype=np.uint8)
    point = (100.0, 90.0)
    units = [
        unit_context(rng.random(context_shape((40, 30)))),
        unit_context(cut_patch(gray, point, context_shape((30, 40)))),  # this very patch
        unit_context(rng.random(context_shape((30, 40)))),
    ]
    scores = [context_score(gray, point, u) for u in units]
    assert best_context_score(gray, point, units) == pytest.approx(max(scores))
    assert best_context_score(gray, point, units) == pytest.approx(1.0, abs=1e-5)
    assert best_context_score(gray, point, units[:1]) == scores[0]
    res = locate(gray, [gray[70:110, 85:115].copy()], [(60, 50, 140, 130)], candidates=2)
    args = (gray, res.candidate_points[0], res.candidate_scores[0], res.candidate_templates[0])
    own = describe_candidates(*args, (100.0, 90.0), None, units, 10.0)
    every = describe_candidates(*args, (100.0, 90.0), None, units, 10.0, any_context=True)
    for a, b in zip(own, every, strict=True):
        assert a.features[3] == pytest.approx(context_score(gray, a.point, units[0]))
        assert b.features[3] == pytest.approx(best_context_score(gray, b.point, units))
        assert b.features[3] >= a.features[3]


def test_describe_candidates_skips_padding_and_refers_rivals(rng):
    gray, tip = _two_tips(rng)
    res = locate(gray, [tip], [(40, 30, 140, 110)], pool=1, candidates=4, exclusion=10)
    cands = describe_candidates(
        gray,
        res.candidate_points[0],
        res.candidate_scores[0],
        res.candidate_templates[0],
        (74.5, 69.5),
        None,
        [unit_context(np.ones(context_shape(tip.shape)) + np.eye(80, 60))],
        10.0,
    )
    n_valid = int(np.isfinite(res.candidate_scores[0]).sum())
    assert len(cands) == n_valid >= 2
    top, second = cands[0], cands[1]
    assert top.score == pytest.approx(1.0, abs=1e-6) and second.score == pytest.approx(
        1.0, abs=1e-6
    )
    assert top.features[1] == pytest.approx(second.score / top.score)
    assert top.point == top.ncc_point and top.step == 0.0 and not top.refine_failed


def test_two_acceptable_candidates_that_disagree_are_an_alarm(localizer, rng):
    gray, tip = _two_tips(rng)
    loose = Verifier(
        mean=(0.0,) * 5,
        scale=(1.0,) * 5,
        weights=(10.0,) + (0.0,) * 5,
        bias=0.0,
        threshold=9.0,  # accepts every candidate with NCC above 0.9
        point_radius=20.0,
        contexts=[np.ones(context_shape(tip.shape), np.float32)],
        features=LEGACY_FEATURES,  # a rule fitted before the glare features
    )
    cfg = dataclasses.replace(localizer.config, pool=1)
    cfg.safeguards = dataclasses.replace(cfg.safeguards, saturation_level=256, ncc_floor=0.0)
    loc = dataclasses.replace(
        localizer, config=cfg, templates=[tip], refiner=None, verifier=loose, search_margin=20.0
    )
    from fgam.attention import ROI

    roi = ROI(box=(55.0, 45.0, 120.0, 95.0), confidence=0.9, point=(86.5, 69.5))
    window = roi.search_window(20, tip.shape, 20.0)
    res = locate(gray, [tip], [window], pool=1, candidates=4, exclusion=10)
    point, rej = loc._judge_candidates(gray, roi, loc._refine(gray, [roi], res)[0], window)
    assert point is None and rej.reasons == ("candidates_disagree",)
    # The same ROI with one copy of the tip gives the point.
    gray1, _ = _two_tips(rng, count=1)
    res = locate(gray1, [tip], [window], pool=1, candidates=4, exclusion=10)
    point, rej = loc._judge_candidates(gray1, roi, loc._refine(gray1, [roi], res)[0], window)
    assert point is not None and rej.reasons == ()
    assert (point.x, point.y) == pytest.approx((74.5, 69.5), abs=0.05)


def test_candidates_out_of_reach_are_not_described(rng):
    gray, tip = _two_tips(rng)
    res = locate(gray, [tip], [(40, 30, 140, 110)], pool=1, candidates=4, exclusion=10)
    args = (
        gray,
        res.candidate_points[0],
        res.candidate_scores[0],
        res.candidate_templates[0],
        (74.5, 69.5),  # the network's point on the first tip
        None,
        [unit_context(np.ones(context_shape(tip.shape)) + np.eye(80, 60))],
        10.0,
    )
    full = describe_candidates(*args)
    near = describe_candidates(*args, reach=12.0)
    assert [c.score for c in near] == [c.score for c in full]
    for a, b in zip(full, near, strict=True):
        d = np.hypot(a.ncc_point[0] - 74.5, a.ncc_point[1] - 69.5)
        if d > 12.0:
            assert b.features is None and b.point == b.ncc_point
        else:  # described as before: the rival still counts every candidate
            np.testing.assert_array_equal(a.features, b.features)
    assert any(c.features is None for c in near) and near[0].features is not None


def test_the_refiner_leaves_a_patch_with_a_clipped_pixel_alone_at_the_clip_level(localizer, scenes):
    from fgam.verify import refine_candidates

    sc = scenes[0]
    gray = sc.image.copy()
    x, y = sc.labels[0].point
    res = locate(gray, localizer.templates, [(x - 30, y - 30, x + 30, y + 30)], candidates=1)
    px, py = res.candidate_points[0, 0]
    gray[int(round(py)), int(round(px))] = 255  # one clipped pixel in the refiner's patch
    args = (
        gray,
        res.candidate_points[0, :1],
        res.candidate_scores[0, :1],
        res.candidate_templates[0, :1],
        (x, y),
        localizer.refiner,
    )
    everywhere = refine_candidates(*args, None)[0]
    unclipped = refine_candidates(*args, 250)[0]
    assert everywhere.step > 0 and everywhere.point != everywhere.ncc_point
    assert unclipped.step == 0.0 and unclipped.point == unclipped.ncc_point
    assert refine_candidates(*args, 255)[0].step == 0.0  # 255 is at the level too


def test_an_roi_without_a_passing_candidate_names_the_rules_favourite(localizer, rng):
    gray, tip = _two_tips(rng)
    near_network = Verifier(
        mean=(0.0,) * 7,
        scale=(1.0,) * 7,
        weights=(0.0, 0.0, -5.0) + (0.0,) * 5,  # the nearer the network's point, the better
        bias=0.0,
        threshold=1e9,  # accepts nothing
        point_radius=30.0,
        contexts=[np.ones(context_shape(tip.shape), np.float32)],
    )
    cfg = dataclasses.replace(localizer.config, pool=1)
    cfg.safeguards = dataclasses.replace(cfg.safeguards, saturation_level=256, ncc_floor=0.0)
    loc = dataclasses.replace(
        localizer,
        config=cfg,
        templates=[tip],
        refiner=None,
        verifier=near_network,
        search_margin=20.0,
    )
    from fgam.attention import ROI

    for net_x in (74.5, 98.5):  # the network's point on the one tip, then the other
        roi = ROI(box=(55.0, 45.0, 120.0, 95.0), confidence=0.9, point=(net_x, 69.5))
        window = roi.search_window(20, tip.shape, 30.0)
        res = locate(gray, [tip], [window], pool=1, candidates=4, exclusion=10)
        point, rej = loc._judge_candidates(gray, roi, loc._refine(gray, [roi], res)[0], window)
        assert point is None and rej.reasons == ("verifier",)
        assert (rej.x, rej.y) == pytest.approx((net_x, 69.5), abs=0.05)


def test_the_fill_margin_grows_from_nothing_at_the_confidence_to_the_whole_at_the_floor():
    from fgam.verify import FILL_MARGIN, fill_margin

    assert fill_margin(0.85, 0.85, 0.25) == fill_margin(0.99, 0.85, 0.25) == 0.0
    assert fill_margin(0.25, 0.85, 0.25) == fill_margin(0.1, 0.85, 0.25) == FILL_MARGIN
    assert fill_margin(0.55, 0.85, 0.25) == pytest.approx(FILL_MARGIN / 2)
    steps = [fill_margin(c, 0.85, 0.25) for c in np.linspace(0.2, 0.9, 36)]
    assert all(a >= b for a, b in zip(steps, steps[1:], strict=False))
    # without a floor below the confidence, any ROI under it gets the whole margin
    assert fill_margin(0.84, 0.85, None) == fill_margin(0.84, 0.85, 0.85) == FILL_MARGIN
