"""Pose-error functions with the definitions of bop_toolkit (``bop_toolkit_lib/pose_error.py``).

Units: mm everywhere (poses ``R`` (3, 3) and ``t`` (3,) / (3, 1) in mm, model points (N, 3) in mm,
depth images in mm); the caller converts from the package's metres. Pose convention
``x_cam = R x_obj + t``. ``K`` is the (3, 3) pinhole matrix of the image.

Symmetries ``syms`` are the output of bop_toolkit's ``get_symmetry_transformations`` (ours:
``mrpe_dr.data.bop.get_symmetry_transformations``): a list of ``{'R': (3, 3), 't': (3, 1) mm}``
with the identity included; an object without symmetries passes ``[identity]``.

References: Hodan, Michel et al., "BOP: Benchmark for 6D Object Pose Estimation", ECCV'18;
Hodan et al., "On Evaluation of 6D Object Pose Estimation", ECCVW'16; Hinterstoisser et al.,
ACCV'12 (ADD / ADI); BOP challenge 2019 (MSSD / MSPD).
"""

from __future__ import annotations

import math
from typing import Callable, Sequence

import numpy as np

from . import misc, visibility

__all__ = ["add", "adi", "mssd", "mspd", "re", "te", "proj", "vsd", "nn_distances"]


def _sym_gt_pose(R_g, t_g, sym):
    """GT pose composed with a symmetry: ``R_g S_R``, ``R_g S_t + t_g``."""
    R_s = misc.as_rotation(sym["R"])
    t_s = misc.as_translation(sym["t"])
    return R_g @ R_s, R_g @ t_s + t_g


def mssd(R_e, t_e, R_g, t_g, pts, syms) -> float:
    """Maximum Symmetry-Aware Surface Distance [mm].

    ``min_{S in syms} max_{x in pts} || (R_e x + t_e) - (R_g S x + t_g') ||`` where ``R_g S`` and
    ``t_g' = R_g S_t + t_g`` is the GT pose composed with the symmetry ``S``.
    """
    R_g, t_g = misc.as_rotation(R_g), misc.as_translation(t_g)
    pts_est = misc.transform_pts_Rt(pts, R_e, t_e)
    es = []
    for sym in syms:
        R_gs, t_gs = _sym_gt_pose(R_g, t_g, sym)
        pts_gt_sym = misc.transform_pts_Rt(pts, R_gs, t_gs)
        es.append(np.linalg.norm(pts_est - pts_gt_sym, axis=1).max())
    return float(min(es))


def mspd(R_e, t_e, R_g, t_g, K, pts, syms) -> float:
    """Maximum Symmetry-Aware Projection Distance [px].

    As :func:`mssd` but with the 2D distances of the projections by ``K`` (not normalized by the
    image width: BOP multiplies the error by ``640 / image_width`` before thresholding, see
    :func:`mrpe_dr.metrics.errors.normalize_errors`).
    """
    R_g, t_g = misc.as_rotation(R_g), misc.as_translation(t_g)
    proj_est = misc.project_pts(pts, K, R_e, t_e)
    es = []
    for sym in syms:
        R_gs, t_gs = _sym_gt_pose(R_g, t_g, sym)
        proj_gt_sym = misc.project_pts(pts, K, R_gs, t_gs)
        es.append(np.linalg.norm(proj_est - proj_gt_sym, axis=1).max())
    return float(min(es))


def add(R_e, t_e, R_g, t_g, pts) -> float:
    """ADD: mean distance between corresponding model points in the two poses [mm]."""
    pts_est = misc.transform_pts_Rt(pts, R_e, t_e)
    pts_gt = misc.transform_pts_Rt(pts, R_g, t_g)
    return float(np.linalg.norm(pts_est - pts_gt, axis=1).mean())


