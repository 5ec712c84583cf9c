"""Pose errors (bop_toolkit definitions), checked against closed-form values."""

from __future__ import annotations

import math

import numpy as np
import pytest

from mrpe_dr.metrics import misc, pose_error, visibility
from mrpe_dr.metrics.errors import BOP19_VSD_TAUS

from metrics_testlib import (
    H_DEFAULT,
    K_DEFAULT,
    W_DEFAULT,
    box_points,
    composite,
    cylinder_points,
    identity_syms,
    plate_points,
    render_plate_depth,
    rot,
    symmetry_transformations,
)

RNG = np.random.default_rng(0)
K = K_DEFAULT
H, W = H_DEFAULT, W_DEFAULT
SIDE = 60.0
DIAM = SIDE * math.sqrt(2.0)


def random_pose(z=600.0):
    R = rot(RNG.normal(size=3), RNG.uniform(0.2, 3.0))
    t = np.array([RNG.uniform(-20, 20), RNG.uniform(-20, 20), z])
    return R, t


def plate_render(R, t, K_):
    return render_plate_depth(R, t, K_, H, W, SIDE)


# ---------------------------------------------------------------------------------------------
# Exact pose.
# ---------------------------------------------------------------------------------------------
def test_exact_pose_all_errors_zero():
    pts = box_points()
    R, t = random_pose()
    syms = symmetry_transformations({"symmetries_discrete": [np.diag([-1, -1, 1, 1]).ravel()]})
    assert pose_error.add(R, t, R, t, pts) == pytest.approx(0.0, abs=1e-9)
    assert pose_error.adi(R, t, R, t, pts) == pytest.approx(0.0, abs=1e-9)
    assert pose_error.mssd(R, t, R, t, pts, syms) == pytest.approx(0.0, abs=1e-9)
    assert pose_error.mspd(R, t, R, t, K, pts, syms) == pytest.approx(0.0, abs=1e-9)
    assert pose_error.re(R, R) == pytest.approx(0.0, abs=1e-5)
    assert pose_error.te(t, t) == 0.0
    assert pose_error.proj(R, t, R, t, K, pts) == pytest.approx(0.0, abs=1e-9)
    # VSD with the plate, fronto-parallel-ish (tilted a little) in front of a wall.
    Rp = rot([1, 0.3, 0], 0.4)
    tp = np.array([5.0, -3.0, 600.0])
    depth_test = composite([plate_render(Rp, tp, K)], background=2000.0)
    e = pose_error.vsd(Rp, tp, Rp, tp, depth_test, K, 15, BOP19_VSD_TAUS, True, DIAM, plate_render)
    assert e == [0.0] * len(BOP19_VSD_TAUS)


# ---------------------------------------------------------------------------------------------
# Translation, rotation, symmetries.
# ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("k", [0.5, 7.0, 42.0])
def test_pure_translation(k):
    pts = box_points()
    R, t = random_pose()
    d = RNG.normal(size=3)
    d /= np.linalg.norm(d)
    t_e = t + k * d
    assert pose_error.add(R, t_e, R, t, pts) == pytest.approx(k, rel=1e-12)
    adi = pose_error.adi(R, t_e, R, t, pts)
    assert adi <= k + 1e-9
    assert adi > 0.0
    assert pose_error.mssd(R, t_e, R, t, pts, identity_syms()) == pytest.approx(k, rel=1e-12)
    assert pose_error.te(t_e, t) == pytest.approx(k, rel=1e-12)
    assert pose_error.re(R, R) == pytest.approx(0.0, abs=1e-5)


def test_adi_is_nearest_neighbour_mean():
    # Two points; the estimate swaps them: ADD = distance, ADI = 0.
    pts = np.array([[-10.0, 0, 0], [10.0, 0, 0]])
    Rz = rot([0, 0, 1], np.pi)
    t = np.array([0, 0, 500.0])
    assert pose_error.add(Rz, t, np.eye(3), t, pts) == pytest.approx(20.0)
    assert pose_error.adi(Rz, t, np.eye(3), t, pts) == pytest.approx(0.0, abs=1e-9)
    # ADI goes from GT points to the nearest estimated point: one est point far away, the other
    # close to both GT points -> mean of the two GT-to-nearest distances.
    pts3 = np.array([[0.0, 0, 0], [1.0, 0, 0], [100.0, 0, 0]])
    e = pose_error.adi(np.eye(3), np.array([0, 0, 0.0]), np.eye(3), np.array([0.5, 0, 0]), pts3)
    # GT: 0.5, 1.5, 100.5 ; est: 0, 1, 100 -> nearest: 0.5, 0.5, 0.5
    assert e == pytest.approx(0.5)
    # The direction matters: from each GT point to the nearest estimated point. A 90 deg turn of
    # {(0,0), (10,0), (0,1)}: GT->est 0 + 10 + 1 = 11 / 3 (est->GT would be 0 + 9 + 1 = 10 / 3).
    tri = np.array([[0.0, 0, 0], [10.0, 0, 0], [0.0, 1, 0]])
    e = pose_error.adi(rot([0, 0, 1], np.pi / 2), np.zeros(3), np.eye(3), np.zeros(3), tri)
    assert e == pytest.approx(11.0 / 3.0)


