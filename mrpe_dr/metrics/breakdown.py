"""Where a pose is wrong: its error split into rotation, sideways offset and depth (numpy, mm).

ADD(-S) and the BOP recalls say whether a pose is right; this module says which part of a wrong
one is wrong, per target and as medians per object, for the evaluation report. For the estimate
matched to each target (:func:`mrpe_dr.metrics.scores.add_s_recall`'s ``per_target``):

- ``rot_deg``: the geodesic angle between the estimated and the ground-truth rotation, in degrees,
  **symmetry-aware**: the minimum over the object's symmetry transformations ``S = (R_s, t_s)``
  (``models[o]['syms']``, identity included) of the angle of ``R_e^T R_g R_s``. For an object
  without symmetries this is bop_toolkit's ``re``; for a continuous symmetry it is exact up to
  the discretisation step of ``syms``. A uniformly random rotation has a median angle of ~132.3
  degrees (:data:`RANDOM_ROTATION_MEDIAN_DEG`; its mean is ~126.5), the yardstick for "no
  rotation learnt".
- ``lateral_mm``: the image-plane offset of the object's origin at the true depth,
  ``|| t_e,xy / t_e,z - t_g,xy / t_g,z || * t_g,z`` (mm), against the ground-truth pose under
  the symmetry chosen for ``rot_deg`` (its origin ``R_g t_s + t_g``);
- ``depth_ratio``: ``t_e,z / t_g,z`` (1 = right depth; the median shows a bias to far or near) and
  ``depth_mm = |t_e,z - t_g,z|``, with ``t_g`` the origin under the chosen symmetry.

The estimate of a target is the one BOP's matching gave it; a target left unmatched because its
estimate is a diameter or more away (ADD(-S) is then ``inf``, which no threshold accepts) takes
the estimate of its image and object nearest to it in translation, so the worst poses are in the
medians too. Conventions: poses ``x_cam = R x_obj + t``, mm; a target of an image without any
estimate of its object has no breakdown (it counts in ``n_targets``, not in ``n``).
"""

from __future__ import annotations

from typing import Mapping, Sequence

import numpy as np

__all__ = ["RANDOM_ROTATION_MEDIAN_DEG", "rotation_angle_deg", "symmetry_aware_errors",
           "target_breakdown", "summarize_breakdown"]

RANDOM_ROTATION_MEDIAN_DEG = 132.35
"""Median geodesic angle of a uniformly random rotation: the angle's density is
``(1 - cos a) / pi`` on [0, pi], so its median solves ``a - sin a = pi / 2`` (2.3099 rad); the
mean is ``pi / 2 + 2 / pi`` (126.5 degrees)."""


def rotation_angle_deg(R_a: np.ndarray, R_b: np.ndarray) -> np.ndarray:
    """Geodesic angle between rotations, degrees: R_a, R_b (..., 3, 3) -> (...).

    ``atan2(|axis part|, cos part)`` of ``R_a^T R_b``: accurate near 0 and 180 degrees, where
    ``arccos`` of the trace loses digits."""
    D = np.swapaxes(np.asarray(R_a, np.float64), -1, -2) @ np.asarray(R_b, np.float64)
    c = (np.trace(D, axis1=-2, axis2=-1) - 1.0) / 2.0
    s = np.linalg.norm(np.stack((D[..., 2, 1] - D[..., 1, 2], D[..., 0, 2] - D[..., 2, 0],
                                 D[..., 1, 0] - D[..., 0, 1]), -1), axis=-1) / 2.0
    return np.degrees(np.arctan2(s, c))


def symmetry_aware_errors(R_e, t_e, R_g, t_g, syms: Sequence[Mapping] | None = None) -> dict:
    """The breakdown of one estimate against one ground truth (module docstring).

    R_e, R_g (3, 3); t_e, t_g (3,) mm; ``syms``: ``[{'R': (3, 3), 't': (3,) or (3, 1) mm}]``
    with the identity (None: no symmetry). Returns ``{'rot_deg', 'lateral_mm', 'depth_ratio',
    'depth_mm', 'sym_index'}`` (floats; ``sym_index``: the symmetry that gave ``rot_deg``)."""
    R_e = np.asarray(R_e, np.float64).reshape(3, 3)
    R_g = np.asarray(R_g, np.float64).reshape(3, 3)
    t_e = np.asarray(t_e, np.float64).reshape(3)
    t_g = np.asarray(t_g, np.float64).reshape(3)
    if not syms:
        syms = [{"R": np.eye(3), "t": np.zeros(3)}]
    R_s = np.stack([np.asarray(s["R"], np.float64).reshape(3, 3) for s in syms])
    t_s = np.stack([np.asarray(s["t"], np.float64).reshape(3) for s in syms])
    angles = rotation_angle_deg(R_e, R_g @ R_s)  # (S,)
    k = int(np.argmin(angles))
    t_gk = R_g @ t_s[k] + t_g  # the ground-truth origin under that symmetry
    lateral = np.linalg.norm(t_e[:2] / t_e[2] - t_gk[:2] / t_gk[2]) * t_gk[2]
    return {"rot_deg": float(angles[k]), "lateral_mm": float(lateral),
            "depth_ratio": float(t_e[2] / t_gk[2]), "depth_mm": float(abs(t_e[2] - t_gk[2])),
            "sym_index": k}


