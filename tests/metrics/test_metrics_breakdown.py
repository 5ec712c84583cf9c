"""The pose errors' breakdown (rotation / lateral / depth), checked against hand-worked poses."""

from __future__ import annotations

import math

import numpy as np
import pytest

from mrpe_dr.metrics import pose_error
from mrpe_dr.metrics.breakdown import (RANDOM_ROTATION_MEDIAN_DEG, rotation_angle_deg,
                                       summarize_breakdown, symmetry_aware_errors,
                                       target_breakdown)
from mrpe_dr.metrics.scores import add_s_recall

from metrics_testlib import box_points, rot, symmetry_transformations

RNG = np.random.default_rng(3)


@pytest.mark.parametrize("deg", [0.0, 1e-4, 5.0, 90.0, 179.0, 180.0])
def test_rotation_angle_of_a_known_turn(deg):
    R = rot(RNG.normal(size=3), RNG.uniform(0.1, 3.0))
    R2 = rot(RNG.normal(size=3), math.radians(deg)) @ R
    assert rotation_angle_deg(R, R2) == pytest.approx(deg, abs=1e-6)


def test_rotation_angle_batched_and_equal_to_bop_re():
    Ra = np.stack([rot(RNG.normal(size=3), RNG.uniform(0, math.pi)) for _ in range(20)])
    Rb = np.stack([rot(RNG.normal(size=3), RNG.uniform(0, math.pi)) for _ in range(20)])
    got = rotation_angle_deg(Ra, Rb)
    assert got.shape == (20,)
    want = [pose_error.re(a, b) for a, b in zip(Ra, Rb)]
    np.testing.assert_allclose(got, want, atol=1e-5)


