"""The DProST grid (Park et al., CVPR 2022) and the grid loss used for every pose in MRPE.

Grid (in the camera frame of a crop with intrinsics ``K``, ``crop_size x crop_size`` pixels):

* an ``n_xy x n_xy`` lattice of pixel positions at the centres of the cells of an even partition
  of the crop, ``u_i = (i + 0.5) crop_size / n_xy`` (``i = 0..n_xy-1``, edge-convention pixel
  coordinates; 8, 24, 40, 56 for a 64-pixel crop and ``n_xy = 4``), same for ``v``;
* their unit rays ``d = K^-1 (u, v, 1) / |K^-1 (u, v, 1)|``;
* ``n_z`` points along each ray at distances (along the ray, not camera z) evenly spaced from
  ``|t_gt| - r`` to ``|t_gt| + r`` (just ``|t_gt|`` for ``n_z = 1``), ``r`` the object radius;
* point order: depth-major, then row (``v``), then column (``u``): index
  ``iz * n_xy^2 + iv * n_xy + iu``. ``4 x 4 x 2 = 32`` points by default.

Loss: every pose ``(R, t)`` maps the grid into the object frame, ``p_obj = R^T (p_cam - t)``, and

    grid_loss = mean_n |p_obj(R_gt, t_gt)_n - p_obj(R, t)_n|_2 / diameter
                + | |t_gt|_2 - |t|_2 | / diameter,

i.e. both terms in units of the object diameter (dimensionless; 0.1 = a tenth of the diameter).
The grid is built from ``t_gt`` (and ``K``) and is the same for both poses.
"""

from __future__ import annotations

import torch

from .checks import check_last

__all__ = ["grid_pixels", "grid_points_camera", "grid_loss"]


def grid_pixels(crop_size: float, n_xy: int = 4, dtype: torch.dtype = torch.float32,
                device=None) -> torch.Tensor:
    """Lattice pixel positions ``(u, v)``, row-major. -> (n_xy * n_xy, 2)."""
    if int(n_xy) != n_xy or n_xy < 1:
        raise ValueError(f"n_xy must be a positive integer, got {n_xy}")
    if not crop_size > 0:
        raise ValueError(f"crop_size must be > 0, got {crop_size}")
    c = (torch.arange(n_xy, dtype=dtype, device=device) + 0.5) * (float(crop_size) / n_xy)
    v, u = torch.meshgrid(c, c, indexing="ij")
    return torch.stack((u.reshape(-1), v.reshape(-1)), dim=-1)


def _as_tensor_like(x, ref: torch.Tensor) -> torch.Tensor:
    return torch.as_tensor(x, dtype=ref.dtype, device=ref.device)


def grid_points_camera(K: torch.Tensor, crop_size: float, t_gt: torch.Tensor, radius,
                       n_xy: int = 4, n_z: int = 2) -> torch.Tensor:
    """Camera-frame grid points (see module docstring).

    Args:
        K: (..., 3, 3) crop intrinsics; crop_size: crop side in pixels.
        t_gt: (..., 3) ground-truth translation (metres), gives the mean distance ``|t_gt|``.
        radius: float or (...) tensor, half-depth of the grid along the rays (metres).
        n_xy, n_z: lattice size.
    Returns:
        (..., n_z * n_xy * n_xy, 3).
    """
    check_last(K, (3, 3), "K")
    check_last(t_gt, (3,), "t_gt")
    if int(n_z) != n_z or n_z < 1:
        raise ValueError(f"n_z must be a positive integer, got {n_z}")
    uv = grid_pixels(crop_size, n_xy, dtype=K.dtype, device=K.device)  # (P, 2)
    h = torch.cat((uv, torch.ones_like(uv[:, :1])), dim=-1)  # (P, 3)
    rays = h @ torch.linalg.inv(K).transpose(-1, -2)  # (..., P, 3)
    rays = rays / rays.norm(dim=-1, keepdim=True)
    radius = _as_tensor_like(radius, t_gt)
    offs = (torch.linspace(-1.0, 1.0, n_z, dtype=t_gt.dtype, device=t_gt.device) if n_z > 1
            else torch.zeros(1, dtype=t_gt.dtype, device=t_gt.device))
    dist = t_gt.norm(dim=-1)[..., None] + radius[..., None] * offs  # (..., n_z)
    pts = dist[..., :, None, None] * rays[..., None, :, :]  # (..., n_z, P, 3)
    return pts.flatten(-3, -2)


def grid_loss(R: torch.Tensor, t: torch.Tensor, R_gt: torch.Tensor, t_gt: torch.Tensor,
              K: torch.Tensor, crop_size: float, diameter, n_xy: int = 4,
              n_z: int = 2) -> torch.Tensor:
    """DProST grid-matching + grid-distance loss in diameter units (module docstring).

    Args:
        R, R_gt: (..., 3, 3); t, t_gt: (..., 3) metres; K: (..., 3, 3) crop intrinsics;
        crop_size: pixels; diameter: float or (...) metres (the grid radius is ``diameter / 2``).
    Returns:
        (...) loss per pose.
    """
    check_last(R, (3, 3), "R")
    check_last(R_gt, (3, 3), "R_gt")
    check_last(t, (3,), "t")
    diameter = _as_tensor_like(diameter, t)
    if bool((diameter <= 0).any()):
        raise ValueError("diameter must be > 0")
    pts = grid_points_camera(K, crop_size, t_gt, 0.5 * diameter, n_xy, n_z)  # (..., P, 3)
    # R^T (p - t) for row vectors: (p - t) @ R
    p_gt = (pts - t_gt[..., None, :]) @ R_gt
    p = (pts - t[..., None, :]) @ R
    d2 = ((p_gt - p) ** 2).sum(-1).clamp_min(1e-30)  # clamp: finite gradient at the optimum
    match = torch.sqrt(d2).mean(-1)
    dist = (t_gt.norm(dim=-1) - t.norm(dim=-1)).abs()
    return (match + dist) / diameter