def target_breakdown(per_target: Sequence[Mapping], gts: Mapping, estimates: Sequence[Mapping],
                     models: Mapping) -> list[dict]:
    """:func:`symmetry_aware_errors` of the estimate of each target (module docstring).

    ``per_target``: :func:`~mrpe_dr.metrics.scores.add_s_recall`'s list (``est_id`` -1: not
    matched); ``gts``: ``{(scene_id, im_id): [{obj_id, R, t}]}``; ``estimates``: the list
    ``est_id`` indexes; ``models``: ``{obj_id: {'syms', 'diameter'}}``. Returns one dict per
    target with an estimate: its ``scene_id, im_id, obj_id, gt_id``, ``diameter``, ``matched``
    (False: the nearest estimate of an unmatched target) and the errors."""
    by_key: dict[tuple, list[int]] = {}
    for i, e in enumerate(estimates):
        by_key.setdefault((int(e["scene_id"]), int(e["im_id"]), int(e["obj_id"])), []).append(i)
    out = []
    for p in per_target:
        gt = gts[(p["scene_id"], p["im_id"])][p["gt_id"]]
        k = p["est_id"]
        if k < 0:
            cands = by_key.get((int(p["scene_id"]), int(p["im_id"]), int(p["obj_id"])), [])
            if not cands:
                continue
            t_g = np.asarray(gt["t"], np.float64).reshape(3)
            k = min(cands, key=lambda i: float(np.linalg.norm(
                np.asarray(estimates[i]["t"], np.float64).reshape(3) - t_g)))
        est = estimates[k]
        o = int(p["obj_id"])
        e = symmetry_aware_errors(est["R"], est["t"], gt["R"], gt["t"], models[o].get("syms"))
        out.append({"scene_id": p["scene_id"], "im_id": p["im_id"], "obj_id": o,
                    "gt_id": p["gt_id"], "diameter": float(models[o]["diameter"]),
                    "matched": p["est_id"] >= 0, **e})
    return out


def _medians(rows: Sequence[Mapping], n_targets: int) -> dict:
    if not rows:
        return {"n": 0, "n_targets": n_targets, "rot_deg": None, "rot_within_15deg": None,
                "lateral_mm": None, "lateral_rel": None, "depth_ratio": None, "depth_mm": None}
    a = {k: np.array([r[k] for r in rows]) for k in ("rot_deg", "lateral_mm", "depth_ratio",
                                                     "depth_mm", "diameter")}
    return {"n": len(rows), "n_targets": n_targets,
            "rot_deg": float(np.median(a["rot_deg"])),
            "rot_within_15deg": float(np.mean(a["rot_deg"] <= 15.0)),
            "lateral_mm": float(np.median(a["lateral_mm"])),
            "lateral_rel": float(np.median(a["lateral_mm"] / a["diameter"])),
            "depth_ratio": float(np.median(a["depth_ratio"])),
            "depth_mm": float(np.median(a["depth_mm"]))}


def summarize_breakdown(rows: Sequence[Mapping], per_target: Sequence[Mapping] | None = None) -> dict:
    """Medians of :func:`target_breakdown`'s rows: ``{'all': {...}, 'per_object': {obj_id: {...}}}``
    with ``n`` (targets with an estimate), ``n_targets`` (from ``per_target``, else ``n``),
    ``rot_deg``, ``rot_within_15deg`` (share), ``lateral_mm``, ``lateral_rel`` (of the diameter),
    ``depth_ratio``, ``depth_mm``; None where an object has no estimate."""
    targets = per_target if per_target is not None else rows
    objs = sorted({int(p["obj_id"]) for p in targets})
    per_object = {o: _medians([r for r in rows if r["obj_id"] == o],
                              sum(1 for p in targets if int(p["obj_id"]) == o)) for o in objs}
    return {"all": _medians(rows, len(targets)), "per_object": per_object}