def nn_distances(query, ref) -> np.ndarray:
    """For each (N, 3) ``query`` point, the distance to its nearest (M, 3) ``ref`` point.

    ``scipy.spatial.cKDTree`` when scipy is installed (as bop_toolkit), else an exact chunked
    brute force (same result, slower).
    """
    query = np.asarray(query, dtype=np.float64)
    ref = np.asarray(ref, dtype=np.float64)
    try:
        from scipy.spatial import cKDTree
    except ImportError:  # pragma: no cover - scipy is a dev dependency of the project
        cKDTree = None
    if cKDTree is not None:
        d, _ = cKDTree(ref).query(query, k=1)
        return np.asarray(d, dtype=np.float64)
    ref_sq = (ref**2).sum(1)
    out = np.empty(len(query))
    step = max(1, int(2**22 // max(1, len(ref))))
    for i in range(0, len(query), step):
        q = query[i : i + step]
        d2 = (q**2).sum(1)[:, None] - 2.0 * q @ ref.T + ref_sq[None, :]
        out[i : i + step] = np.sqrt(np.maximum(d2.min(1), 0.0))
    return out


def adi(R_e, t_e, R_g, t_g, pts) -> float:
    """ADI (ADD-S): mean, over the model points in the GT pose, of the distance to the nearest
    model point in the estimated pose [mm]."""
    pts_est = misc.transform_pts_Rt(pts, R_e, t_e)
    pts_gt = misc.transform_pts_Rt(pts, R_g, t_g)
    return float(nn_distances(pts_gt, pts_est).mean())


def re(R_e, R_g) -> float:
    """Rotation error [deg]: ``acos((trace(R_e R_g^-1) - 1) / 2)``, the cosine clipped to [-1, 1]."""
    R_e = misc.as_rotation(R_e)
    R_g = misc.as_rotation(R_g)
    error_cos = float(0.5 * (np.trace(R_e @ np.linalg.inv(R_g)) - 1.0))
    error_cos = min(1.0, max(-1.0, error_cos))
    return 180.0 * math.acos(error_cos) / math.pi


def te(t_e, t_g) -> float:
    """Translation error: ``||t_g - t_e||`` [mm]."""
    return float(np.linalg.norm(misc.as_translation(t_g) - misc.as_translation(t_e)))


def proj(R_e, t_e, R_g, t_g, K, pts) -> float:
    """Mean 2D distance of the projected model points [px] (Brachmann et al., CVPR'16)."""
    proj_est = misc.project_pts(pts, K, R_e, t_e)
    proj_gt = misc.project_pts(pts, K, R_g, t_g)
    return float(np.linalg.norm(proj_est - proj_gt, axis=1).mean())


def vsd(
    R_e,
    t_e,
    R_g,
    t_g,
    depth_test,
    K,
    delta: float,
    taus: Sequence[float],
    normalized_by_diameter: bool,
    diameter: float,
    render_depth: Callable,
    cost_type: str = "step",
    depth_gt=None,
    depth_est=None,
) -> list[float]:
    """Visible Surface Discrepancy (Hodan, Michel et al., ECCV'18), one error per ``tau``.

    - ``depth_test`` (H, W): the test depth image in mm (camera z, 0 = no measurement).
    - ``render_depth(R, t_mm, K) -> (H, W)`` depth of the model alone (camera z in mm, 0 off the
      object), e.g. our Mitsuba renderer. ``depth_gt`` / ``depth_est`` may be passed instead of
      rendering (the scorer caches the GT renderings).
    - ``delta`` [mm]: tolerance of the visibility test (BOP: 15, ITODD 5); visibility mode
      ``'bop19'`` (missing test depth counts as visible).
    - ``taus``: misalignment tolerances, fractions of ``diameter`` when ``normalized_by_diameter``
      (BOP19: 0.05, 0.10, ..., 0.50), else mm.
    - ``cost_type``: ``'step'`` (BOP: cost 1 where ``|dist_gt - dist_est| >= tau``) or
      ``'tlinear'`` (``min(1, dist / tau)``, ECCVW'16).

    All three depth images go to distance images (:func:`misc.depth_im_to_dist_im_fast`);
    ``e = (sum of pixel costs on the intersection of the visibility masks + |union \\ inter|) /
    |union|``, and 1 for every tau when the union is empty.
    """
    R_e, R_g = misc.as_rotation(R_e), misc.as_rotation(R_g)
    t_e, t_g = misc.as_translation(t_e), misc.as_translation(t_g)
    K = np.asarray(K, dtype=np.float64)
    depth_test = np.asarray(depth_test)
    if depth_est is None:
        depth_est = render_depth(R_e, t_e, K)
    if depth_gt is None:
        depth_gt = render_depth(R_g, t_g, K)
    depth_est = np.asarray(depth_est)
    depth_gt = np.asarray(depth_gt)
    if depth_est.shape != depth_test.shape or depth_gt.shape != depth_test.shape:
        raise ValueError(
            f"rendered depth {depth_est.shape}/{depth_gt.shape} != test depth {depth_test.shape}"
        )

    dist_test = misc.depth_im_to_dist_im_fast(depth_test, K)
    dist_gt = misc.depth_im_to_dist_im_fast(depth_gt, K)
    dist_est = misc.depth_im_to_dist_im_fast(depth_est, K)

    visib_gt = visibility.estimate_visib_mask_gt(dist_test, dist_gt, delta, visib_mode="bop19")
    visib_est = visibility.estimate_visib_mask_est(
        dist_test, dist_est, visib_gt, delta, visib_mode="bop19"
    )

    visib_inter = np.logical_and(visib_gt, visib_est)
    visib_union = np.logical_or(visib_gt, visib_est)
    visib_union_count = int(visib_union.sum())
    visib_comp_count = visib_union_count - int(visib_inter.sum())

    dists = np.abs(dist_gt[visib_inter] - dist_est[visib_inter])
    if normalized_by_diameter:
        dists /= diameter

    if visib_union_count == 0:
        return [1.0] * len(taus)
    errors = []
    for tau in taus:
        if cost_type == "step":
            costs = dists >= tau
        elif cost_type == "tlinear":
            costs = np.minimum(dists / tau, 1.0)
        else:
            raise ValueError(f"unknown pixel matching cost {cost_type!r} ('step' or 'tlinear')")
        errors.append(float((np.sum(costs) + visib_comp_count) / float(visib_union_count)))
    return errors