@pytest.mark.parametrize("deg", [30.0, 90.0, 170.0])
def test_rotation_error_degrees(deg):
    R_g, _ = random_pose()
    R_e = rot(RNG.normal(size=3), np.radians(deg)) @ R_g
    assert pose_error.re(R_e, R_g) == pytest.approx(deg, abs=1e-6)


def test_cylinder_rotation_about_axis():
    r = 30.0
    pts = cylinder_points(radius=r, n_ang=360)
    syms = symmetry_transformations({"symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 0]}]})
    assert len(syms) == int(np.ceil(np.pi / 0.01))
    R_g, t_g = random_pose()
    theta = np.radians(37.0)  # a multiple of the 1-degree vertex spacing, not of the sym. step
    R_e = R_g @ rot([0, 0, 1], theta)
    # ADD: every point moves on its circle: chord 2 rho sin(theta / 2).
    rho = np.linalg.norm(pts[:, :2], axis=1)
    add = pose_error.add(R_e, t_g, R_g, t_g, pts)
    assert add == pytest.approx(np.mean(2 * rho * np.sin(theta / 2)), rel=1e-9)
    assert add > 15.0
    # ADI: the rotated points fall onto other vertices.
    assert pose_error.adi(R_e, t_g, R_g, t_g, pts) == pytest.approx(0.0, abs=1e-6)
    # MSSD: residual angle to the nearest discretised symmetry, on the outer radius.
    step = 2 * np.pi / len(syms)
    resid = min(abs(theta - k * step) for k in range(len(syms) + 1))
    mssd = pose_error.mssd(R_e, t_g, R_g, t_g, pts, syms)
    assert mssd == pytest.approx(2 * r * np.sin(resid / 2), rel=1e-6)
    assert mssd < 0.3
    # Without the symmetries MSSD is the largest chord.
    assert pose_error.mssd(R_e, t_g, R_g, t_g, pts, identity_syms()) == pytest.approx(
        2 * r * np.sin(theta / 2), rel=1e-9
    )
    # MSPD is small too (< 1 px here), and large without symmetries.
    assert pose_error.mspd(R_e, t_g, R_g, t_g, K, pts, syms) < 0.5
    assert pose_error.mspd(R_e, t_g, R_g, t_g, K, pts, identity_syms()) > 10.0


def test_symmetry_with_offset_axis():
    # A cylinder whose axis passes through (10, 5, 0): the symmetry's t must be used.
    off = np.array([10.0, 5.0, 0.0])
    pts = cylinder_points(radius=20.0, n_ang=360) + off
    syms = symmetry_transformations(
        {"symmetries_continuous": [{"axis": [0, 0, 1], "offset": off.tolist()}]}, 0.01
    )
    R_g, t_g = random_pose()
    n = len(syms)
    step = 2 * np.pi / n
    theta = 5 * step
    R_sym = rot([0, 0, 1], theta)
    R_e = R_g @ R_sym
    t_e = R_g @ (off - R_sym @ off) + t_g  # rotation about the offset axis, in camera frame
    assert pose_error.add(R_e, t_e, R_g, t_g, pts) > 1.0
    assert pose_error.mssd(R_e, t_e, R_g, t_g, pts, syms) == pytest.approx(0.0, abs=1e-9)
    assert pose_error.mspd(R_e, t_e, R_g, t_g, K, pts, syms) == pytest.approx(0.0, abs=1e-7)
    # Ignoring the symmetry's translation (the offset) breaks it.
    syms_no_t = [{"R": s["R"], "t": np.zeros((3, 1))} for s in syms]
    assert pose_error.mssd(R_e, t_e, R_g, t_g, pts, syms_no_t) > 1.0


def test_discrete_symmetry_box():
    pts = box_points(40, 60, 20)
    Rz180 = np.eye(4)
    Rz180[:3, :3] = rot([0, 0, 1], np.pi)
    syms = symmetry_transformations({"symmetries_discrete": [Rz180.ravel().tolist()]})
    assert len(syms) == 2
    R_g, t_g = random_pose()
    R_e = R_g @ rot([0, 0, 1], np.pi)
    assert pose_error.add(R_e, t_g, R_g, t_g, pts) > 20.0
    assert pose_error.mssd(R_e, t_g, R_g, t_g, pts, syms) == pytest.approx(0.0, abs=1e-9)
    assert pose_error.mspd(R_e, t_g, R_g, t_g, K, pts, syms) == pytest.approx(0.0, abs=1e-7)
    # A 90 deg rotation is not a symmetry: MSSD is the max displacement of the best of the two.
    R_e90 = R_g @ rot([0, 0, 1], np.pi / 2)
    e90 = pose_error.mssd(R_e90, t_g, R_g, t_g, pts, syms)
    ref = min(
        np.linalg.norm(pts @ rot([0, 0, 1], np.pi / 2).T - pts @ s["R"].T, axis=1).max() for s in syms
    )
    assert e90 == pytest.approx(ref, rel=1e-9)


def test_mspd_image_plane_shift():
    z = 600.0
    dx, dy = 12.0, -7.5
    # Planar point set parallel to the image plane: every point shifts by f * d / z.
    pts = plate_points(SIDE)
    t_g = np.array([3.0, -4.0, z])
    t_e = t_g + np.array([dx, dy, 0.0])
    expect = math.hypot(K[0, 0] * dx / z, K[1, 1] * dy / z)
    assert pose_error.mspd(np.eye(3), t_e, np.eye(3), t_g, K, pts, identity_syms()) == pytest.approx(
        expect, rel=1e-9
    )
    assert pose_error.proj(np.eye(3), t_e, np.eye(3), t_g, K, pts) == pytest.approx(expect, rel=1e-9)
    # A box with depth: the largest shift is at the nearest face (z - sz / 2).
    box = box_points(40, 60, 20)
    expect_box = math.hypot(K[0, 0] * dx / (z - 10.0), K[1, 1] * dy / (z - 10.0))
    assert pose_error.mspd(np.eye(3), t_e, np.eye(3), t_g, K, box, identity_syms()) == pytest.approx(
        expect_box, rel=1e-9
    )


def test_project_pts_matches_pinhole():
    pts = box_points()
    R, t = random_pose()
    uv = misc.project_pts(pts, K, R, t)
    pc = pts @ R.T + t
    assert np.allclose(uv[:, 0], K[0, 0] * pc[:, 0] / pc[:, 2] + K[0, 2])
    assert np.allclose(uv[:, 1], K[1, 1] * pc[:, 1] / pc[:, 2] + K[1, 2])


# ---------------------------------------------------------------------------------------------
# Distance images, visibility, sphere projections.
# ---------------------------------------------------------------------------------------------
def test_depth_to_dist_image():
    depth = RNG.uniform(300, 900, size=(H, W))
    depth[5, 7] = 0
    dist = misc.depth_im_to_dist_im_fast(depth, K)
    v, u = 17, 101
    x = (u - K[0, 2]) / K[0, 0]
    y = (v - K[1, 2]) / K[1, 1]
    assert dist[v, u] == pytest.approx(depth[v, u] * math.sqrt(1 + x * x + y * y), rel=1e-12)
    assert dist[5, 7] == 0.0
    assert np.all(dist >= depth)


def test_visibility_masks_bop19_and_bop18():
    d_test = np.array([[100.0, 100.0, 0.0, 100.0, 50.0]])
    d_model = np.array([[100.0, 114.0, 120.0, 0.0, 120.0]])
    # px0 equal -> visible; px1 14 mm behind (<= 15) -> visible; px2 test missing -> visible in
    # bop19, not in bop18; px3 no model -> never; px4 70 mm behind -> occluded.
    assert visibility.estimate_visib_mask_gt(d_test, d_model, 15).tolist() == [
        [True, True, True, False, False]
    ]
    assert visibility.estimate_visib_mask_gt(d_test, d_model, 15, "bop18").tolist() == [
        [True, True, False, False, False]
    ]
    # Estimated pose: also visible where the GT is visible and the estimate covers the pixel.
    visib_gt = np.array([[False, False, False, False, True]])
    assert visibility.estimate_visib_mask_est(d_test, d_model, visib_gt, 15).tolist() == [
        [True, True, True, False, True]
    ]
    with pytest.raises(ValueError):
        visibility.estimate_visib_mask(d_test, d_model, 15, "bop17")


def test_overlapping_sphere_projections():
    r = 50.0
    assert misc.overlapping_sphere_projections(r, [0, 0, 500], [0, 0, 900])
    # centres at z = 500: threshold r * (2 / 500) = 0.2 on the normalized plane = 100 mm apart.
    assert misc.overlapping_sphere_projections(r, [0, 0, 500], [99.0, 0, 500])
    assert not misc.overlapping_sphere_projections(r, [0, 0, 500], [100.0, 0, 500])
    assert not misc.overlapping_sphere_projections(r, [0, 0, 0], [0, 0, 500])


# ---------------------------------------------------------------------------------------------
# VSD with an analytic renderer (square plate of side 60 mm, pixel-centre rays).
# ---------------------------------------------------------------------------------------------
T_G = np.array([0.0, 0.0, 600.0])  # plate spans pixels u, v in [55, 105) x [35, 85)


def _vsd(t_e, depth_test, R_e=np.eye(3), taus=BOP19_VSD_TAUS, cost="step", R_g=np.eye(3), t_g=T_G):
    return pose_error.vsd(R_e, t_e, R_g, t_g, depth_test, K, 15.0, taus, True, DIAM, plate_render, cost)


@pytest.mark.parametrize("background", [2000.0, 0.0])
def test_vsd_pushed_one_diameter_is_one(background):
    depth_test = composite([plate_render(np.eye(3), T_G, K)], background)
    for d in ([0, 0, DIAM], [DIAM, 0, 0], [0, -DIAM, 0]):
        e = _vsd(T_G + np.array(d), depth_test)
        assert e == [1.0] * len(BOP19_VSD_TAUS), d


def test_vsd_half_overlap_in_image_plane():
    depth_test = composite([plate_render(np.eye(3), T_G, K)], 2000.0)
    # 30 mm at 600 mm = 25 px: the masks share half of their 50 x 50 pixels.
    e = _vsd(T_G + np.array([30.0, 0, 0]), depth_test)
    assert e == pytest.approx([2.0 / 3.0] * len(BOP19_VSD_TAUS), abs=1e-12)
    # Without any depth measurement (bop19: missing depth counts as visible): same.
    e0 = _vsd(T_G + np.array([30.0, 0, 0]), np.zeros((H, W)))
    assert e0 == pytest.approx([2.0 / 3.0] * len(BOP19_VSD_TAUS), abs=1e-12)


def test_vsd_depth_offset_step_cost():
    t_g = np.array([0.0, 0.0, 300.0])  # 100 x 100 px, so the 10 mm farther plate is visibly smaller
    depth_test = composite([plate_render(np.eye(3), t_g, K)], 2000.0)
    dz = 0.12 * DIAM  # 10.2 mm < delta: the estimate stays visible
    t_e = t_g + np.array([0, 0, dz])
    e = _vsd(t_e, depth_test, t_g=t_g)
    A = plate_render(np.eye(3), t_g, K) > 0
    B = plate_render(np.eye(3), t_e, K) > 0
    assert np.all(A[B])  # the farther plate projects inside the nearer one
    comp = (A.sum() - B.sum()) / A.sum()
    assert comp > 0.01
    for tau, ei in zip(BOP19_VSD_TAUS, e):
        if tau < 0.12:
            assert ei == 1.0, tau  # every pixel misaligned by ~0.12 d >= tau
        else:
            assert ei == pytest.approx(comp, abs=1e-12), tau
    # Beyond delta (0.3 d = 25 mm behind the GT surface): the plain visibility test hides the
    # estimate, but it stays visible where the GT is visible (eq. 14), so the pixel distances
    # (~0.3 d) still count: taus > 0.31 see only the complement.
    t_e = t_g + np.array([0, 0, 0.3 * DIAM])
    e = _vsd(t_e, depth_test, t_g=t_g)
    B = plate_render(np.eye(3), t_e, K) > 0
    comp = (A.sum() - B.sum()) / A.sum()
    assert comp > 0.1
    for tau, ei in zip(BOP19_VSD_TAUS, e):
        if tau < 0.29:
            assert ei == 1.0, tau
        elif tau > 0.31:  # (tau = 0.3 sits on the distances themselves)
            assert ei == pytest.approx(comp, abs=1e-12), tau


def test_vsd_tlinear_cost_matches_hand_formula():
    depth_test = composite([plate_render(np.eye(3), T_G, K)], 2000.0)
    dz = 0.12 * DIAM
    t_e = T_G + np.array([0, 0, dz])
    taus = [0.05, 0.3, 0.5]
    e = _vsd(t_e, depth_test, taus=taus, cost="tlinear")
    dg = plate_render(np.eye(3), T_G, K)
    de = plate_render(np.eye(3), t_e, K)
    vs, us = np.mgrid[0:H, 0:W]
    f = np.sqrt(1 + ((us - K[0, 2]) / K[0, 0]) ** 2 + ((vs - K[1, 2]) / K[1, 1]) ** 2)
    A, B = dg > 0, de > 0
    dist = np.abs(dg - de)[B] * f[B] / DIAM
    for tau, ei in zip(taus, e):
        expect = (np.minimum(dist / tau, 1).sum() + A.sum() - B.sum()) / A.sum()
        assert ei == pytest.approx(expect, rel=1e-9)
    with pytest.raises(ValueError):
        _vsd(t_e, depth_test, cost="quadratic")


def test_vsd_occlusion():
    # An occluder plate at z = 400 hides the left half (u < 80) of the GT plate.
    occ = plate_render(np.eye(3), [-30.0, 0.0, 400.0], K)
    gt = plate_render(np.eye(3), T_G, K)
    depth_test = composite([gt, occ], 2000.0)
    assert ((gt > 0) & (depth_test < 500)).sum() == 25 * 50
    # The exact pose: the hidden half belongs to neither mask -> 0.
    assert _vsd(T_G, depth_test) == [0.0] * len(BOP19_VSD_TAUS)
    # Shift right by 25 px: GT-visible = 1250 px, estimate-visible = its 2500 px (none hidden).
    e = _vsd(T_G + np.array([30.0, 0, 0]), depth_test)
    assert e == pytest.approx([0.5] * len(BOP19_VSD_TAUS), abs=1e-12)
    # Shift left by 25 px: the estimate lies wholly behind the occluder and outside the visible
    # GT half, so nothing of it is visible: union = visib_gt (1250 px), intersection empty -> 1.
    e_left = _vsd(T_G + np.array([-30.0, 0, 0]), depth_test)
    de = plate_render(np.eye(3), T_G + np.array([-30.0, 0, 0]), K)
    visib_gt = (gt > 0) & (depth_test >= 599)
    visib_est = ((de > 0) & (de - depth_test <= 15)) | (visib_gt & (de > 0))
    expect = 1 - (visib_gt & visib_est).sum() / (visib_gt | visib_est).sum()
    assert e_left == pytest.approx([expect] * len(BOP19_VSD_TAUS), abs=1e-12)
    assert expect == 1.0


def test_vsd_empty_union_is_one():
    depth_test = np.full((H, W), 2000.0)
    far = np.array([5000.0, 0, 600.0])  # both out of the image
    e = pose_error.vsd(np.eye(3), far, np.eye(3), far, depth_test, K, 15, [0.1, 0.2], True, DIAM, plate_render)
    assert e == [1.0, 1.0]


def test_vsd_uses_distance_not_depth():
    # A tilted plate: the same pose gives 0, and the per-pixel distances are along the rays.
    R = rot([0, 1, 0], 0.6)
    depth_test = composite([plate_render(R, T_G, K)], 2000.0)
    assert _vsd(T_G, depth_test, R_e=R, R_g=R) == [0.0] * len(BOP19_VSD_TAUS)
    # Not normalized by the diameter: taus in mm. A 10 mm z-offset of a fronto-parallel plate gives
    # per-pixel distances in [10, 10 * 1.0026]; tau = 10.5 mm -> only the comp. pixels count.
    depth_test = composite([plate_render(np.eye(3), T_G, K)], 2000.0)
    t_e = T_G + np.array([0, 0, 10.0])
    e = pose_error.vsd(
        np.eye(3), t_e, np.eye(3), T_G, depth_test, K, 15, [9.99, 10.5], False, DIAM, plate_render
    )
    A = plate_render(np.eye(3), T_G, K) > 0
    B = plate_render(np.eye(3), t_e, K) > 0
    assert e[0] == 1.0
    assert e[1] == pytest.approx((A.sum() - B.sum()) / A.sum(), abs=1e-12)


def test_nn_distances_without_scipy_matches_kdtree(monkeypatch):
    import sys

    q = RNG.normal(size=(500, 3)) * 30
    r = RNG.normal(size=(700, 3)) * 30
    with_kd = pose_error.nn_distances(q, r)
    monkeypatch.setitem(sys.modules, "scipy.spatial", None)  # import fails -> brute force
    brute = pose_error.nn_distances(q, r)
    ref = np.sqrt(((q[:, None, :] - r[None, :, :]) ** 2).sum(-1)).min(1)
    assert np.allclose(brute, ref, atol=1e-9)
    assert np.allclose(with_kd, ref, atol=1e-9)
