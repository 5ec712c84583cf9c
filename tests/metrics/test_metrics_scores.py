"""End-to-end scoring of a small synthetic split (analytic plate renderer for VSD)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from mrpe_dr.metrics import pose_error
from mrpe_dr.metrics.scores import (
    BOP19_MSPD_THS,
    BOP19_MSSD_THS,
    BOP19_VSD_CORRECT_THS,
    add_s_recall,
    auc_posecnn,
    evaluate_split,
    gt_valid_mask,
    localization_recall,
)
from mrpe_dr.metrics.errors import BOP19_VSD_TAUS, calc_errors

from metrics_testlib import (
    H_DEFAULT,
    K_DEFAULT,
    W_DEFAULT,
    composite,
    identity_syms,
    plate_points,
    render_plate_depth,
    rot,
)

K = K_DEFAULT
H, W = H_DEFAULT, W_DEFAULT
SIDES = {1: 60.0, 2: 40.0}


def z_syms(n):
    out = []
    for k in range(n):
        out.append({"R": rot([0, 0, 1], 2 * np.pi * k / n), "t": np.zeros((3, 1))})
    return out


MODELS = {
    1: {"pts": plate_points(60.0, 31), "diameter": 60.0 * math.sqrt(2), "syms": identity_syms(),
        "symmetric": False},
    2: {"pts": plate_points(40.0, 21), "diameter": 40.0 * math.sqrt(2), "syms": z_syms(4),
        "symmetric": True},
}  # fmt: skip


def render_depth(obj_id, R, t, K_, H_, W_):
    return render_plate_depth(R, t, K_, H_, W_, SIDES[obj_id])


I3 = np.eye(3)
GTS = {
    (1, 0): [
        {"obj_id": 1, "R": I3, "t": np.array([-40.0, 0.0, 600.0]), "visib_fract": 1.0},
        {"obj_id": 2, "R": I3, "t": np.array([40.0, 0.0, 500.0]), "visib_fract": 1.0},
    ],
    (1, 1): [
        {"obj_id": 1, "R": I3, "t": np.array([-35.0, -10.0, 600.0]), "visib_fract": 0.9},
        {"obj_id": 1, "R": I3, "t": np.array([35.0, 10.0, 650.0]), "visib_fract": 0.8},
    ],
}
TARGETS = [
    {"scene_id": 1, "im_id": 0, "obj_id": 1, "inst_count": 1},
    {"scene_id": 1, "im_id": 0, "obj_id": 2, "inst_count": 1},
    {"scene_id": 1, "im_id": 1, "obj_id": 1, "inst_count": 2},
]


def scene_depth(im_key):
    return composite(
        [render_depth(g["obj_id"], g["R"], g["t"], K, H, W) for g in GTS[im_key]], background=2000.0
    )


CAMERAS = {k: {"K": K, "depth": (lambda k=k: scene_depth(k))} for k in GTS}


def est(scene_id, im_id, obj_id, score, R, t):
    return {"scene_id": scene_id, "im_id": im_id, "obj_id": obj_id, "score": score, "R": R, "t": t}


def gt_estimates():
    return [
        est(s, i, g["obj_id"], 1.0, g["R"], g["t"]) for (s, i), lst in GTS.items() for g in lst
    ]


# ---------------------------------------------------------------------------------------------
def test_auc_posecnn_hand_computed():
    # 4 targets, errors 10 and 20 mm, one unmatched (inf), one beyond 10 cm.
    # x = [0, 10, 20, 100], y = [0, .25, .5, .5] -> 10*.25 + 10*.5 + 80*.5 = 47.5 -> 0.475
    assert auc_posecnn([20.0, np.inf, 10.0, 150.0]) == pytest.approx(0.475, abs=1e-12)
    # Ties: [10, 10, 30] -> 10*(1/3) + 20*1 + 70*1 = 93.33.. -> 0.9333..
    assert auc_posecnn([10.0, 30.0, 10.0]) == pytest.approx((10 / 3 + 20 + 70) / 100, abs=1e-12)
    assert auc_posecnn([0.0, 0.0, 0.0]) == pytest.approx(1.0)
    assert auc_posecnn([100.0]) == pytest.approx(1.0)  # <= max counts
    assert auc_posecnn([100.0001, np.inf]) == 0.0
    assert auc_posecnn([]) == 0.0
    # Units: metres with max 0.1 m give the same value as mm with max 100 mm.
    errs = np.array([3.0, 17.0, 55.0, 99.0, 120.0])
    assert auc_posecnn(errs * 1e-3, 0.1) == pytest.approx(auc_posecnn(errs, 100.0), abs=1e-12)
    # The toolbox's right-endpoint rule: [50] -> 50*1 + 50*1 = 1.0 (the exact area would be 0.5).
    assert auc_posecnn([50.0]) == pytest.approx(1.0)
    assert auc_posecnn([50.0, np.inf]) == pytest.approx(0.5)


def test_gt_as_estimates_scores_one():
    res = evaluate_split(TARGETS, GTS, gt_estimates(), MODELS, CAMERAS, 640, render_depth)
    for k in ("add_s_0.02d", "add_s_0.05d", "add_s_0.1d", "add_s_auc", "ar_vsd", "ar_mssd",
              "ar_mspd", "ar"):  # fmt: skip
        assert res[k] == pytest.approx(1.0), k
    assert res["num_targets"] == 4
    assert res["num_estimates"] == 4
    assert res["notes"] == []
    assert np.allclose(res["recalls"]["vsd"], 1.0)
    assert np.asarray(res["recalls"]["vsd"]).shape == (10, 10)
    for o in (1, 2):
        assert res["per_object"][o]["ar"] == pytest.approx(1.0)
        assert res["per_object"][o]["add_s_0.1d"] == pytest.approx(1.0)
    assert res["per_object"][1]["num_targets"] == 3
    assert all(p["error"] == pytest.approx(0.0, abs=1e-9) for p in res["per_target"])


def test_without_depth_vsd_is_none_and_ar_is_mean_of_two():
    ests = gt_estimates()
    # Make MSPD imperfect so that the mean of two differs from a mean of three.
    ests[1] = est(1, 0, 2, 1.0, I3, np.array([40.0, 0.0, 500.0]) + np.array([20.0, 0, 0]))
    res = evaluate_split(TARGETS, GTS, ests, MODELS, {k: K for k in GTS}, 640)
    assert res["ar_vsd"] is None
    assert res["recalls"]["vsd"] is None
    assert res["notes"] and "VSD" in res["notes"][0]
    assert res["ar"] == pytest.approx((res["ar_mssd"] + res["ar_mspd"]) / 2)
    assert res["per_object"][2]["ar_vsd"] is None
    # With a renderer but no depth images: the same, with the reason.
    res2 = evaluate_split(TARGETS, GTS, ests, MODELS, {k: K for k in GTS}, 640, render_depth)
    assert res2["ar_vsd"] is None and "depth" in res2["notes"][0]


def test_mixed_estimates_hand_checked():
    t_obj1 = GTS[(1, 0)][0]["t"]
    t_obj2 = GTS[(1, 0)][1]["t"]
    t_a = GTS[(1, 1)][0]["t"]
    d1 = MODELS[1]["diameter"]
    ests = [
        # (1,0,1): a wrong estimate (1.5 d away) scored above the exact one: only it is kept.
        est(1, 0, 1, 0.9, I3, t_obj1 + np.array([1.5 * d1, 0, 0])),
        est(1, 0, 1, 0.5, I3, t_obj1),
        # (1,0,2): 3 mm along the plate normal: ADI = MSSD = 3 mm (0.053 d).
        est(1, 0, 2, 0.7, I3, t_obj2 + np.array([0, 0, 3.0])),
        # (1,1,1): two estimates on instance a, none on b: one of the two instances found.
        est(1, 1, 1, 0.8, I3, t_a),
        est(1, 1, 1, 0.6, I3, t_a + np.array([2.0, 0, 0])),
        # Not a target: ignored.
        est(1, 1, 2, 0.9, I3, t_a),
    ]
    image_width = 160  # MSPD errors x 4
    res = evaluate_split(TARGETS, GTS, ests, MODELS, CAMERAS, image_width, render_depth)
    assert res["num_targets"] == 4
    assert res["num_estimates"] == 4  # 1 + 1 + 2 pre-selected
    assert res["num_estimates_input"] == 6

    # ADD(-S): obj 2 passes only 0.1 d (3 mm vs 1.13 / 2.83 / 5.66 mm).
    assert res["add_s_0.02d"] == pytest.approx(0.25)
    assert res["add_s_0.05d"] == pytest.approx(0.25)
    assert res["add_s_0.1d"] == pytest.approx(0.5)
    errs = sorted(p["error"] for p in res["per_target"])
    assert errs[0] == pytest.approx(0.0, abs=1e-9)
    assert errs[1] == pytest.approx(3.0, abs=1e-9)
    assert errs[2:] == [np.inf, np.inf]
    assert res["add_s_auc"] == pytest.approx(auc_posecnn([0.0, 3.0, np.inf, np.inf]))
    assert res["add_s_auc"] == pytest.approx(0.5)  # (3 * .5 + 97 * .5) / 100
    po1, po2 = res["per_object"][1], res["per_object"][2]
    assert po1["add_s_0.1d"] == pytest.approx(1 / 3) and po2["add_s_0.1d"] == pytest.approx(1.0)
    assert po2["add_s_0.05d"] == 0.0
    assert po1["num_estimates"] == 3 and po2["num_estimates"] == 1

    # MSSD: obj 2 error 3 / 56.57 = 0.053: fails only theta = 0.05.
    d2 = MODELS[2]["diameter"]
    mssd2 = 3.0 / d2
    exp_mssd = np.mean([(1 + (mssd2 < th)) / 4 for th in BOP19_MSSD_THS])
    assert res["ar_mssd"] == pytest.approx(exp_mssd)
    assert res["ar_mssd"] == pytest.approx(0.475)
    # MSPD: computed directly, times 640 / 160.
    e_mspd2 = 4.0 * pose_error.mspd(I3, ests[2]["t"], I3, t_obj2, K, MODELS[2]["pts"], MODELS[2]["syms"])
    exp_mspd = np.mean([(1 + (e_mspd2 < th)) / 4 for th in BOP19_MSPD_THS])
    assert res["ar_mspd"] == pytest.approx(exp_mspd)
    # VSD: the obj 2 error per tau, computed directly on the scene depth.
    e_vsd2 = pose_error.vsd(I3, ests[2]["t"], I3, t_obj2, scene_depth((1, 0)), K, 15, BOP19_VSD_TAUS,
                            True, d2, lambda R, t, K_: render_depth(2, R, t, K_, H, W))  # fmt: skip
    assert e_vsd2[0] == 1.0 and max(e_vsd2[1:]) < 0.05  # tau 0.05 d = 2.8 mm < 3 mm: fails
    exp_vsd = np.mean([(1 + (e < th)) / 4 for e in e_vsd2 for th in BOP19_VSD_CORRECT_THS])
    assert res["ar_vsd"] == pytest.approx(exp_vsd)
    assert res["ar"] == pytest.approx((exp_vsd + exp_mssd + exp_mspd) / 3)
    assert res["per_object"][1]["ar_mssd"] == pytest.approx(1 / 3)


def test_mspd_scaled_by_image_width():
    t = GTS[(1, 0)][0]["t"]
    targets = [TARGETS[0]]
    ests = [est(1, 0, 1, 1.0, I3, t + np.array([9.6, 0, 0]))]  # 500 * 9.6 / 600 = 8 px
    cams = {k: K for k in GTS}
    e = calc_errors("mspd", targets, GTS, ests, MODELS, cams)[(1, 0, 1)][0]["errors"][0][0]
    assert e == pytest.approx(8.0, rel=1e-9)
    ar = {w: evaluate_split(targets, GTS, ests, MODELS, cams, w)["ar_mspd"] for w in (1280, 640, 160)}
    assert ar[1280] == pytest.approx(1.0)  # 4 px < 5 px
    assert ar[640] == pytest.approx(0.9)  # 8 px fails only 5 px
    assert ar[160] == pytest.approx(0.4)  # 32 px passes 35..50


def test_prefilters():
    t = GTS[(1, 0)][0]["t"]
    d1 = MODELS[1]["diameter"]
    cams = {k: {"K": K, "depth": scene_depth(k)} for k in GTS}
    calls = []

    def counting_render(obj_id, R, t_, K_, H_, W_):
        calls.append(obj_id)
        return render_depth(obj_id, R, t_, K_, H_, W_)

    # 1.2 d away along the optical axis: spheres do not overlap (MSSD / ADD inf) but their
    # projections do (VSD computed).
    far_z = [est(1, 0, 1, 1.0, I3, t + np.array([0, 0, 1.2 * d1]))]
    e_mssd = calc_errors("mssd", [TARGETS[0]], GTS, far_z, MODELS)[(1, 0, 1)][0]["errors"][0]
    assert e_mssd == [np.inf]
    assert np.isfinite(pose_error.mssd(I3, far_z[0]["t"], I3, t, MODELS[1]["pts"], identity_syms()))
    e_ad = calc_errors("ad", [TARGETS[0]], GTS, far_z, MODELS)[(1, 0, 1)][0]["errors"][0]
    assert e_ad == [np.inf]
    e_mspd = calc_errors("mspd", [TARGETS[0]], GTS, far_z, MODELS, cams)[(1, 0, 1)][0]["errors"][0]
    assert np.isfinite(e_mspd[0])  # no shortcut for MSPD
    calc_errors("vsd", [TARGETS[0]], GTS, far_z, MODELS, cams, render_depth=counting_render)
    assert len(calls) == 2  # est + gt rendered
    # Just inside one diameter: finite.
    near = [est(1, 0, 1, 1.0, I3, t + np.array([0, 0, 0.99 * d1]))]
    assert np.isfinite(calc_errors("mssd", [TARGETS[0]], GTS, near, MODELS)[(1, 0, 1)][0]["errors"][0][0])
    # Far aside in the image: the sphere projections do not overlap -> VSD 1, nothing rendered.
    calls.clear()
    aside = [est(1, 0, 1, 1.0, I3, t + np.array([2.0 * d1, 0, 0]))]
    e = calc_errors("vsd", [TARGETS[0]], GTS, aside, MODELS, cams, render_depth=counting_render)
    assert e[(1, 0, 1)][0]["errors"][0] == [1.0] * len(BOP19_VSD_TAUS)
    assert calls == []


def test_visib_fract_selects_the_valid_instances():
    gts = {
        (1, 0): [
            {"obj_id": 1, "R": I3, "t": np.array([-35.0, 0, 600.0]), "visib_fract": 0.2},
            {"obj_id": 1, "R": I3, "t": np.array([35.0, 0, 600.0]), "visib_fract": 0.9},
        ]
    }
    targets = [{"scene_id": 1, "im_id": 0, "obj_id": 1, "inst_count": 1}]
    assert gt_valid_mask(gts[(1, 0)], {1: targets[0]}) == [False, True]
    assert gt_valid_mask(gts[(1, 0)], {1: targets[0]}, visib_gt_min=0.1) == [True, True]
    cams = {(1, 0): K}
    on_hidden = [est(1, 0, 1, 1.0, I3, gts[(1, 0)][0]["t"])]
    on_visible = [est(1, 0, 1, 1.0, I3, gts[(1, 0)][1]["t"])]
    r0 = evaluate_split(targets, gts, on_hidden, MODELS, cams, 640)
    r1 = evaluate_split(targets, gts, on_visible, MODELS, cams, 640)
    assert r0["num_targets"] == r1["num_targets"] == 1
    assert r0["ar"] == 0.0 and r0["add_s_0.1d"] == 0.0
    assert r1["ar"] == pytest.approx(1.0) and r1["add_s_0.1d"] == pytest.approx(1.0)


def test_targets_without_estimates_fail_and_add_s_recall_alone():
    ests = gt_estimates()[:1]  # only (1,0,1)
    r = add_s_recall(TARGETS, GTS, ests, MODELS)
    assert r["num_targets"] == 4
    assert r["num_estimates"] == 1
    assert r["add_s_0.1d"] == pytest.approx(0.25)
    assert r["per_object"][2]["add_s_0.1d"] == 0.0
    assert sum(p["est_id"] >= 0 for p in r["per_target"]) == 1
    # A symmetric object: ADI. A 90 deg turn about the plate normal is invisible for ADI, and
    # obj 2 is declared symmetric; obj 1 (not symmetric) gets ADD, which is large.
    t2 = GTS[(1, 0)][1]["t"]
    t1 = GTS[(1, 0)][0]["t"]
    Rz = rot([0, 0, 1], np.pi / 2)
    ests = [est(1, 0, 2, 1.0, Rz, t2), est(1, 0, 1, 1.0, Rz, t1)]
    r = add_s_recall(TARGETS[:2], GTS, ests, MODELS)
    assert r["per_object"][2]["add_s_0.02d"] == pytest.approx(1.0)
    assert r["per_object"][1]["add_s_0.1d"] == 0.0


def test_error_functions_alone():
    from mrpe_dr.metrics.errors import ERROR_TYPES, _ERROR_FNS, _Image, _Pair, _Target

    assert ERROR_TYPES == ("vsd", "mssd", "mspd", "ad", "add", "adi", "re", "te")
    m = MODELS[2]
    d = m["diameter"]
    t_g = GTS[(1, 0)][1]["t"].reshape(3, 1)
    image = _Image((1, 0), depth=scene_depth((1, 0)))
    target = _Target(2, d, m["pts"], m["syms"], True, K, image, render_depth, 15.0, BOP19_VSD_TAUS, True)
    near = _Pair(I3, t_g + np.array([[0.0], [0.0], [3.0]]), I3, t_g, 1)
    far = _Pair(I3, t_g + np.array([[2.0 * d], [0.0], [0.0]]), I3, t_g, 1)
    turned = _Pair(rot([0, 0, 1], np.pi / 2), t_g, I3, t_g, 1)
    # The shortcuts: inf beyond one diameter, VSD 1 without rendering when the projections part.
    for et in ("mssd", "ad", "add", "adi"):
        assert _ERROR_FNS[et](far, target) == [np.inf], et
    assert _ERROR_FNS["vsd"](far, target) == [1.0] * len(BOP19_VSD_TAUS)
    assert image.gt_depths == {}
    assert np.isfinite(_ERROR_FNS["mspd"](far, target)[0])
    # Near: 3 mm along the plate normal.
    for et in ("mssd", "ad", "add", "adi", "te"):
        assert _ERROR_FNS[et](near, target) == [pytest.approx(3.0)], et
    assert _ERROR_FNS["re"](near, target) == [pytest.approx(0.0, abs=1e-6)]
    e_vsd = _ERROR_FNS["vsd"](near, target)
    assert len(e_vsd) == len(BOP19_VSD_TAUS) and list(image.gt_depths) == [1]  # GT cached
    # 'ad' follows `symmetric`: a 90 deg turn is invisible for ADI, not for ADD.
    assert _ERROR_FNS["ad"](turned, target) == [pytest.approx(0.0, abs=1e-9)]
    assert _ERROR_FNS["add"](turned, target)[0] > 10.0
    assert _ERROR_FNS["re"](turned, target) == [pytest.approx(90.0)]


def _loc_case():
    """Two images, hand-worked. Image (1, 1): obj 1 twice, obj 2 once; image (1, 2): obj 1 once
    (visib 0.1) and obj 3, which is not a target. Errors are already normalized."""
    gts = {
        (1, 1): [
            {"obj_id": 1, "visib_fract": 0.9},
            {"obj_id": 1, "visib_fract": 0.5},
            {"obj_id": 2, "visib_fract": 0.8},
        ],
        (1, 2): [{"obj_id": 1, "visib_fract": 0.1}, {"obj_id": 3, "visib_fract": 1.0}],
    }
    targets = [
        {"scene_id": 1, "im_id": 1, "obj_id": 1, "inst_count": 2},
        {"scene_id": 1, "im_id": 1, "obj_id": 2, "inst_count": 1},
        {"scene_id": 1, "im_id": 2, "obj_id": 1, "inst_count": 1},
    ]
    errs = {
        # est 0 (score 0.9) takes GT 0; est 1 can only take GT 1, at 0.15.
        (1, 1, 1): [
            {"est_id": 0, "score": 0.9, "errors": {0: [0.05], 1: [0.30]}},
            {"est_id": 1, "score": 0.8, "errors": {0: [0.02], 1: [0.15]}},
        ],
        (1, 1, 2): [{"est_id": 2, "score": 0.5, "errors": {2: [0.50]}}],
        (1, 2, 1): [{"est_id": 3, "score": 0.7, "errors": {0: [0.01]}}],
    }
    return errs, targets, gts


@pytest.mark.parametrize(
    "th, kwargs, recall, obj_recalls, n_targets",
    [
        # BOP19 targets: 3 of obj 1, 1 of obj 2; at 0.2 every obj-1 GT is matched.
        (0.2, {}, 3 / 4, {1: 1.0, 2: 0.0}, 4),
        # At 0.1 est 1's 0.15 fails and GT 0 is taken: 2 of obj 1.
        (0.1, {}, 2 / 4, {1: 2 / 3, 2: 0.0}, 4),
        # visib_gt_min 0.2: image 2's obj 1 (visib 0.1) is no target, and its estimate no hit.
        (0.2, {"visib_gt_min": 0.2}, 2 / 3, {1: 1.0, 2: 0.0}, 3),
        # n_top 1: one target per image and object, and only the best-scored estimate counts.
        (0.2, {"n_top": 1}, 2 / 3, {1: 1.0, 2: 0.0}, 3),
    ],
)
def test_localization_recall_hand_worked(th, kwargs, recall, obj_recalls, n_targets):
    errs, targets, gts = _loc_case()
    r = localization_recall(errs, targets, gts, th, **kwargs)
    assert r["targets_count"] == n_targets
    assert r["recall"] == pytest.approx(recall)
    assert r["obj_recalls"] == pytest.approx(obj_recalls)
    assert r["tp_count"] == round(recall * n_targets)


def test_localization_recall_needs_every_element_below_its_threshold():
    errs, targets, gts = _loc_case()
    two = {k: [{**e, "errors": {g: v + [0.3] for g, v in e["errors"].items()}} for e in lst]
           for k, lst in errs.items()}
    assert localization_recall(two, targets, gts, [0.2, 0.2])["tp_count"] == 0
    assert localization_recall(two, targets, gts, [0.2, 0.4])["tp_count"] == 3
