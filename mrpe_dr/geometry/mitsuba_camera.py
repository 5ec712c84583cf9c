"""OpenCV camera (K, R, t) -> Mitsuba sensors: the one place for the Mitsuba camera conventions.

The pixel-centre rays these sensors sample (:func:`~mrpe_dr.geometry.camera.camera_rays`, pure
torch) live in :mod:`mrpe_dr.geometry.camera` and are re-exported here.

Conventions (DESIGN.md, docs/render.md):

* Pose ``x_cam = R x_obj + t``; OpenCV camera frame: x right, y down, z forward; metres.
* ``K = [[fx, s, cx], [0, fy, cy], [0, 0, 1]]``; pixel ``(u, v)`` (column, row) covers
  ``[u, u+1) x [v, v+1)`` of the image plane of ``K`` and its ray passes through
  ``(u + 0.5, v + 0.5)``: in the camera frame ``d = K^-1 (u + 0.5, v + 0.5, 1)`` (camera z of
  ``d`` is 1, so a hit at ``x = lambda d`` has depth ``z = lambda``).
* Mitsuba's camera frame looks along +z with +x to the *left* of the image and +y *up*, i.e.
  ``x_mi = diag(-1, -1, 1) x_cv``. Its ``to_world`` (camera -> world, the world being the object
  frame when the object sits at the origin) is therefore
  ``to_world = [R^T | -R^T t] @ diag(-1, -1, 1, 1)`` (a proper rotation: no scale, so Mitsuba
  accepts it).
* Mitsuba's ``perspective`` sensor with ``fov_axis='x'`` and ``fov = 2 atan(W / (2 fx))`` has
  square pixels (``fy = fx`` is implied by the film's aspect ratio) and its optical centre shifted
  by ``principal_point_offset_x = -(cx - W/2) / W``, ``principal_point_offset_y = -(cy - H/2) / H``
  (fractions of the film; verified ray by ray in ``tests/render/test_mitsuba_camera.py``).
* fx != fy (or skew): the perspective sensor cannot represent it and rejects any scale in
  ``to_world``. :func:`opencv_to_mitsuba_sensor` raises for it; :func:`opencv_to_pinhole_sensor`
  returns our ``mrpe_pinhole`` sensor (a Python Mitsuba sensor, ``mrpe_dr.render.sensor``) that
  takes the full ``K`` and works with every integrator (``mrpe_aov``, ``path``, ...).
* Sensor dicts use a ``box`` reconstruction filter and a non-jittered 1-spp ``stratified`` sampler
  by default, so a 1-spp render samples exactly the pixel-centre rays above (geometric AOVs);
  pass ``spp > 1`` / ``jitter=True`` for path tracing.
"""

from __future__ import annotations

import math

import numpy as np
import torch

# the pure-torch rays live with the other camera geometry; re-exported for the sensor code
from .camera import camera_pixel_directions, camera_rays, pixel_centers

__all__ = [
    "opencv_to_mitsuba_to_world",
    "principal_point_offsets",
    "fov_x_degrees",
    "opencv_to_mitsuba_sensor",
    "opencv_to_pinhole_sensor",
    "pixel_centers",
    "camera_pixel_directions",
    "camera_rays",
]

#: Mitsuba camera frame = OpenCV camera frame with x and y flipped.
CV_TO_MI = np.diag([-1.0, -1.0, 1.0, 1.0])


def _np(x, shape: tuple[int, ...], name: str) -> np.ndarray:
    if isinstance(x, torch.Tensor):
        x = x.detach().cpu().double().numpy()
    a = np.asarray(x, dtype=np.float64)
    if a.shape != shape:
        raise ValueError(f"{name} must have shape {shape}, got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name} has non-finite values")
    return a


def opencv_to_mitsuba_to_world(R, t) -> np.ndarray:
    """Mitsuba camera-to-world matrix for the OpenCV pose ``x_cam = R x_obj + t``.

    The world is the object frame. Returns (4, 4) float64 ``[R^T | -R^T t] @ diag(-1, -1, 1, 1)``.
    """
    R = _np(R, (3, 3), "R")
    t = _np(t, (3,), "t")
    cam_to_obj = np.eye(4)
    cam_to_obj[:3, :3] = R.T
    cam_to_obj[:3, 3] = -R.T @ t
    return cam_to_obj @ CV_TO_MI


def principal_point_offsets(K, width: int, height: int) -> tuple[float, float]:
    """Mitsuba ``principal_point_offset_x/_y`` for OpenCV ``K``: ``(-(cx - W/2)/W, -(cy - H/2)/H)``."""
    K = _np(K, (3, 3), "K")
    return (-(K[0, 2] - 0.5 * width) / width, -(K[1, 2] - 0.5 * height) / height)


