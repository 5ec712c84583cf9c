"""Rotation representations and distances (pure torch, batched, differentiable).

Conventions (fixed for the whole package):

* A rotation matrix ``R`` of shape ``(..., 3, 3)`` acts on column vectors: ``x' = R @ x``. An
  object pose is ``x_cam = R @ x_obj + t`` in the OpenCV camera (x right, y down, z forward).
* **6D representation** (Zhou et al., "On the Continuity of Rotation Representations in Neural
  Networks", CVPR 2019): the 6D vector holds the first two **columns** of ``R``,
  ``d6 = (a1, a2) = (R[:, 0], R[:, 1]) = (R00, R10, R20, R01, R11, R21)``.
  :func:`rotation_6d_to_matrix` orthonormalises ``(a1, a2)`` by Gram-Schmidt
  (``b1 = a1/|a1|``, ``b2 = normalise(a2 - (b1.a2) b1)``, ``b3 = b1 x b2``) and stacks ``b1, b2,
  b3`` as the columns; :func:`matrix_to_rotation_6d` is its exact inverse on SO(3). (pytorch3d uses
  the first two *rows* instead; the two are not interchangeable.) :data:`IDENTITY_6D` is the 6D
  vector of the identity, ``(1, 0, 0, 0, 1, 0)``: a network predicting a rotation *update* should
  add it to its raw output so that a zero output means "no rotation".
* **Axis-angle** ``aa = theta * axis`` (radians, right-handed), converted by Rodrigues' formula.
* **Geodesic distance** ``d(R1, R2) = arccos((tr(R1^T R2) - 1) / 2)`` in radians, in ``[0, pi]``.
* **Egocentric / allocentric** (Kundu et al. 2018, as in CosyPose / GDR-Net): the egocentric
  rotation is the ``R`` of the pose. ``R_ray(t)`` is the *minimal* rotation (about the axis
  ``z x t``) that takes the optical axis ``z = (0, 0, 1)`` onto the ray ``t / |t|`` through the
  object centre; the allocentric rotation is ``R_allo = R_ray(t)^T R_ego`` and conversely
  ``R_ego = R_ray(t) R_allo``. An object keeps its appearance in a crop centred on it (up to the
  in-plane perspective distortion) when its allocentric rotation is kept while ``t`` changes.
  ``t`` on the optical axis gives ``R_ray = I``. ``t`` pointing exactly backwards (``t / |t| = -z``,
  object behind the camera, never valid for a visible object) has no unique minimal rotation; the
  rotation by ``pi`` about the camera x axis is used there.
"""

from __future__ import annotations

import torch

from .checks import check_last

__all__ = [
    "IDENTITY_6D",
    "rotation_6d_to_matrix",
    "matrix_to_rotation_6d",
    "geodesic_distance",
    "geodesic_distance_safe",
    "axis_angle_to_matrix",
    "matrix_to_axis_angle",
    "random_rotations",
    "ray_rotation",
    "egocentric_to_allocentric",
    "allocentric_to_egocentric",
]

#: 6D vector (first two columns) of the identity rotation.
IDENTITY_6D: tuple[float, ...] = (1.0, 0.0, 0.0, 0.0, 1.0, 0.0)


def _normalize(v: torch.Tensor, eps: float) -> torch.Tensor:
    """``v / max(|v|, eps)`` along the last dim, gradient-safe at 0. (..., n) -> (..., n)."""
    n = torch.sqrt((v * v).sum(-1, keepdim=True).clamp_min(eps * eps))
    return v / n


def rotation_6d_to_matrix(d6: torch.Tensor, eps: float = 1e-8) -> torch.Tensor:
    """6D (first two columns, see module docstring) -> rotation matrix by Gram-Schmidt.

    Args:
        d6: (..., 6) ``(a1, a2)``, ``a1 = d6[..., :3]`` becomes the first column direction.
        eps: floor on the norms (a degenerate input gives a finite but meaningless result).
    Returns:
        (..., 3, 3) rotation matrices with columns ``b1, b2, b3``.

    Example:
        >>> import torch
        >>> rotation_6d_to_matrix(torch.tensor(IDENTITY_6D))
        tensor([[1., 0., 0.],
                [0., 1., 0.],
                [0., 0., 1.]])
        >>> R = rotation_6d_to_matrix(torch.tensor([2.0, 0, 0, 1, 1, 0]))  # Gram-Schmidt
        >>> R[:, 1]
        tensor([0., 1., 0.])
    """
    check_last(d6, (6,), "d6")
    a1, a2 = d6[..., :3], d6[..., 3:]
    b1 = _normalize(a1, eps)
    b2 = _normalize(a2 - (b1 * a2).sum(-1, keepdim=True) * b1, eps)
    b3 = torch.cross(b1, b2, dim=-1)
    return torch.stack((b1, b2, b3), dim=-1)


