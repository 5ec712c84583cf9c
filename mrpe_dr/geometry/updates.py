"""Pose updates from network outputs: Algorithm 1 of MRPE (untangled) and the CosyPose/DeepIM one.

The pose head outputs ``v_rot`` (..., 6) and ``v_xyz = (v_x, v_y, v_z)`` (..., 3).

* ``v_rot`` is a **raw** 6D rotation (first two columns, see :mod:`.rotations`), turned into
  ``R_rot = rotation_6d_to_matrix(v_rot)``. ``v_rot = 0`` is *not* the identity (it is
  degenerate); a head that predicts updates should add :data:`IDENTITY_6D` ``(1, 0, 0, 0, 1, 0)``
  to its raw output so that a zero output means "no rotation".
* ``(v_x, v_y)`` is a shift of the object centre's projection **in units of the crop size**
  (``crop_size * v_x`` pixels of the crop on which the intrinsics are expressed, e.g. 64 for the
  64x64 features); ``v_z`` is a relative depth change, the new depth being ``z (v_z + 1)`` times
  the focal ratio (so ``v_z > -1`` for a pose in front of the camera; nothing is clamped here).
* All intrinsics are those of the crops (``K_crop = S T K``, :func:`.camera.crop_intrinsics`),
  expressed on the same ``crop_size x crop_size`` pixel grid; ``f`` is ``(fx + fy) / 2`` of a
  crop's K (:func:`.camera.focal_mean`).

:func:`untangled_update` (Algorithm 1), reference ``(K_r, R_r, t_r)`` -> candidate for the query
crop ``K_q``::

    t_cz  = t_rz (v_z + 1) f_q / f_r           # same apparent size change whatever the focals
    o_r   = K_r t_r / t_rz                     # reference centre in reference-crop pixels
    o_c   = o_r + crop_size (v_x, v_y, 0)      # shifted centre, read as query-crop pixels
    t_c   = t_cz K_q^-1 o_c                    # back to the query camera (o_c = (u, v, 1))
    R_c   = R_ray(t_c) R_rot R_ray(t_r)^T R_r  # allocentric refinement, back to egocentric

so ``v`` only describes what the two crops show (crop-pixel offset, apparent scale ratio,
rotation relative to the viewing ray), independently of the two intrinsics.

:func:`plain_update` (CosyPose / DeepIM, one K for the rendering and the query)::

    z' = z (v_z + 1),   x' = (crop_size v_x / fx + x / z) z',   y' = (crop_size v_y / fy + y / z) z'
    R' = R_rot R                               # egocentric, as CosyPose

With a single K and zero skew both updates move the projected centre by ``crop_size (v_x, v_y)``
pixels and scale the depth by ``v_z + 1``; they differ in the rotation (allocentric vs
egocentric).

:func:`untangled_update_target` / :func:`plain_update_target` invert them (the ``v`` that maps a
reference pose onto a given pose), for supervision, diagnostics and tests.
"""

from __future__ import annotations

import torch

from .camera import focal_mean
from .checks import check_last
from .rotations import (IDENTITY_6D, allocentric_to_egocentric,
                        egocentric_to_allocentric, matrix_to_rotation_6d, rotation_6d_to_matrix)

__all__ = ["IDENTITY_6D", "untangled_update", "untangled_update_target", "plain_update",
           "plain_update_target"]


def _check_crop_size(crop_size) -> float:
    if isinstance(crop_size, bool) or not isinstance(crop_size, (int, float)) or crop_size <= 0:
        raise ValueError(f"crop_size must be a positive number of pixels, got {crop_size!r}")
    return float(crop_size)


def _check_inputs(v_rot, v_xyz, R, t, Ks):
    check_last(v_rot, (6,), "v_rot")
    check_last(v_xyz, (3,), "v_xyz")
    check_last(R, (3, 3), "R")
    check_last(t, (3,), "t")
    for name, K in Ks.items():
        check_last(K, (3, 3), name)


def untangled_update(v_rot: torch.Tensor, v_xyz: torch.Tensor, R_r: torch.Tensor, t_r: torch.Tensor,
                     K_r: torch.Tensor, K_q: torch.Tensor, crop_size_q: int | float):
    """Algorithm 1 (untangled pose refinement): a reference pose -> a query candidate.

    Args:
        v_rot: (..., 6) raw 6D rotation update (add IDENTITY_6D in the head).
        v_xyz: (..., 3) ``(v_x, v_y, v_z)``.
        R_r: (..., 3, 3), t_r: (..., 3) reference pose (metres, ``t_rz > 0``).
        K_r: (..., 3, 3) reference crop intrinsics; K_q: (..., 3, 3) query crop intrinsics, both on
            a ``crop_size_q``-pixel crop. All broadcastable.
        crop_size_q: pixels of the crop side (scale of ``v_x, v_y``).
    Returns:
        ``(R_c (..., 3, 3), t_c (..., 3))``.
    """
    _check_inputs(v_rot, v_xyz, R_r, t_r, {"K_r": K_r, "K_q": K_q})
    cs = _check_crop_size(crop_size_q)
    t_rz = t_r[..., 2:3]
    t_cz = t_rz * (v_xyz[..., 2:3] + 1.0) * (focal_mean(K_q) / focal_mean(K_r))[..., None]
    o_r = (K_r @ (t_r / t_rz)[..., None])[..., 0]  # (..., 3), third component 1
    shift = torch.cat((v_xyz[..., :2] * cs, torch.zeros_like(v_xyz[..., :1])), dim=-1)
    o_c = o_r + shift
    n_c = torch.linalg.solve(K_q, o_c[..., None])[..., 0]  # K_q^-1 o_c, (x/z, y/z, 1)
    t_c = torch.cat((t_cz * n_c[..., :2], t_cz), dim=-1)
    R_rot = rotation_6d_to_matrix(v_rot)
    R_ca = R_rot @ egocentric_to_allocentric(R_r, t_r)
    R_c = allocentric_to_egocentric(R_ca, t_c)
    return R_c, t_c