def test_random_rotation_median():
    # uniform rotations from uniform unit quaternions
    q = RNG.normal(size=(200000, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    ang = np.degrees(2 * np.arccos(np.clip(np.abs(q[:, 0]), 0, 1)))
    assert np.median(ang) == pytest.approx(RANDOM_ROTATION_MEDIAN_DEG, abs=0.3)
    assert np.mean(ang) == pytest.approx(math.degrees(math.pi / 2 + 2 / math.pi), abs=0.3)


def test_lateral_and_depth_hand_worked():
    R = np.eye(3)
    t_g = np.array([0.0, 0.0, 500.0])
    # 10 mm sideways, 50 mm too far: the image-plane offset at the true depth is
    # |(10/550, 0) - 0| * 500 = 9.0909 mm; depth ratio 1.1
    e = symmetry_aware_errors(R, np.array([10.0, 0.0, 550.0]), R, t_g)
    assert e["rot_deg"] == pytest.approx(0.0, abs=1e-9)
    assert e["lateral_mm"] == pytest.approx(10.0 * 500.0 / 550.0)
    assert e["depth_ratio"] == pytest.approx(1.1)
    assert e["depth_mm"] == pytest.approx(50.0)
    # a pose along the same line of sight at another depth has no lateral error
    e = symmetry_aware_errors(R, t_g * 0.8 + np.array([20.0, -8.0, 0.0]) * 0.8, R,
                              t_g + np.array([20.0, -8.0, 0.0]))
    assert e["lateral_mm"] == pytest.approx(0.0, abs=1e-9)
    assert e["depth_ratio"] == pytest.approx(0.8)


def test_symmetric_flip_is_no_rotation_error_and_offset_symmetry_moves_the_origin():
    # a box symmetric under a 180-degree turn about the z axis through the model point
    # p = (10, 0, 0): x -> R_s x + t_s with R_s = Rz(180), t_s = p - R_s p = (20, 0, 0)
    info = {"symmetries_discrete": [[-1, 0, 0, 20, 0, -1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1]]}
    syms = symmetry_transformations(info)
    R_g = rot([0.3, -0.2, 1.0], 0.7)
    t_g = np.array([5.0, -3.0, 600.0])
    flip = syms[1]
    R_e = R_g @ flip["R"]
    t_e = R_g @ flip["t"].ravel() + t_g
    without = symmetry_aware_errors(R_e, t_e, R_g, t_g)
    assert without["rot_deg"] == pytest.approx(180.0, abs=1e-6)
    # the flipped pose's origin is 20 mm (rotated by R_g) away from the GT's: without the
    # symmetry's translation that would read as an offset
    assert np.linalg.norm(t_e - t_g) == pytest.approx(20.0)
    e = symmetry_aware_errors(R_e, t_e, R_g, t_g, syms)
    assert e["sym_index"] == 1
    assert e["rot_deg"] == pytest.approx(0.0, abs=1e-6)
    assert e["lateral_mm"] == pytest.approx(0.0, abs=1e-9)
    assert e["depth_ratio"] == pytest.approx(1.0)
    # a 30-degree turn on top of the flip is 30 degrees of error, not 150
    R_e2 = rot(RNG.normal(size=3), math.radians(30.0)) @ R_e
    assert symmetry_aware_errors(R_e2, t_e, R_g, t_g, syms)["rot_deg"] == pytest.approx(30.0)


def test_target_breakdown_follows_the_matching_and_summary_medians():
    pts = box_points()
    models = {1: {"pts": pts, "diameter": 100.0, "syms": [{"R": np.eye(3), "t": np.zeros(3)}],
                  "symmetric": False},
              2: {"pts": pts, "diameter": 100.0, "syms": [{"R": np.eye(3), "t": np.zeros(3)}],
                  "symmetric": False}}
    R = np.eye(3)
    t = np.array([0.0, 0.0, 500.0])
    gts = {(1, 0): [{"obj_id": 1, "R": R, "t": t}, {"obj_id": 2, "R": R, "t": t}],
           (1, 1): [{"obj_id": 1, "R": R, "t": t}, {"obj_id": 2, "R": R, "t": t}]}
    targets = [{"scene_id": 1, "im_id": i, "obj_id": o, "inst_count": 1}
               for i in (0, 1) for o in (1, 2)]
    turns = {(0, 1): 10.0, (1, 1): 30.0, (0, 2): 90.0}  # (im, obj) -> deg; obj 2 of im 1: none
    ests = [{"scene_id": 1, "im_id": i, "obj_id": o, "score": 1.0,
             "R": rot([0, 1, 0], math.radians(d)) @ R, "t": t * (1.0 + 0.01 * d / 10)}
            for (i, o), d in turns.items()]
    r = add_s_recall(targets, gts, ests, models)
    rows = target_breakdown(r["per_target"], gts, ests, models)
    assert len(rows) == 3
    got = {(x["im_id"], x["obj_id"]): x["rot_deg"] for x in rows}
    assert got == pytest.approx(turns)
    s = summarize_breakdown(rows, r["per_target"])
    assert s["all"]["n"] == 3 and s["all"]["n_targets"] == 4
    assert s["all"]["rot_deg"] == pytest.approx(30.0)
    assert s["per_object"][1]["rot_deg"] == pytest.approx(20.0)
    assert s["per_object"][1]["rot_within_15deg"] == pytest.approx(0.5)
    assert s["per_object"][1]["depth_ratio"] == pytest.approx(1.02)
    assert s["per_object"][2]["n"] == 1 and s["per_object"][2]["n_targets"] == 2
    assert s["per_object"][2]["lateral_rel"] == pytest.approx(0.0, abs=1e-12)


def test_an_estimate_a_diameter_away_is_in_the_breakdown():
    """ADD is inf beyond a diameter and no threshold matches it; the breakdown keeps it."""
    pts = box_points()
    models = {1: {"pts": pts, "diameter": 100.0, "syms": [{"R": np.eye(3), "t": np.zeros(3)}],
                  "symmetric": False}}
    R, t = np.eye(3), np.array([0.0, 0.0, 500.0])
    gts = {(1, 0): [{"obj_id": 1, "R": R, "t": t}]}
    targets = [{"scene_id": 1, "im_id": 0, "obj_id": 1, "inst_count": 1}]
    far = [{"scene_id": 1, "im_id": 0, "obj_id": 1, "score": 1.0, "R": R, "t": t * 1.5}]
    r = add_s_recall(targets, gts, far, models)
    assert r["per_target"][0]["est_id"] == -1  # BOP's matching leaves it out
    rows = target_breakdown(r["per_target"], gts, far, models)
    assert len(rows) == 1 and not rows[0]["matched"]
    assert rows[0]["depth_ratio"] == pytest.approx(1.5) and rows[0]["depth_mm"] == pytest.approx(250.0)
    # no estimate of the object in the image at all: no row
    assert target_breakdown(r["per_target"], gts, [], models) == []


def test_summary_of_an_object_without_estimates():
    s = summarize_breakdown([], [{"obj_id": 4}])
    assert s["per_object"][4]["n"] == 0 and s["per_object"][4]["rot_deg"] is None