def matrix_to_rotation_6d(R: torch.Tensor) -> torch.Tensor:
    """Rotation matrix -> 6D (first two columns). (..., 3, 3) -> (..., 6).

    Exact inverse of :func:`rotation_6d_to_matrix` on SO(3).

    Example:
        >>> import torch
        >>> matrix_to_rotation_6d(torch.eye(3))
        tensor([1., 0., 0., 0., 1., 0.])
    """
    check_last(R, (3, 3), "R")
    return torch.cat((R[..., :, 0], R[..., :, 1]), dim=-1)


def _cos_angle(R1: torch.Tensor, R2: torch.Tensor) -> torch.Tensor:
    # tr(R1^T R2) = sum_ij R1_ij R2_ij
    return ((R1 * R2).sum((-1, -2)) - 1.0) * 0.5


def geodesic_distance(R1: torch.Tensor, R2: torch.Tensor, eps: float = 1e-7) -> torch.Tensor:
    """Angle of ``R1^T R2``: ``arccos(clamp((tr(R1^T R2) - 1) / 2, -1 + eps, 1 - eps))``.

    The formula of the paper (medoid voting). The clamp keeps it finite for slightly
    non-orthonormal float32 inputs and keeps the gradient finite, at the price of a floor of
    ``~sqrt(2 eps)`` radians for identical rotations (2e-4 rad / 0.03 deg for ``eps=1e-7``) and a
    zero gradient there. Use :func:`geodesic_distance_safe` for accurate small angles or as a loss.

    Args:
        R1, R2: (..., 3, 3), broadcastable.
    Returns:
        (...) radians in ``[0, pi]``.

    Example:
        >>> import math, torch
        >>> Rz = axis_angle_to_matrix(torch.tensor([0.0, 0.0, math.pi / 2]))
        >>> round(math.degrees(float(geodesic_distance(torch.eye(3), Rz))), 3)
        90.0
    """
    check_last(R1, (3, 3), "R1")
    check_last(R2, (3, 3), "R2")
    return torch.acos(_cos_angle(R1, R2).clamp(-1.0 + eps, 1.0 - eps))


def geodesic_distance_safe(R1: torch.Tensor, R2: torch.Tensor, eps: float = 1e-20) -> torch.Tensor:
    """Angle of ``R1^T R2`` as ``atan2(|w| / 2, (tr - 1) / 2)``, accurate at 0 and pi.

    ``w = (R_21 - R_12, R_02 - R_20, R_10 - R_01)`` of ``R = R1^T R2`` has norm ``2 sin(theta)``.
    ``|w|`` is computed as ``sqrt(|w|^2 + eps)`` so that the gradient stays finite (zero) at
    ``theta = 0`` (where the angle itself is not differentiable, it is a cone); this adds at most
    ``sqrt(eps) / 2`` (5e-11 rad for the default) to the angle.

    Args:
        R1, R2: (..., 3, 3), broadcastable.
    Returns:
        (...) radians in ``[0, pi]``.
    """
    check_last(R1, (3, 3), "R1")
    check_last(R2, (3, 3), "R2")
    R = R1.transpose(-1, -2) @ R2
    w = torch.stack((R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0],
                     R[..., 1, 0] - R[..., 0, 1]), dim=-1)
    sin2 = torch.sqrt((w * w).sum(-1) + eps)  # 2 sin(theta)
    cos2 = R[..., 0, 0] + R[..., 1, 1] + R[..., 2, 2] - 1.0  # 2 cos(theta)
    return torch.atan2(sin2, cos2)


def _skew(v: torch.Tensor) -> torch.Tensor:
    """(..., 3) -> (..., 3, 3) with ``skew(v) @ x = v x x``."""
    x, y, z = v.unbind(-1)
    o = torch.zeros_like(x)
    return torch.stack((o, -z, y, z, o, -x, -y, x, o), dim=-1).reshape(v.shape[:-1] + (3, 3))


def axis_angle_to_matrix(aa: torch.Tensor) -> torch.Tensor:
    """Axis-angle ``theta * axis`` -> rotation matrix (Rodrigues), smooth at ``theta = 0``.

    ``R = I + sinc(theta) K + 1/2 sinc(theta/2)^2 K^2`` with ``K = skew(aa)``, where
    ``sinc(x) = sin(x)/x`` is replaced by its Taylor series near 0 (no cancellation in float32).

    Args:
        aa: (..., 3) radians.
    Returns:
        (..., 3, 3).
    """
    check_last(aa, (3,), "aa")
    th2 = (aa * aa).sum(-1)
    small = th2 < 1e-6
    th = torch.sqrt(torch.where(small, torch.ones_like(th2), th2))
    half = 0.5 * th
    a = torch.where(small, 1.0 - th2 / 6.0 + th2 * th2 / 120.0, torch.sin(th) / th)
    sh = torch.sin(half) / half
    b = torch.where(small, 0.5 - th2 / 24.0 + th2 * th2 / 720.0, 0.5 * sh * sh)
    K = _skew(aa)
    eye = torch.eye(3, dtype=aa.dtype, device=aa.device).expand(K.shape)
    return eye + a[..., None, None] * K + b[..., None, None] * (K @ K)