def fov_x_degrees(K, width: int) -> float:
    """Horizontal field of view of the film, ``2 atan(W / (2 fx))``, in degrees."""
    K = _np(K, (3, 3), "K")
    return math.degrees(2.0 * math.atan(0.5 * width / K[0, 0]))


def _check_K(K: np.ndarray) -> None:
    if not (K[0, 0] > 0 and K[1, 1] > 0):
        raise ValueError(f"K must have positive focal lengths, got fx={K[0, 0]}, fy={K[1, 1]}")
    if not (abs(K[1, 0]) < 1e-12 and abs(K[2, 0]) < 1e-12 and abs(K[2, 1]) < 1e-12
            and abs(K[2, 2] - 1.0) < 1e-12):
        raise ValueError(f"K must be [[fx, s, cx], [0, fy, cy], [0, 0, 1]], got {K.tolist()}")


def _film_sampler(width: int, height: int, spp: int, jitter: bool, pixel_format: str,
                  film: dict | None, sampler: dict | None) -> tuple[dict, dict]:
    if int(width) != width or int(height) != height or width < 1 or height < 1:
        raise ValueError(f"width and height must be positive integers, got {width}x{height}")
    film = dict(film) if film is not None else {}
    film.setdefault("type", "hdrfilm")
    film.setdefault("rfilter", {"type": "box"})
    film.setdefault("pixel_format", pixel_format)
    film["width"], film["height"] = int(width), int(height)
    if sampler is None:
        sampler = {"type": "stratified", "sample_count": int(spp), "jitter": bool(jitter)}
    return film, sampler


def _transform(M: np.ndarray):
    from mrpe_dr.render import ensure_variant  # lazy: Mitsuba is only needed here

    ensure_variant()
    import mitsuba as mi

    return mi.ScalarTransform4f(M.tolist())


def opencv_to_mitsuba_sensor(K, R, t, width: int, height: int, *, spp: int = 1,
                             jitter: bool = False, near_clip: float = 1e-3,
                             far_clip: float = 1e4, pixel_format: str = "rgb",
                             film: dict | None = None, sampler: dict | None = None,
                             f_rtol: float = 1e-6) -> dict:
    """Mitsuba ``perspective`` sensor dict (for ``mi.load_dict``) seeing what OpenCV (K, R, t) sees.

    The object frame is Mitsuba's world frame. Requires square pixels: raises ``ValueError`` when
    ``|fx - fy| > f_rtol * fx`` or K has skew (use :func:`opencv_to_pinhole_sensor` there).
    """
    K = _np(K, (3, 3), "K")
    _check_K(K)
    if abs(K[0, 0] - K[1, 1]) > f_rtol * K[0, 0] or abs(K[0, 1]) > f_rtol * K[0, 0]:
        raise ValueError(
            f"Mitsuba's perspective sensor has square pixels (one fov) and no skew; got fx={K[0, 0]}, "
            f"fy={K[1, 1]}, skew={K[0, 1]}. Use opencv_to_pinhole_sensor (our 'mrpe_pinhole' "
            f"sensor, full K) for fx != fy.")
    film_d, sampler_d = _film_sampler(width, height, spp, jitter, pixel_format, film, sampler)
    ox, oy = principal_point_offsets(K, width, height)
    return {
        "type": "perspective",
        "fov_axis": "x",
        "fov": fov_x_degrees(K, width),
        "principal_point_offset_x": ox,
        "principal_point_offset_y": oy,
        "near_clip": float(near_clip),
        "far_clip": float(far_clip),
        "to_world": _transform(opencv_to_mitsuba_to_world(R, t)),
        "film": film_d,
        "sampler": sampler_d,
    }


def opencv_to_pinhole_sensor(K, R, t, width: int, height: int, *, spp: int = 1,
                             jitter: bool = False, near_clip: float = 1e-3,
                             far_clip: float = 1e4, pixel_format: str = "rgb",
                             film: dict | None = None, sampler: dict | None = None) -> dict:
    """Our ``mrpe_pinhole`` sensor dict: a full OpenCV ``K`` (fx != fy, skew, any principal point).

    Same ``to_world`` and film conventions as :func:`opencv_to_mitsuba_sensor`; the sensor
    (``mrpe_dr.render.sensor``) is registered by ``mrpe_dr.render.set_variant``.
    """
    K = _np(K, (3, 3), "K")
    _check_K(K)
    film_d, sampler_d = _film_sampler(width, height, spp, jitter, pixel_format, film, sampler)
    return {
        "type": "mrpe_pinhole",
        "fx": float(K[0, 0]), "fy": float(K[1, 1]), "cx": float(K[0, 2]), "cy": float(K[1, 2]),
        "skew": float(K[0, 1]),
        "near_clip": float(near_clip),
        "far_clip": float(far_clip),
        "to_world": _transform(opencv_to_mitsuba_to_world(R, t)),
        "film": film_d,
        "sampler": sampler_d,
    }
