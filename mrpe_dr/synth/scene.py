"""The persistent Mitsuba scene of the generator (:class:`MitsubaScene`, built once in the camera
frame and re-posed per image): path-traced RGB with auto exposure and the pixel-centre ray cast
that gives depth and the closest surface of every pixel."""

from __future__ import annotations

from typing import Any

import numpy as np
import trimesh

import mrpe_dr  # noqa: F401  (selects a usable libLLVM before Dr.Jit is imported)

from .appearance import _linear_to_srgb
from .config import RenderConfig
from .layout import Layout, Placed
from .objects import SynthObject, _is_smooth


# ----------------------------------------------------------------------------------------------
# Mitsuba scene: path-traced RGB and full-scene depth
# ----------------------------------------------------------------------------------------------

_ENV_Y_UP_TO_Z_UP = np.array([[1.0, 0, 0, 0], [0, 0, -1.0, 0], [0, 1.0, 0, 0], [0, 0, 0, 1.0]])
_PARKED = np.array([0.0, 0.0, -1.0e3])  # unused meshes: shrunk to a point behind the camera


def _parked_matrix() -> np.ndarray:
    M = np.diag([1e-4, 1e-4, 1e-4, 1.0])
    M[:3, 3] = _PARKED
    return M


class MitsubaScene:
    """One persistent Mitsuba scene (camera frame) re-posed for every image.

    Holds one mesh per target object (vertices re-posed per image), one instanced mesh (a
    ``shapegroup`` in its object frame + an ``instance``) per distractor of the bank, the floor
    (a 2-triangle mesh), an environment map and ``max_lights`` point lights. :meth:`set_geometry`
    puts the meshes at their camera-frame poses (unused ones are shrunk to a point far behind the
    camera, and left alone while they stay unused), :meth:`set_appearance` sets materials,
    textures and lights; :meth:`render_linear` path-traces, :meth:`raycast` gives camera z and the
    hit shape of every pixel-centre ray.

    Args:
        hide_env: hide the environment from camera rays (black background; tests).
    """

    def __init__(self, objects: dict[int, SynthObject], bank: list[trimesh.Trimesh],
                 floor: trimesh.Trimesh, K: np.ndarray, width: int, height: int,
                 rcfg: RenderConfig, hide_env: bool = False):
        from mrpe_dr.render import ensure_variant

        ensure_variant(rcfg.variant)
        import drjit as dr
        import mitsuba as mi

        from mrpe_dr.geometry.mitsuba_camera import opencv_to_pinhole_sensor

        self.dr, self.mi = dr, mi
        self.K, self.W, self.H = np.asarray(K, np.float64), int(width), int(height)
        self.rcfg = rcfg
        self.max_lights = max(1, rcfg.lights[1])
        # multi-jittered samples (any count; Mitsuba's stratified sampler wants squares)
        sensor = opencv_to_pinhole_sensor(self.K, np.eye(3), np.zeros(3), self.W, self.H,
                                          sampler={"type": "multijitter",
                                                   "sample_count": int(rcfg.spp), "jitter": True})
        d: dict[str, Any] = {
            "type": "scene",
            "integrator": {"type": "path", "max_depth": int(rcfg.max_depth),
                           "rr_depth": int(rcfg.rr_depth), "hide_emitters": bool(hide_env)},
            "sensor": sensor,
        }
        self._rest: dict[str, tuple[np.ndarray, np.ndarray | None]] = {}
        self._meshes: dict[str, Any] = {}
        self._bsdf: dict[str, str] = {}
        self._inst: set[str] = set()
        self._parked: dict[str, bool] = {}
        for oid, o in objects.items():
            tex_bsdf = None
            if o.texture is not None:
                tex_bsdf = {"type": "bitmap", "bitmap": mi.Bitmap(o.texture), "raw": True,
                            "filter_type": "bilinear"}
            # plain meshes: Mitsuba 3.9 interpolates mesh attributes (vertex colours) wrongly on
            # instanced meshes, so only the uniformly coloured distractors are instanced
            d[f"obj_{oid}"] = self._mesh(f"obj_{oid}", o.mesh, o.smooth, o.colors, o.uv, tex_bsdf)
        for k, m in enumerate(bank):
            self._instanced(d, f"dis_{k}", m, _is_smooth(m), None, None, None)
        ft = np.full((rcfg.floor_texture_size, rcfg.floor_texture_size, 3), 0.5, np.float32)
        uv = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])
        d["floor"] = self._mesh("floor", floor, False, None, uv,
                                {"type": "bitmap", "bitmap": mi.Bitmap(ft), "raw": True,
                                 "filter_type": "bilinear"})
        ew = rcfg.env_texture_width
        d["env"] = {"type": "envmap", "bitmap": mi.Bitmap(np.ones((max(4, ew // 2), ew, 3), np.float32)),
                    "to_world": mi.ScalarTransform4f(_ENV_Y_UP_TO_Z_UP.tolist())}
        for k in range(self.max_lights):
            d[f"light_{k}"] = {"type": "point", "position": _PARKED.tolist(),
                               "intensity": {"type": "rgb", "value": [0.0, 0.0, 0.0]}}
        self.scene = mi.load_dict(d)
        self.params = mi.traverse(self.scene)
        self.obj_keys = {oid: f"obj_{oid}" for oid in objects}
        self.bank_keys = [f"dis_{k}" for k in range(len(bank))]
        #: Dr.Jit registry id of each mesh (objects, distractors, floor): what :meth:`raycast`
        #: returns per pixel
        def rid(sh) -> int:
            return int(np.array(dr.reinterpret_array(mi.UInt32, mi.ShapePtr(sh)))[0])

        by_id = {sh.id(): sh for sh in self.scene.shapes()}
        self.shape_of = {name: rid(by_id[f"inst_{name}"] if name in self._inst else m)
                         for name, m in self._meshes.items()}
        # pixel-centre rays of the camera (camera frame = scene frame)
        self._rays, self._zper = self.pixel_rays(self.K, self.H, self.W)

    def pixel_rays(self, K: np.ndarray, height: int, width: int):
        """``(mi.Ray3f of the H*W pixel centres (row-major, unit directions from the camera
        centre), z_per_unit (H, W))`` of a pinhole camera ``K`` at the origin of the scene frame."""
        from mrpe_dr.geometry.camera import camera_rays

        mi = self.mi
        _, dirs, zper = camera_rays(K, np.eye(3), np.zeros(3), height, width, normalize=True)
        dn = dirs.reshape(-1, 3).numpy().astype(np.float32)
        rays = mi.Ray3f(mi.Point3f(0.0, 0.0, 0.0),
                        mi.Vector3f(dn[:, 0].copy(), dn[:, 1].copy(), dn[:, 2].copy()))
        return rays, zper.reshape(height, width).numpy()

    def _instanced(self, d: dict, name: str, mesh, smooth, colors, uv, tex) -> None:
        d[f"grp_{name}"] = {"type": "shapegroup",
                            name: self._mesh(name, mesh, smooth, colors, uv, tex)}
        d[f"inst_{name}"] = {"type": "instance", "shapegroup": {"type": "ref", "id": f"grp_{name}"},
                             "to_world": self.mi.ScalarTransform4f(_parked_matrix().tolist())}
        self._bsdf[name] = f"grp_{name}.{name}.bsdf"
        self._inst.add(name)
        self._parked[name] = True

    def _mesh(self, name, mesh, smooth, colors, uv, tex):
        mi = self.mi
        v = np.asarray(mesh.vertices, np.float64)
        f = np.asarray(mesh.faces, np.int64)
        n = np.asarray(mesh.vertex_normals, np.float64) if smooth else None
        if tex is not None:
            base = tex
        elif colors is not None:
            base = {"type": "mesh_attribute", "name": "vertex_color"}
        else:
            base = {"type": "rgb", "value": [0.5, 0.5, 0.5]}
        bsdf = {"type": "principled", "base_color": base, "roughness": 0.5, "specular": 0.5,
                "metallic": 0.0}
        props = mi.Properties()
        props["bsdf"] = mi.load_dict(bsdf)
        m = mi.Mesh(name, len(v), len(f), props=props, has_vertex_normals=n is not None,
                    has_vertex_texcoords=uv is not None)
        p = mi.traverse(m)
        p["vertex_positions"] = mi.Float(np.ascontiguousarray(v, np.float32).ravel())
        p["faces"] = mi.UInt32(np.ascontiguousarray(f, np.uint32).ravel())
        if n is not None:
            p["vertex_normals"] = mi.Float(np.ascontiguousarray(n, np.float32).ravel())
        if uv is not None:
            p["vertex_texcoords"] = mi.Float(np.ascontiguousarray(uv, np.float32).ravel())
        p.update()
        if colors is not None:
            m.add_attribute("vertex_color", 3, mi.Float(np.ascontiguousarray(colors, np.float32).ravel()))
        self._rest[name] = (v, n)
        self._meshes[name] = m
        self._bsdf.setdefault(name, f"{name}.bsdf")
        return m

    def _pose_mesh(self, key: str, R: np.ndarray | None, t: np.ndarray | None) -> None:
        """Put mesh ``key`` at camera-frame pose (R, t); ``R=None`` parks it (shrunk to a point
        far behind the camera)."""
        mi = self.mi
        if R is None and self._parked.get(key):
            return  # already parked: the scene holds exactly the parked state
        self._parked[key] = R is None
        if key in self._inst:
            M = _parked_matrix() if R is None else np.block([[R, np.reshape(t, (3, 1))],
                                                              [np.zeros((1, 3)), np.ones((1, 1))]])
            self.params[f"inst_{key}.to_world"] = self._op(mi.AffineTransform4f(M.tolist()))
            return
        v, n = self._rest[key]
        if R is None:
            vv, nn = (v - v.mean(0)) * 1e-4 + _PARKED, n
        else:
            vv, nn = v @ R.T + t, None if n is None else n @ R.T
        self.params[f"{key}.vertex_positions"] = mi.Float(np.ascontiguousarray(vv, np.float32).ravel())
        if nn is not None:
            self.params[f"{key}.vertex_normals"] = mi.Float(np.ascontiguousarray(nn, np.float32).ravel())

    # Values go into the scene as *opaque* Dr.Jit variables: a literal would be baked into the
    # path tracer's kernel and every new value would recompile it.
    def _op(self, x):
        self.dr.make_opaque(x)
        return x

    def _f(self, x: float):
        return self.dr.opaque(self.mi.Float, float(x))

    def _v(self, cls, xs):
        return self._op(cls(*[float(x) for x in xs]))

    def _set_material(self, key: str, p: Placed, color: bool) -> None:
        mi = self.mi
        self.params[f"{self._bsdf[key]}.roughness.value"] = self._f(p.roughness)
        self.params[f"{self._bsdf[key]}.specular"] = self._f(p.specular)
        self.params[f"{self._bsdf[key]}.metallic.value"] = self._f(p.metallic)
        if color:
            self.params[f"{self._bsdf[key]}.base_color.value"] = self._v(mi.Color3f, p.color)

    def set_geometry(self, L: Layout) -> None:
        """Pose every mesh of ``L`` in the camera frame (unused ones are parked)."""
        Rc, tc = L.R_cw, L.t_cw
        used = {p.key: p for p in L.targets}
        for oid, key in self.obj_keys.items():
            p = used.get(oid)
            self._pose_mesh(key, None if p is None else Rc @ p.R, None if p is None else Rc @ p.t + tc)
        dused = {p.key: p for p in L.distractors}
        for k, key in enumerate(self.bank_keys):
            p = dused.get(k)
            self._pose_mesh(key, None if p is None else Rc @ p.R, None if p is None else Rc @ p.t + tc)
        if L.use_floor:
            self._pose_mesh("floor", Rc, tc)
        else:
            self._pose_mesh("floor", None, None)
        self.params.update()

    def set_appearance(self, L: Layout) -> None:
        """Materials, floor texture, environment and lights of ``L`` (all of them are set, so
        nothing of a previous layout survives: the scene is a function of ``L`` alone)."""
        mi = self.mi
        if L.floor_tex is None or L.env_tex is None:
            raise ValueError("set_appearance needs a layout with its environment drawn "
                             "(SceneSampler.environment)")
        Rc, tc = L.R_cw, L.t_cw
        default = Placed(-1, np.eye(3), np.zeros(3), np.zeros(3), 0.0, color=np.full(3, 0.5))
        used = {p.key: p for p in L.targets}
        for oid, key in self.obj_keys.items():
            self._set_material(key, used.get(oid, default), color=False)
        dused = {p.key: p for p in L.distractors}
        for k, key in enumerate(self.bank_keys):
            self._set_material(key, dused.get(k, default), color=True)
        self.params["floor.bsdf.base_color.data"] = mi.TensorXf(L.floor_tex)
        self.params["floor.bsdf.roughness.value"] = self._f(L.floor_roughness)
        self.params["floor.bsdf.specular"] = self._f(0.5)
        self.params["floor.bsdf.metallic.value"] = self._f(0.0)
        self.params["env.data"] = mi.TensorXf(L.env_tex)
        self.params["env.scale"] = self._f(L.env_scale)
        M = np.eye(4)
        M[:3, :3] = Rc
        self.params["env.to_world"] = self._op(mi.AffineTransform4f((M @ _ENV_Y_UP_TO_Z_UP).tolist()))
        for k in range(self.max_lights):
            if k < len(L.lights):
                pos, inten = L.lights[k]
                pc = Rc @ pos + tc
                self.params[f"light_{k}.position"] = self._v(mi.Point3f, pc)
                self.params[f"light_{k}.intensity.value"] = self._v(mi.Color3f, inten)
            else:
                self.params[f"light_{k}.position"] = self._v(mi.Point3f, _PARKED)
                self.params[f"light_{k}.intensity.value"] = self._v(mi.Color3f, np.zeros(3))
        self.params.update()

    def set_layout(self, L: Layout) -> None:
        """:meth:`set_geometry` and :meth:`set_appearance`."""
        self.set_geometry(L)
        self.set_appearance(L)

    def render_linear(self, seed: int, spp: int | None = None) -> np.ndarray:
        """Path-traced linear RGB (H, W, 3) float32 of the current layout."""
        img = self.mi.render(self.scene, seed=int(seed) & 0xFFFFFFFF,
                             spp=int(spp or self.rcfg.spp))
        return np.array(img, dtype=np.float32)[..., :3]

    _SRGB_LUT = np.round(_linear_to_srgb((np.arange(4096) + 0.5) / 4096.0) * 255.0).astype(np.uint8)

    @staticmethod
    def exposure_gain(linear: np.ndarray, target: float) -> float:
        """Auto-exposure gain of a linear image (.., 3): its 95th luminance percentile ->
        ``target``, clamped to [1/8, 8]."""
        flat = (linear @ np.array([0.2126, 0.7152, 0.0722], np.float32)).ravel()
        k = int(0.95 * (flat.size - 1))
        p95 = float(np.partition(flat, k)[k]) if flat.size else 1.0
        return float(np.clip(target / max(p95, 1e-6), 0.125, 8.0))

    @staticmethod
    def encode(linear: np.ndarray, gain: float) -> np.ndarray:
        """``gain * linear`` in sRGB (a 12-bit lookup table) -> uint8, same shape."""
        idx = np.clip(linear * np.float32(gain * 4096.0), 0, 4095).astype(np.int32)
        return MitsubaScene._SRGB_LUT[idx]

    @staticmethod
    def expose(linear: np.ndarray, target: float) -> np.ndarray:
        """Auto exposure (:meth:`exposure_gain` of every second pixel) and sRGB encoding
        (:meth:`encode`) -> uint8 (H, W, 3)."""
        return MitsubaScene.encode(linear, MitsubaScene.exposure_gain(linear[::2, ::2], target))

    def raycast(self) -> tuple[np.ndarray, np.ndarray]:
        """Pixel-centre ray cast of the current geometry: (depth (H, W) float64 camera z in metres
        of the closest surface, 0 where the ray meets nothing; hit (H, W) int64 Dr.Jit registry
        id of the hit instance / floor (values of :attr:`shape_of`), -1 for none)."""
        t, idx = self.cast(self._rays)
        t, idx = t.reshape(self.H, self.W), idx.reshape(self.H, self.W)
        return np.where(idx >= 0, t * self._zper, 0.0), idx

    def cast(self, rays) -> tuple[np.ndarray, np.ndarray]:
        """Closest hits of ``rays`` (``mi.Ray3f``, N lanes) in the current geometry: (ray
        parameter (N,) float64, Dr.Jit registry id (N,) int64 of the hit instance / floor (values
        of :attr:`shape_of`), -1 and an undefined parameter for none)."""
        dr, mi = self.dr, self.mi
        pi = self.scene.ray_intersect_preliminary(rays)
        # instanced meshes are identified by their instance, the floor by its shape
        inst = dr.reinterpret_array(mi.UInt32, pi.instance)
        ids = dr.select(inst != 0, inst, dr.reinterpret_array(mi.UInt32, pi.shape))
        t = np.array(pi.t, dtype=np.float64)
        idx = np.array(ids, dtype=np.int64)
        valid = np.isfinite(t) & (t < 1e4) & (idx > 0)
        return t, np.where(valid, idx, -1)

