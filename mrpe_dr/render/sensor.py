"""``mrpe_pinhole``: a Mitsuba sensor with a full OpenCV intrinsic matrix (fx != fy, skew).

Mitsuba's ``perspective`` sensor has a single field of view (square pixels) and refuses a scale in
``to_world``, so it cannot represent ``fx != fy``. This Python sensor takes the OpenCV ``K`` in
pixels of the film (``fx``, ``fy``, ``cx``, ``cy``, ``skew``) and the same ``to_world`` as the
perspective sensor of :func:`mrpe_dr.geometry.mitsuba_camera.opencv_to_mitsuba_sensor`
(``[R^T | -R^T t] @ diag(-1, -1, 1, 1)``, Mitsuba camera frame = OpenCV frame with x, y flipped).

Film sample ``s in [0, 1]^2`` (relative to the film crop, as Mitsuba's integrators pass it) is the
continuous pixel position ``(x, y) = s * crop_size + crop_offset``; its ray in the OpenCV camera
frame is ``d = K^-1 (x, y, 1)``, so a pixel-centre sample ``s = (u + 0.5, v + 0.5) / (W, H)`` gives
exactly the ray of :func:`mrpe_dr.geometry.camera.camera_rays`. Rays start on the near
plane (camera z = ``near_clip``) and end on the far plane, like Mitsuba's perspective camera.
Use with ``opencv_to_pinhole_sensor`` (registered by :func:`mrpe_dr.render.set_variant`).
"""

from __future__ import annotations

from . import _activate

_activate()

import drjit as dr  # noqa: E402
import mitsuba as mi  # noqa: E402

__all__ = ["MrpePinholeSensor", "register"]


class MrpePinholeSensor(mi.Sensor):
    """Pinhole sensor with OpenCV intrinsics (see the module docstring)."""

    def __init__(self, props: mi.Properties):
        super().__init__(props)
        for key in ("fx", "fy", "cx", "cy"):
            if key not in props:
                raise ValueError(f"mrpe_pinhole: missing float property {key!r}")
        self.fx = float(props["fx"])
        self.fy = float(props["fy"])
        self.cx = float(props["cx"])
        self.cy = float(props["cy"])
        self.skew = float(props["skew"]) if "skew" in props else 0.0
        self.near_clip = float(props["near_clip"]) if "near_clip" in props else 1e-3
        self.far_clip = float(props["far_clip"]) if "far_clip" in props else 1e4
        if not (self.fx > 0 and self.fy > 0):
            raise ValueError(f"mrpe_pinhole: fx, fy must be > 0, got {self.fx}, {self.fy}")
        if not (0 < self.near_clip < self.far_clip):
            raise ValueError("mrpe_pinhole: need 0 < near_clip < far_clip")
        film = self.film()
        self._crop_size = mi.ScalarVector2f(film.crop_size())
        self._crop_offset = mi.ScalarVector2f(film.crop_offset())

    def _local_direction(self, position_sample: mi.Point2f) -> mi.Vector3f:
        """Unnormalized Mitsuba-camera-frame direction (z = 1) of a film sample."""
        p = dr.fma(position_sample, self._crop_size, self._crop_offset)
        y_cv = (p.y - self.cy) / self.fy
        x_cv = (p.x - self.cx - self.skew * y_cv) / self.fx
        return mi.Vector3f(-x_cv, -y_cv, 1.0)  # OpenCV -> Mitsuba camera frame: flip x, y

    def sample_ray(self, time: mi.Float, sample1: mi.Float, sample2: mi.Point2f,
                   sample3: mi.Point2f, active: mi.Bool = True) -> tuple[mi.Ray3f, mi.Spectrum]:
        d_local = self._local_direction(sample2)
        d = dr.normalize(self.world_transform() @ d_local)
        near_t = self.near_clip * dr.norm(d_local)  # d_local.z == 1: camera z -> ray length
        far_t = self.far_clip * dr.norm(d_local)
        o = self.world_transform().translation() + d * near_t
        ray = mi.Ray3f(o, d)
        ray.maxt = far_t - near_t
        ray.time = time
        return ray, mi.Spectrum(1.0)

    def sample_ray_differential(self, time: mi.Float, sample1: mi.Float, sample2: mi.Point2f,
                                sample3: mi.Point2f,
                                active: mi.Bool = True) -> tuple[mi.RayDifferential3f, mi.Spectrum]:
        ray, weight = self.sample_ray(time, sample1, sample2, sample3, active)
        rd = mi.RayDifferential3f(ray)
        rd.has_differentials = False
        return rd, weight

    def to_string(self) -> str:
        return (f"MrpePinholeSensor[fx={self.fx}, fy={self.fy}, cx={self.cx}, cy={self.cy}, "
                f"skew={self.skew}, film={self.film()}]")


_registered: set[str] = set()


def register() -> None:
    """Register ``mrpe_pinhole`` with Mitsuba's plugin manager for the active variant (idempotent)."""
    if mi.variant() in _registered:
        return
    mi.register_sensor("mrpe_pinhole", lambda props: MrpePinholeSensor(props))
    _registered.add(mi.variant())


register()
