"""Pinhole camera: transforms, projection, zoom-in crops (pure torch + cv2 for the image warp).

Conventions (see ``docs/INTERFACES.md``):

* Pose ``x_cam = R x_obj + t`` in the OpenCV camera (x right, y down, z forward); metres.
* ``K = [[fx, s, cx], [0, fy, cy], [0, 0, 1]]`` maps camera points to the **continuous image
  plane**: ``u = (fx X + s Y) / Z + cx``, ``v = fy Y / Z + cy``. Pixel ``(u, v)`` (column, row)
  covers ``[u, u + 1) x [v, v + 1)`` of that plane, so integer coordinates are pixel *edges*,
  ``floor(uv)`` is the index of the pixel a point falls in and the ray of pixel ``(i, j)`` goes
  through ``(i + 0.5, j + 0.5)``. This is the convention of bop_toolkit's renderer and of
  Mitsuba's film.
* A crop box is ``(x0, y0, w, h)`` in the same edge coordinates: the crop covers
  ``[x0, x0 + w) x [y0, y0 + h)`` of the full image (``x0, y0`` need not be integers and the box
  may stick out of the image). Resizing it to ``out_size`` pixels gives the crop intrinsics
  ``K_crop = S T K``, ``T`` translating by ``(-x0, -y0)`` and ``S = diag(out_w / w, out_h / h, 1)``.
* OpenCV's ``warpAffine`` indexes pixels by their *centres* (index ``i`` sits at the edge
  coordinate ``i + 0.5``); :func:`crop_affine_cv2` adds and removes that half pixel so that the
  warped image agrees with ``K_crop`` exactly.

Functions taking boxes / intrinsics accept torch tensors or numpy arrays and return the same kind.
"""

from __future__ import annotations

from collections.abc import Sequence

import cv2
import numpy as np
import torch

from .checks import check_last

__all__ = [
    "transform_points",
    "project_camera_points",
    "project_points",
    "backproject",
    "object_ray_directions",
    "pixel_centers",
    "camera_pixel_directions",
    "camera_rays",
    "crop_box_from_bbox",
    "crop_intrinsics",
    "crop_affine_cv2",
    "crop_image",
    "focal_mean",
]