def matrix_to_axis_angle(R: torch.Tensor) -> torch.Tensor:
    """Rotation matrix -> axis-angle ``theta * axis`` with ``theta`` in ``[0, pi]``. (..., 3, 3) -> (..., 3).

    Goes through the unit quaternion (Shepperd's method: the largest of the four candidate
    components is used, so it is stable everywhere, ``theta = pi`` included).
    """
    check_last(R, (3, 3), "R")
    m00, m11, m22 = R[..., 0, 0], R[..., 1, 1], R[..., 2, 2]
    # four times the squares of (w, x, y, z)
    q_abs4 = torch.stack((1 + m00 + m11 + m22, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22,
                          1 - m00 - m11 + m22), dim=-1)
    q_abs = torch.sqrt(q_abs4.clamp_min(1e-12))  # 2|q_i|
    r21, r12 = R[..., 2, 1], R[..., 1, 2]
    r02, r20 = R[..., 0, 2], R[..., 2, 0]
    r10, r01 = R[..., 1, 0], R[..., 0, 1]
    # each row is 4 q_i * q (a candidate quaternion scaled by 4 q_i)
    cands = torch.stack((
        torch.stack((q_abs4[..., 0], r21 - r12, r02 - r20, r10 - r01), -1),
        torch.stack((r21 - r12, q_abs4[..., 1], r10 + r01, r02 + r20), -1),
        torch.stack((r02 - r20, r10 + r01, q_abs4[..., 2], r21 + r12), -1),
        torch.stack((r10 - r01, r20 + r02, r21 + r12, q_abs4[..., 3]), -1),
    ), dim=-2) / (2.0 * q_abs[..., None])
    best = q_abs.argmax(-1)
    q = torch.gather(cands, -2, best[..., None, None].expand(best.shape + (1, 4))).squeeze(-2)
    q = q * torch.where(q[..., :1] < 0, -1.0, 1.0).to(q.dtype)  # w >= 0 -> theta in [0, pi]
    w, xyz = q[..., 0], q[..., 1:]
    s = torch.sqrt((xyz * xyz).sum(-1).clamp_min(1e-24))
    theta = 2.0 * torch.atan2(s, w)
    small = s < 1e-6
    # theta / sin(theta/2) with sin(theta/2) = s (|q| = 1); ~2 / w near 0
    scale = torch.where(small, 2.0 / w.clamp_min(1e-12), theta / torch.where(small, 1.0, s))
    return xyz * scale[..., None]


def random_rotations(shape: int | tuple[int, ...], dtype: torch.dtype = torch.float32,
                     generator: torch.Generator | None = None,
                     device: torch.device | str | None = None) -> torch.Tensor:
    """Uniform (Haar) random rotations from normalised Gaussian quaternions. -> (*shape, 3, 3)."""
    shape = (shape,) if isinstance(shape, int) else tuple(shape)
    q = torch.randn(shape + (4,), generator=generator, dtype=torch.float64)
    q = q / q.norm(dim=-1, keepdim=True)
    w, x, y, z = q.unbind(-1)
    R = torch.stack((
        1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w),
        2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w),
        2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y),
    ), dim=-1).reshape(shape + (3, 3))
    return R.to(dtype=dtype, device=device)


def ray_rotation(t: torch.Tensor, eps: float = 1e-12) -> torch.Tensor:
    """Minimal rotation ``R_ray`` taking the optical axis ``(0, 0, 1)`` onto ``t / |t|``.

    ``R_ray = I + [v]_x + [v]_x^2 / (1 + c)`` with ``v = z x d``, ``c = z . d``, ``d = t / |t|``
    (Rodrigues for the rotation about ``z x d`` by ``arccos(c)``). ``t`` on the optical axis gives
    ``I``; ``d = -z`` (behind the camera) gives ``diag(1, -1, -1)``.

    Args:
        t: (..., 3) object centre in the camera frame (any units).
    Returns:
        (..., 3, 3).
    """
    check_last(t, (3,), "t")
    d = _normalize(t, eps)
    dx, dy, c = d.unbind(-1)
    v = torch.stack((-dy, dx, torch.zeros_like(dx)), dim=-1)
    ok = (1.0 + c) > 1e-6
    inv = 1.0 / torch.where(ok, 1.0 + c, torch.ones_like(c))
    K = _skew(v)
    eye = torch.eye(3, dtype=t.dtype, device=t.device).expand(K.shape)
    R = eye + K + inv[..., None, None] * (K @ K)
    back = torch.diag(torch.tensor([1.0, -1.0, -1.0], dtype=t.dtype, device=t.device)).expand(K.shape)
    return torch.where(ok[..., None, None], R, back)


def egocentric_to_allocentric(R: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """``R_allo = R_ray(t)^T R_ego``. R (..., 3, 3), t (..., 3) -> (..., 3, 3)."""
    check_last(R, (3, 3), "R")
    return ray_rotation(t).transpose(-1, -2) @ R


def allocentric_to_egocentric(R_allo: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """``R_ego = R_ray(t) R_allo``. R_allo (..., 3, 3), t (..., 3) -> (..., 3, 3)."""
    check_last(R_allo, (3, 3), "R_allo")
    return ray_rotation(t) @ R_allo