def untangled_update_target(R_q: torch.Tensor, t_q: torch.Tensor, R_r: torch.Tensor,
                            t_r: torch.Tensor, K_r: torch.Tensor, K_q: torch.Tensor,
                            crop_size_q: int | float):
    """The ``(v_rot, v_xyz)`` for which :func:`untangled_update` returns ``(R_q, t_q)``.

    ``v_z = (t_qz / t_rz) (f_r / f_q) - 1``, ``(v_x, v_y) = (K_q t_q / t_qz - K_r t_r / t_rz)_xy
    / crop_size``, ``v_rot = 6D(R_ray(t_q)^T R_q (R_ray(t_r)^T R_r)^T)``.

    Returns:
        ``(v_rot (..., 6), v_xyz (..., 3))``.
    """
    check_last(R_q, (3, 3), "R_q")
    check_last(t_q, (3,), "t_q")
    _check_inputs(torch.zeros(6), torch.zeros(3), R_r, t_r, {"K_r": K_r, "K_q": K_q})
    cs = _check_crop_size(crop_size_q)
    v_z = (t_q[..., 2] / t_r[..., 2]) * (focal_mean(K_r) / focal_mean(K_q)) - 1.0
    o_q = (K_q @ (t_q / t_q[..., 2:3])[..., None])[..., 0]
    o_r = (K_r @ (t_r / t_r[..., 2:3])[..., None])[..., 0]
    v_xy = (o_q[..., :2] - o_r[..., :2]) / cs
    v_xyz = torch.cat((v_xy, v_z[..., None]), dim=-1)
    R_rot = egocentric_to_allocentric(R_q, t_q) @ egocentric_to_allocentric(R_r, t_r).transpose(-1, -2)
    return matrix_to_rotation_6d(R_rot), v_xyz


def plain_update(v_rot: torch.Tensor, v_xyz: torch.Tensor, R: torch.Tensor, t: torch.Tensor,
                 K: torch.Tensor, crop_size: int | float):
    """CosyPose/DeepIM update with one intrinsics ``K`` (the crop's) for rendering and query.

    Args:
        v_rot: (..., 6) raw 6D rotation update; v_xyz: (..., 3); R: (..., 3, 3); t: (..., 3);
            K: (..., 3, 3) crop intrinsics; crop_size: pixels of the crop side.
    Returns:
        ``(R_new = R_rot R, t_new)`` with ``t_new`` as in the module docstring.
    """
    _check_inputs(v_rot, v_xyz, R, t, {"K": K})
    cs = _check_crop_size(crop_size)
    z = t[..., 2:3]
    z_new = z * (v_xyz[..., 2:3] + 1.0)
    f_xy = torch.stack((K[..., 0, 0], K[..., 1, 1]), dim=-1)
    xy_new = (v_xyz[..., :2] * cs / f_xy + t[..., :2] / z) * z_new
    R_new = rotation_6d_to_matrix(v_rot) @ R
    return R_new, torch.cat((xy_new, z_new), dim=-1)


def plain_update_target(R_new: torch.Tensor, t_new: torch.Tensor, R: torch.Tensor, t: torch.Tensor,
                        K: torch.Tensor, crop_size: int | float):
    """The ``(v_rot, v_xyz)`` for which :func:`plain_update` maps ``(R, t)`` to ``(R_new, t_new)``."""
    check_last(R_new, (3, 3), "R_new")
    check_last(t_new, (3,), "t_new")
    _check_inputs(torch.zeros(6), torch.zeros(3), R, t, {"K": K})
    cs = _check_crop_size(crop_size)
    v_z = t_new[..., 2:3] / t[..., 2:3] - 1.0
    f_xy = torch.stack((K[..., 0, 0], K[..., 1, 1]), dim=-1)
    v_xy = (t_new[..., :2] / t_new[..., 2:3] - t[..., :2] / t[..., 2:3]) * f_xy / cs
    R_rot = R_new @ R.transpose(-1, -2)
    return matrix_to_rotation_6d(R_rot), torch.cat((v_xy, v_z), dim=-1)