def transform_points(p: torch.Tensor, R: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """``R p + t`` for a set of points.

    Args:
        p: (..., N, 3) object-frame points.
        R: (..., 3, 3), t: (..., 3), broadcastable with ``p``'s leading dims.
    Returns:
        (..., N, 3) camera-frame points.
    """
    check_last(p, (3,), "p")
    check_last(R, (3, 3), "R")
    check_last(t, (3,), "t")
    return p @ R.transpose(-1, -2) + t[..., None, :]


def project_camera_points(x: torch.Tensor, K: torch.Tensor, eps: float = 1e-9) -> torch.Tensor:
    """Continuous image-plane coordinates of camera-frame points.

    Args:
        x: (..., N, 3) camera-frame points; depths below ``eps`` are clamped to ``eps`` (points
            behind the camera have no meaningful projection).
        K: (..., 3, 3), broadcastable.
    Returns:
        (..., N, 2) ``(u, v)``; ``floor`` gives the pixel index.
    """
    check_last(x, (3,), "x")
    check_last(K, (3, 3), "K")
    h = x @ K.transpose(-1, -2)
    return h[..., :2] / h[..., 2:].clamp_min(eps)


def project_points(p: torch.Tensor, K: torch.Tensor, R: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """Project object points with pose ``(R, t)`` and intrinsics ``K``.

    Args:
        p: (..., N, 3) object-frame points; K, R: (..., 3, 3); t: (..., 3).
    Returns:
        (..., N, 2) continuous pixel coordinates (``u = fx X / Z + cx``, edge convention).

    Example:
        >>> import torch
        >>> K = torch.tensor([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
        >>> project_points(torch.tensor([[0.1, 0.0, 0.0]]), K, torch.eye(3), torch.tensor([0.0, 0, 1]))
        tensor([[370., 240.]])
    """
    return project_camera_points(transform_points(p, R, t), K)


def backproject(uv: torch.Tensor, z: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    """Camera-frame points at depth ``z`` (camera z, not ray length) seen at ``uv``.

    Inverse of :func:`project_camera_points`: ``x = z K^-1 (u, v, 1)``.

    Args:
        uv: (..., N, 2) continuous pixel coordinates; z: (..., N); K: (..., 3, 3).
    Returns:
        (..., N, 3).
    """
    check_last(uv, (2,), "uv")
    check_last(K, (3, 3), "K")
    if z.shape != uv.shape[:-1]:
        z = z.expand(uv.shape[:-1])
    h = torch.cat((uv, torch.ones_like(uv[..., :1])), dim=-1)
    rays = h @ torch.linalg.inv(K).transpose(-1, -2)
    return rays * z[..., None]


def object_ray_directions(R: torch.Tensor, K: torch.Tensor, height: int, width: int) -> torch.Tensor:
    """Unit directions, in the object frame, of the camera rays through the pixel centres.

    ``d(u, v) = R^T K^-1 (u + 0.5, v + 0.5, 1) / |...|`` (the ray of pixel ``(u, v)``, rotated
    from the camera into the object frame of the pose ``x_cam = R x_obj + t``; ``t`` does not
    matter). The "normalized camera-to-object ray direction" of the paper's ``(X, Y, Z, d)``
    geometric feature.

    Args:
        R: (..., 3, 3) rotations; K: (..., 3, 3) intrinsics of a ``height x width`` image.
    Returns:
        (..., 3, height, width) unit vectors, dtype of ``R``.
    """
    check_last(R, (3, 3), "R")
    check_last(K, (3, 3), "K")
    h = pixel_centers(height, width, R.dtype, R.device).reshape(-1, 3)  # (HW, 3)
    M = R.transpose(-1, -2) @ torch.linalg.inv(K.to(R))  # (..., 3, 3)
    d = torch.einsum("...ij,nj->...in", M, h)  # (..., 3, HW)
    d = d / d.norm(dim=-2, keepdim=True)
    return d.reshape(*d.shape[:-1], height, width)


def pixel_centers(height: int, width: int, dtype: torch.dtype = torch.float64,
                  device=None) -> torch.Tensor:
    """Homogeneous pixel-centre coordinates ``(u + 0.5, v + 0.5, 1)``, row-major. -> (H, W, 3)."""
    v, u = torch.meshgrid(torch.arange(height, dtype=dtype, device=device) + 0.5,
                          torch.arange(width, dtype=dtype, device=device) + 0.5, indexing="ij")
    return torch.stack((u, v, torch.ones_like(u)), dim=-1)


def camera_pixel_directions(K: torch.Tensor, height: int, width: int) -> torch.Tensor:
    """Camera-frame ray directions ``K^-1 (u + 0.5, v + 0.5, 1)`` (camera z = 1, not unit).

    K: (..., 3, 3) -> (..., H, W, 3).
    """
    K = torch.as_tensor(K)
    x = pixel_centers(height, width, K.dtype, K.device)  # (H, W, 3)
    Kinv = torch.linalg.inv(K)
    return torch.einsum("...ij,hwj->...hwi", Kinv, x)


def camera_rays(K, R, t, height: int, width: int, normalize: bool = True):
    """Object-frame rays of every pixel of the OpenCV camera (K, R, t).

    Args:
        K, R: (..., 3, 3); t: (..., 3) (torch tensors or arrays; computed in their dtype, numpy in
            float64).
        normalize: unit directions if True; else the directions have camera z = 1 (a hit at ray
            parameter ``lambda`` then has camera depth ``lambda``).
    Returns:
        ``(origins (..., H, W, 3), directions (..., H, W, 3), z_per_unit (..., H, W))`` with
        ``origins = -R^T t`` (the camera centre), ``directions = R^T d_cam`` and ``z_per_unit`` the
        camera z per unit of ray parameter (1 when not normalized): depth = t_hit * z_per_unit.
    """
    K, R, t = (torch.as_tensor(np.asarray(a, np.float64)) if not isinstance(a, torch.Tensor) else a
               for a in (K, R, t))
    dtype = torch.promote_types(torch.promote_types(K.dtype, R.dtype), t.dtype)
    if not dtype.is_floating_point:
        dtype = torch.float64
    K, R, t = K.to(dtype), R.to(dtype), t.to(dtype)
    d_cam = camera_pixel_directions(K, height, width)  # (..., H, W, 3)
    if normalize:
        n = d_cam.norm(dim=-1, keepdim=True)
        d_cam = d_cam / n
        z = d_cam[..., 2]
    else:
        z = torch.ones_like(d_cam[..., 2])
    d_obj = torch.einsum("...ji,...hwj->...hwi", R, d_cam)  # R^T d
    o = -torch.einsum("...ji,...j->...i", R, t)  # -R^T t
    o = o[..., None, None, :].expand_as(d_obj)
    return o, d_obj, z


def focal_mean(K):
    """``(fx + fy) / 2``. (..., 3, 3) -> (...). Torch or numpy."""
    return 0.5 * (K[..., 0, 0] + K[..., 1, 1])


def _as_torch(x, name: str) -> tuple[torch.Tensor, bool]:
    if isinstance(x, torch.Tensor):
        return x, False
    if isinstance(x, (np.ndarray, Sequence, np.generic)):
        a = np.asarray(x)
        if not np.issubdtype(a.dtype, np.number):
            raise TypeError(f"{name} must be numeric, got dtype {a.dtype}")
        return torch.from_numpy(a.astype(np.float64)), True
    raise TypeError(f"{name} must be a torch.Tensor or array-like, got {type(x).__name__}")


def crop_box_from_bbox(bbox_xywh, scale: float = 1.5):
    """Square zoom-in box around a detection.

    Args:
        bbox_xywh: (..., 4) BOP box ``(x, y, w, h)`` in edge coordinates (the box covers
            ``[x, x + w) x [y, y + h)``), torch or numpy.
        scale: side of the crop relative to ``max(w, h)``.
    Returns:
        (..., 4) ``(x0, y0, side, side)`` with ``side = scale * max(w, h)``, centred on the box
        centre ``(x + w / 2, y + h / 2)``. Same kind (torch / numpy) as the input.

    Example:
        >>> import numpy as np
        >>> crop_box_from_bbox(np.array([100.0, 50.0, 40.0, 20.0]), scale=1.5)
        array([90., 30., 60., 60.])
    """
    b, was_np = _as_torch(bbox_xywh, "bbox_xywh")
    check_last(b, (4,), "bbox_xywh")
    if not scale > 0:
        raise ValueError(f"scale must be > 0, got {scale}")
    x, y, w, h = b.unbind(-1)
    if bool(((w <= 0) | (h <= 0)).any()):
        raise ValueError("bbox_xywh must have w > 0 and h > 0")
    side = scale * torch.maximum(w, h)
    cx, cy = x + 0.5 * w, y + 0.5 * h
    out = torch.stack((cx - 0.5 * side, cy - 0.5 * side, side, side), dim=-1)
    return out.numpy() if was_np else out


def _out_wh(out_size) -> tuple[int, int]:
    if isinstance(out_size, (int, np.integer)):
        ow = oh = int(out_size)
    else:
        ow, oh = (int(v) for v in out_size)
    if ow <= 0 or oh <= 0:
        raise ValueError(f"out_size must be positive, got {out_size}")
    return ow, oh


def crop_intrinsics(K, crop_box, out_size):
    """Intrinsics of a crop resized to ``out_size``: ``K_crop = S T K``.

    ``T = [[1, 0, -x0], [0, 1, -y0], [0, 0, 1]]`` moves the box corner to the origin and
    ``S = diag(out_w / w, out_h / h, 1)`` resizes. No half pixel appears: in the edge convention
    a continuous coordinate ``u`` of the full image becomes ``s (u - x0)`` in the crop, which maps
    the crop's left edge ``x0`` to 0 and its right edge ``x0 + w`` to ``out_w``; pixel centres
    ``u + 0.5`` map to ``s (u + 0.5 - x0)``, the centres of the output pixels in the same convention.
    (The half pixel only appears when talking to OpenCV, see :func:`crop_affine_cv2`.)

    Args:
        K: (..., 3, 3); crop_box: (..., 4) ``(x0, y0, w, h)``; out_size: int (square) or
            ``(out_w, out_h)``. Torch or numpy (the result follows ``K``).
    Returns:
        (..., 3, 3).

    Example:
        A 128x128 box at (256, 176) of a 640x480 image, resized to the 64x64 feature grid:

        >>> import numpy as np
        >>> K = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
        >>> crop_intrinsics(K, np.array([256.0, 176, 128, 128]), 64)
        array([[250.,   0.,  32.],
               [  0., 250.,  32.],
               [  0.,   0.,   1.]])
    """
    Kt, k_np = _as_torch(K, "K")
    bt, _ = _as_torch(crop_box, "crop_box")
    check_last(Kt, (3, 3), "K")
    check_last(bt, (4,), "crop_box")
    bt = bt.to(Kt.dtype)
    ow, oh = _out_wh(out_size)
    x0, y0, w, h = bt.unbind(-1)
    if bool(((w <= 0) | (h <= 0)).any()):
        raise ValueError("crop_box must have w > 0 and h > 0")
    sx, sy = ow / w, oh / h
    o, i = torch.zeros_like(sx), torch.ones_like(sx)
    A = torch.stack((sx, o, -sx * x0, o, sy, -sy * y0, o, o, i), dim=-1)
    A = A.reshape(bt.shape[:-1] + (3, 3))
    out = A @ Kt
    return out.numpy() if k_np else out


def crop_affine_cv2(crop_box, out_size) -> np.ndarray:
    """2x3 affine for ``cv2.warpAffine`` (source -> destination, both centre-indexed) of a crop.

    With ``s = out / w``: ``x_dst + 0.5 = s (x_src + 0.5 - x0)``, i.e.
    ``x_dst = s x_src + s (0.5 - x0) - 0.5`` (and likewise in y), consistent with
    :func:`crop_intrinsics`.

    Args:
        crop_box: (4,) ``(x0, y0, w, h)``; out_size: int or ``(out_w, out_h)``.
    Returns:
        (2, 3) float64.
    """
    b = np.asarray(crop_box.detach().cpu() if isinstance(crop_box, torch.Tensor) else crop_box,
                   dtype=np.float64)
    if b.shape != (4,):
        raise ValueError(f"crop_box must have shape (4,), got {b.shape}")
    x0, y0, w, h = b
    if w <= 0 or h <= 0:
        raise ValueError("crop_box must have w > 0 and h > 0")
    ow, oh = _out_wh(out_size)
    sx, sy = ow / w, oh / h
    return np.array([[sx, 0.0, sx * (0.5 - x0) - 0.5],
                     [0.0, sy, sy * (0.5 - y0) - 0.5]], dtype=np.float64)


def crop_image(img: np.ndarray, crop_box, out_size, interpolation: int = cv2.INTER_LINEAR,
               border_value: float | Sequence[float] = 0) -> np.ndarray:
    """Cut ``crop_box`` out of ``img`` and resize it to ``out_size``, consistent with ``K_crop``.

    A point at continuous coordinate ``u`` of ``img`` appears at ``s (u - x0)`` of the output,
    exactly where :func:`crop_intrinsics` projects it. Parts of the box outside the image are
    filled with ``border_value``. Bilinear downsampling by a large factor aliases (OpenCV's
    ``INTER_AREA`` is not available in ``warpAffine``); blur first if that matters. OpenCV
    quantises the interpolation position to 1/32 source pixel.

    Args:
        img: (H, W) or (H, W, C) numpy array; uint8, uint16, int16, float32, float64 or bool
            (bool is warped as uint8 and thresholded back).
        crop_box: (4,) ``(x0, y0, w, h)`` in edge coordinates.
        out_size: int (square) or ``(out_w, out_h)``.
        interpolation: a ``cv2.INTER_*`` flag (``INTER_NEAREST`` for masks and label images).
        border_value: scalar or one value per channel.
    Returns:
        (out_h, out_w) or (out_h, out_w, C), same dtype as ``img``.
    """
    if not isinstance(img, np.ndarray) or img.ndim not in (2, 3):
        raise ValueError("img must be a numpy array of shape (H, W) or (H, W, C)")
    if img.ndim == 3 and img.shape[2] == 0:
        raise ValueError("img has no channels")
    M = crop_affine_cv2(crop_box, out_size)
    ow, oh = _out_wh(out_size)
    is_bool = img.dtype == np.bool_
    src = img.astype(np.uint8) * 255 if is_bool else img
    if src.dtype not in (np.uint8, np.uint16, np.int16, np.float32, np.float64):
        raise TypeError(f"crop_image: unsupported dtype {img.dtype}")
    squeeze = src.ndim == 2
    if squeeze:
        src = src[:, :, None]
    C = src.shape[2]
    bv = np.asarray(border_value, dtype=np.float64).reshape(-1)
    if bv.size == 1:
        bv = np.full(C, bv[0])
    elif bv.size != C:
        raise ValueError(f"border_value must be a scalar or have {C} values, got {bv.size}")
    if is_bool:
        bv = (bv != 0) * 255.0
    outs = []
    for c0 in range(0, C, 4):  # cv2's borderValue is a 4-vector: warp at most 4 channels at once
        chunk = np.ascontiguousarray(src[:, :, c0:c0 + 4])
        val = tuple(float(v) for v in bv[c0:c0 + 4]) + (0.0,) * (4 - min(4, C - c0))
        o = cv2.warpAffine(chunk, M, (ow, oh), flags=interpolation,
                           borderMode=cv2.BORDER_CONSTANT, borderValue=val)
        outs.append(o.reshape(oh, ow, -1))
    out = np.concatenate(outs, axis=2)
    if squeeze:
        out = out[:, :, 0]
    if is_bool:
        out = out >= 128
    return out
