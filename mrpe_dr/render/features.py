"""Batched feature renderer: normalized object coordinates, amodal / modal masks and depth of B
views in one Dr.Jit kernel (the hot loop of training and inference, and dataset masks / depths).

Conventions (:mod:`mrpe_dr.geometry.mitsuba_camera`): pose ``x_cam = R x_obj + t`` (OpenCV
camera, metres); pixel ``(u, v)`` of view ``b`` is the ray ``d = K_b^-1 (u + 0.5, v + 0.5, 1)`` in
the camera frame (full pinhole K: fx != fy, skew, any principal point); depth is camera z (not ray
length), 0 on background; coordinates are ``p_n = (p - c) / s`` with the object's bbox centre
``c`` and half its largest bbox extent ``s`` (:attr:`FeatureRenderer.norm_params`), 0 on
background.

How B views of several objects are traced at once, without recompiling:

* One Mitsuba scene holds every mesh, each in its own object frame shifted by an *offset* that puts
  the objects' bounding spheres (centre ``c``, radius ``r``) on a cubic grid of spacing
  ``2.1 r_max``, so their (padded) bounding boxes, each within ``c +- r`` per axis, are disjoint.
* Lane ``i`` of the kernel is pixel ``i % HW`` of view ``i // HW`` (H, W are kernel constants, so a
  new resolution compiles one new kernel; B is only the launch size). Each lane gathers its view's
  camera and object from one evaluated per-view buffer (so poses, K and object ids are data, not
  literals baked into the kernel), maps its ray into the object frame (``o = -R^T t``,
  ``d = R^T K^-1 (u + 0.5, v + 0.5, 1)``), clips it to the object's bounding box (slab test; the
  segment then lies in that box, so it can only meet that object) and shifts it by the object's
  offset. All B*H*W rays go to one
  ``scene.ray_intersect_preliminary`` call.
* ``d`` has camera z = 1, so the hit parameter is the depth: ``z = t_hit``; the object point is
  ``p = o + t_hit d`` (object frame), normalized with that object's ``(c, s)``.
* Occluders (other objects at their own poses): a symbolic loop over each view's occluder slots
  inside the same kernel casts the pixel's ray in each occluder's frame (clipped to its box and
  to the target's hit distance) through ``scene.ray_test``; ``mask_visib = mask and not occluded``.
  The occluder buffer is data too, so the number of occluders does not change the kernel.
* Outputs are scattered (each element exactly once: a permutation, so the scatters fuse into the
  kernel) into one channel-first buffer (B, 6, H, W) evaluated by one ``dr.eval`` and handed to
  torch without a copy (``.torch()``).
* Lanes are ordered in 4x4 pixel tiles (when 4 divides H and W), so each 16-wide SIMD packet of
  rays handed to Embree is a compact pixel block.

A single-view differentiable path (:meth:`FeatureRenderer.render_coords_ad`) recomputes the hit
from the hit triangle's plane in Dr.Jit AD, so that gradients of the coordinates w.r.t. the pose
can be checked against finite differences.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Mapping, Sequence

import numpy as np
import torch

from . import ensure_variant

__all__ = ["FeatureRenderer", "CHANNELS"]

#: Channel layout of the packed output buffer.
CHANNELS = {"coords": (0, 3), "mask": (3, 4), "mask_visib": (4, 5), "depth": (5, 6)}
_NC = 6

#: Layout of the per-view record (float32, ``_VIEW_STRIDE`` floats per view): field -> (start,
#: stop). ``Q``, ``o`` in the object frame; box and ``c`` of the view's object (its row).
_VIEW_FIELDS = {
    "Q": (0, 9),  # R^T K^-1, row-major: ray direction of pixel (x, y) is Q (x, y, 1)
    "o": (9, 12),  # -R^T t: the camera centre
    "lo": (12, 15),  # box lo (padded bbox)
    "hi": (15, 18),  # box hi
    "offset": (18, 21),  # object frame -> scene
    "c": (21, 24),  # normalization centre
    "inv_s": (24, 25),  # 1 / s
    "kz": (25, 28),  # third row of K^-1: camera z per unit of ray parameter is kz . (x, y, 1)
    "n_occ": (28, 29),  # number of occluders of the view
}
_VIEW_STRIDE = 32  # 29 used, padded
#: Layout of the per-occluder record (float32, ``_OCC_STRIDE`` floats per slot), as above for
#: occluder j at (R_j, t_j): Q_j = R_j^T K^-1, o_j = -R_j^T t_j, its object's box and offset.
_OCC_FIELDS = {"Q": (0, 9), "o": (9, 12), "lo": (12, 15), "hi": (15, 18), "offset": (18, 21)}
_OCC_STRIDE = 21


def _put(record: np.ndarray, fields: Mapping, name: str, value) -> None:
    """Write ``value`` into field ``name`` of ``record`` (..., stride): the last axis is the
    record; ``value`` is reshaped to (..., stop - start)."""
    a, b = fields[name]
    record[..., a:b] = np.reshape(value, (*record.shape[:-1], b - a))


def _as_array(x, tail: tuple[int, ...], name: str) -> np.ndarray:
    """float64 numpy copy of a torch tensor / array-like with trailing shape ``tail``."""
    if isinstance(x, torch.Tensor):
        x = x.detach().to("cpu", torch.float64).numpy()
    a = np.asarray(x, dtype=np.float64)
    if a.ndim < len(tail) or a.shape[a.ndim - len(tail):] != tail:
        raise ValueError(f"{name} must have shape (..., {', '.join(map(str, tail))}), got {a.shape}")
    if not np.isfinite(a).all():
        raise ValueError(f"{name} has non-finite values")
    return a


def _rotation_check(R: np.ndarray, name: str) -> None:
    err = np.abs(R @ np.swapaxes(R, -1, -2) - np.eye(3)).max(initial=0.0)
    if not err < 1e-3:
        raise ValueError(f"{name} is not a rotation matrix (|R R^T - I| = {float(err):.2e})")


def _inverse3(K: np.ndarray) -> np.ndarray:
    """Inverse of (B, 3, 3) matrices (float64); ValueError for a singular one."""
    det = np.linalg.det(K)
    if not (np.abs(det) > 1e-12 * np.abs(K).max(axis=(-1, -2)) ** 3).all():
        raise ValueError("K is singular")
    return np.linalg.inv(K)


class FeatureRenderer:
    """Renders coords / mask / mask_visib / depth of many views of many objects at once.

    Args:
        meshes: ``{obj_id: trimesh.Trimesh}`` in metres (object frames).
        variant: Mitsuba variant (``llvm_ad_rgb`` default, ``cuda_ad_rgb``); must match the
            process's active variant if one is set (see :func:`mrpe_dr.render.set_variant`).
        coherent: pass Embree's coherent-ray hint (primary rays are coherent).
        tile: (tw, th) pixel block traced by consecutive lanes (row-major when it does not divide
            the image); (1, 1) is plain row-major order.
    """

    def __init__(self, meshes: Mapping[int, object], variant: str = "llvm_ad_rgb",
                 coherent: bool = True, tile: tuple[int, int] = (4, 4)):
        ensure_variant(variant)
        import drjit as dr
        import mitsuba as mi

        from mrpe_dr.geometry.encoding import normalization_params

        from .scene import mitsuba_mesh

        self._dr, self._mi = dr, mi
        if not meshes:
            raise ValueError("FeatureRenderer needs at least one mesh")
        self.variant = variant
        self.coherent = bool(coherent)
        self.tile = (int(tile[0]), int(tile[1]))
        self.obj_ids: list[int] = [int(k) for k in meshes]
        self._index = {oid: i for i, oid in enumerate(self.obj_ids)}
        self.norm_params: dict[int, tuple[np.ndarray, float]] = {}
        n = len(self.obj_ids)
        centers = np.zeros((n, 3))
        radii = np.zeros(n)
        inv_s = np.zeros(n)
        box_lo, box_hi = np.zeros((n, 3)), np.zeros((n, 3))
        verts_list, faces_list = [], []
        for i, oid in enumerate(self.obj_ids):
            m = meshes[oid]
            v = np.asarray(m.vertices, dtype=np.float64)
            f = np.asarray(m.faces, dtype=np.int64)
            c, s = normalization_params(v)
            self.norm_params[oid] = (np.asarray(c, dtype=np.float64), float(s))
            centers[i] = c
            # rays are clipped to the object's bbox, padded so that the clip never cuts a
            # triangle of the object; the bounding sphere (around the bbox centre) sets the cells
            pad = 1e-4 * float(np.ptp(v, axis=0).max()) + 1e-6
            box_lo[i], box_hi[i] = v.min(0) - pad, v.max(0) + pad
            radii[i] = np.linalg.norm(v - c, axis=1).max() * (1.0 + 1e-3) + 2 * pad
            inv_s[i] = 1.0 / s
            verts_list.append(v)
            faces_list.append(f)
        # disjoint cells: a cubic grid of cell size 2.1 r_max, centred on the origin, so the bboxes
        # (inside the spheres) of different objects are far apart
        r_max = float(radii.max())
        side = max(1, math.ceil(round(n ** (1.0 / 3.0), 9)))
        cell = 2.1 * r_max
        grid = np.array([(i % side, (i // side) % side, i // (side * side)) for i in range(n)],
                        dtype=np.float64)
        grid -= 0.5 * (side - 1)
        placed = grid * cell  # sphere centres in the scene
        self._offsets = placed - centers  # object frame -> scene
        self._centers, self._radii, self._inv_s = centers, radii, inv_s
        self._box_lo, self._box_hi = box_lo, box_hi
        shapes = {}
        for i, oid in enumerate(self.obj_ids):
            M = np.eye(4)
            M[:3, 3] = self._offsets[i]
            shapes[f"obj_{oid}"] = mitsuba_mesh((verts_list[i], faces_list[i]), name=f"obj_{oid}",
                                                to_world=M)
        self.scene = mi.load_dict({"type": "scene", **shapes})
        # object-frame triangles for the differentiable path (float32 Dr.Jit buffers)
        self._tri_verts = {oid: mi.Float(np.ascontiguousarray(verts_list[i], np.float32).ravel())
                           for i, oid in enumerate(self.obj_ids)}
        self._tri_faces = {oid: mi.UInt32(np.ascontiguousarray(faces_list[i], np.uint32).ravel())
                           for i, oid in enumerate(self.obj_ids)}

    # -- inputs ----------------------------------------------------------------------------------
    def _object_rows(self, obj_ids: Sequence[int]) -> np.ndarray:
        try:
            return np.array([self._index[int(o)] for o in obj_ids], dtype=np.int64)
        except KeyError as e:
            raise KeyError(f"unknown obj_id {e.args[0]}; the renderer has {self.obj_ids}") from None

    def _view_buffer(self, rows: np.ndarray, R: np.ndarray, t: np.ndarray, Kinv: np.ndarray,
                     n_occ: np.ndarray) -> np.ndarray:
        B = len(rows)
        Rt = np.swapaxes(R, -1, -2)
        buf = np.zeros((B, _VIEW_STRIDE), dtype=np.float64)
        _put(buf, _VIEW_FIELDS, "Q", Rt @ Kinv)
        _put(buf, _VIEW_FIELDS, "o", -np.einsum("bij,bj->bi", Rt, t))
        _put(buf, _VIEW_FIELDS, "lo", self._box_lo[rows])
        _put(buf, _VIEW_FIELDS, "hi", self._box_hi[rows])
        _put(buf, _VIEW_FIELDS, "offset", self._offsets[rows])
        _put(buf, _VIEW_FIELDS, "c", self._centers[rows])
        _put(buf, _VIEW_FIELDS, "inv_s", self._inv_s[rows])
        _put(buf, _VIEW_FIELDS, "kz", Kinv[:, 2, :])
        _put(buf, _VIEW_FIELDS, "n_occ", n_occ)
        return buf.astype(np.float32).ravel()

    def _occluder_buffer(self, occluders, B: int, Kinv: np.ndarray):
        if occluders is None:
            return np.zeros(B), 0, None
        if len(occluders) != B:
            raise ValueError(f"occluders must be a list of length B={B}, got {len(occluders)}")
        n_occ = np.array([len(o) if o is not None else 0 for o in occluders], dtype=np.float64)
        J = int(n_occ.max()) if B else 0
        if J == 0:
            return n_occ, 0, None
        buf = np.zeros((B, J, _OCC_STRIDE), dtype=np.float64)
        for b, occ in enumerate(occluders):
            for j, (oid, Rj, tj) in enumerate(occ or ()):
                row = self._object_rows([oid])[0]
                Rj = _as_array(Rj, (3, 3), "occluder R").reshape(3, 3)
                tj = _as_array(tj, (3,), "occluder t").reshape(3)
                _rotation_check(Rj, "occluder R")
                rec = buf[b, j]
                _put(rec, _OCC_FIELDS, "Q", Rj.T @ Kinv[b])
                _put(rec, _OCC_FIELDS, "o", -(Rj.T @ tj))
                _put(rec, _OCC_FIELDS, "lo", self._box_lo[row])
                _put(rec, _OCC_FIELDS, "hi", self._box_hi[row])
                _put(rec, _OCC_FIELDS, "offset", self._offsets[row])
        return n_occ, J, buf.astype(np.float32).ravel()

    # -- the kernel ------------------------------------------------------------------------------
    def _box_clip(self, o, d, lo, hi):
        """Ray ``o + l d`` against the box [lo, hi] (slabs): (valid, l_near >= 0, l_far)."""
        dr = self._dr
        inv_d = dr.rcp(d)
        t1 = (lo - o) * inv_d
        t2 = (hi - o) * inv_d
        tmin, tmax = dr.minimum(t1, t2), dr.maximum(t1, t2)
        l_near = dr.maximum(dr.maximum(dr.maximum(tmin.x, tmin.y), tmin.z), 0.0)
        l_far = dr.minimum(dr.minimum(tmax.x, tmax.y), tmax.z)
        return l_far > l_near, l_near, l_far

    def _lane_pixels(self, n: int, height: int, width: int):
        """Lane -> (view, row-major pixel index, row, column). With a tile shape (tw, th) dividing
        the image, consecutive lanes cover tw x th tiles (a SIMD packet of rays is a compact
        pixel block, which Embree's packet traversal likes); H, W are kernel constants."""
        dr, mi = self._dr, self._mi
        HW = height * width
        idx = dr.arange(mi.UInt32, n)
        view = idx // HW  # division by a constant: multiply-shift
        j = idx - view * HW
        tw, th = self.tile
        if width % tw == 0 and height % th == 0 and tw * th > 1:
            tile = j // (tw * th)
            q = j - tile * (tw * th)
            ty = tile // (width // tw)
            tx = tile - ty * (width // tw)
            qy = q // tw
            row = ty * th + qy
            col = tx * tw + (q - qy * tw)
        else:
            row = j // width
            col = j - row * width
        return view, row * width + col, row, col

    def _gather(self, buf, base, fields: Mapping, name: str) -> list:
        """Lane-wise floats (``mi.Float`` each) of field ``name`` of the records of ``buf`` that
        start at ``base`` (``mi.UInt32``, one record per lane; layout ``fields``)."""
        dr, mi = self._dr, self._mi
        a, b = fields[name]
        return [dr.gather(mi.Float, buf, base + k) for k in range(a, b)]

    def _row_dot(self, q, x, y):
        """``q . (x, y, 1)`` lane-wise (``q``: 3 floats)."""
        dr = self._dr
        return dr.fma(q[0], x, dr.fma(q[1], y, q[2]))

    def _ray_dir(self, Q, x, y):
        """``Q (x, y, 1)`` with ``Q`` the 9 floats of a row-major 3x3 matrix: ``mi.Vector3f``."""
        return self._mi.Vector3f(*(self._row_dot(Q[3 * i:3 * i + 3], x, y) for i in range(3)))

    def _clipped_ray(self, o, d, off, ok, l_near, l_far):
        """The segment ``[l_near, l_far]`` of ``o + l d`` (object frame) shifted by ``off`` into the
        scene; inactive lanes get maxt = 0: Mitsuba's ray_test reports a negative maxt as a hit
        even for inactive lanes, so never hand it one."""
        dr, mi = self._dr, self._mi
        ray = mi.Ray3f(dr.fma(d, l_near, o + off), d)
        ray.maxt = dr.select(ok, l_far - l_near, 0.0)
        return ray

    def _trace_target(self, view_buf, view, x, y):
        """Each lane's ray against its view's object: ``(hit, lam, coords (mi.Vector3f,
        normalized), depth, n_occ)``, with ``lam`` the hit's parameter along ``d = Q (x, y, 1)``."""
        dr, mi = self._dr, self._mi
        field = functools.partial(self._gather, view_buf, view * _VIEW_STRIDE, _VIEW_FIELDS)
        d = self._ray_dir(field("Q"), x, y)
        o = mi.Point3f(*field("o"))
        lo = mi.Point3f(*field("lo"))
        hi = mi.Point3f(*field("hi"))
        off = mi.Vector3f(*field("offset"))
        c = mi.Point3f(*field("c"))
        (inv_s,) = field("inv_s")
        kz = self._row_dot(field("kz"), x, y)  # camera z per unit of ray parameter
        n_occ = mi.UInt32(*field("n_occ"))

        ok, l_near, l_far = self._box_clip(o, d, lo, hi)
        ray = self._clipped_ray(o, d, off, ok, l_near, l_far)
        pi = self.scene.ray_intersect_preliminary(ray, self.coherent, ok)
        hit = ok & pi.is_valid()
        lam = l_near + pi.t
        p = dr.fma(d, lam, o)
        coords = (p - c) * inv_s
        return hit, lam, coords, lam * kz, n_occ

    def _occluder_hit(self, occ_buf, base, x, y, lam_max):
        """Lane-wise ``mi.Bool``: the pixel's ray meets the occluder of the record at ``base``
        (in that occluder's frame, clipped to its box) before ``lam_max``."""
        dr, mi = self._dr, self._mi
        field = functools.partial(self._gather, occ_buf, base, _OCC_FIELDS)
        d = self._ray_dir(field("Q"), x, y)
        o = mi.Point3f(*field("o"))
        ok, l_near, l_far = self._box_clip(o, d, mi.Point3f(*field("lo")),
                                           mi.Point3f(*field("hi")))
        l_far = dr.minimum(l_far, lam_max)
        ok &= l_far > l_near
        ray = self._clipped_ray(o, d, mi.Vector3f(*field("offset")), ok, l_near, l_far)
        return ok & self.scene.ray_test(ray, ok)

    def _occlusion(self, occ_buf, stride_occ, view, x, y, hit, lam, n_occ):
        """Lane-wise ``mi.Bool``: the target's hit is hidden by one of its view's ``n_occ``
        occluders (a symbolic loop over the view's slots, all inside this kernel)."""
        dr, mi = self._dr, self._mi
        occluded = mi.Bool(False)
        if occ_buf is None:
            return occluded
        lam_max = lam * (1.0 - 1e-5)

        def cond(j, occluded):
            return hit & (j < n_occ) & ~occluded

        def body(j, occluded):
            base = (view * stride_occ + j) * _OCC_STRIDE
            return j + 1, occluded | self._occluder_hit(occ_buf, base, x, y, lam_max)

        _, occluded = dr.while_loop((mi.UInt32(0), occluded), cond, body,
                                    labels=("j", "occluded"), label="mrpe_occluders")
        return occluded

    def _pack(self, view, pix, hit, values: Mapping, n: int, HW: int):
        """One evaluated buffer (B, 6, H, W) (flat ``mi.Float`` of ``n * 6`` floats) laid out as
        :data:`CHANNELS`, ``values[name]`` the lane-wise floats of channel ``name``, 0 off the
        object. Every element is written exactly once: plain scatters declared as a permutation
        are fused into this kernel (without ReduceMode.Permute each dr.scatter to the same target
        would launch a kernel of its own) and need no memset."""
        dr, mi = self._dr, self._mi
        out = dr.empty(mi.Float, n * _NC)
        base = view * (_NC * HW) + pix
        zero = mi.Float(0.0)
        for name, (a, _) in CHANNELS.items():
            for k, val in enumerate(values[name]):
                dr.scatter(out, dr.select(hit, val, zero), base + (a + k) * HW,
                           mode=dr.ReduceMode.Permute)
        dr.eval(out)
        return out

    def _trace(self, view_buf, occ_buf, n_views: int, height: int, width: int, stride_occ):
        """All ``n_views * H * W`` lanes in one kernel: the (B, 6, H, W) output of :meth:`_pack`.
        ``view_buf``: the per-view records (:data:`_VIEW_FIELDS`); ``occ_buf``: (B, J) occluder
        records (:data:`_OCC_FIELDS`) or None; ``stride_occ``: J (opaque ``mi.UInt32``)."""
        dr, mi = self._dr, self._mi
        HW = height * width
        n = n_views * HW
        view, pix, row, col = self._lane_pixels(n, height, width)
        x = mi.Float(col) + 0.5
        y = mi.Float(row) + 0.5
        hit, lam, coords, depth, n_occ = self._trace_target(view_buf, view, x, y)
        occluded = self._occlusion(occ_buf, stride_occ, view, x, y, hit, lam, n_occ)
        visib = hit & ~occluded
        values = {"coords": (coords.x, coords.y, coords.z), "mask": (mi.Float(1.0),),
                  "mask_visib": (dr.select(visib, 1.0, mi.Float(0.0)),), "depth": (depth,)}
        return self._pack(view, pix, hit, values, n, HW)

    # -- public API ------------------------------------------------------------------------------
    def render(self, obj_ids, R, t, K, height: int, width: int,
               occluders=None) -> dict[str, torch.Tensor]:
        """Render B views.

        Args:
            obj_ids: (B,) object ids (keys of ``meshes``).
            R: (B, 3, 3), t: (B, 3) poses ``x_cam = R x_obj + t`` (metres).
            K: (B, 3, 3) or (3, 3) pinhole intrinsics of each view (image of height x width).
            occluders: optional list (len B) of lists of ``(obj_id, R, t)``: other objects of the
                scene of each view, at their own poses (they only affect ``mask_visib``).
        Returns:
            dict of float32 CPU (or CUDA, for ``cuda_ad_rgb``) tensors: ``coords`` (B, 3, H, W)
            normalized object coordinates (0 on background), ``mask`` (B, 1, H, W) amodal,
            ``mask_visib`` (B, 1, H, W) modal, ``depth`` (B, 1, H, W) camera z in metres (0 on
            background). They are views of one (B, 6, H, W) buffer owned by Dr.Jit (no copy).
        """
        dr, mi = self._dr, self._mi
        if int(height) != height or int(width) != width or height < 1 or width < 1:
            raise ValueError(f"height and width must be positive integers, got {height}x{width}")
        height, width = int(height), int(width)
        ids = (obj_ids.detach().cpu().numpy() if isinstance(obj_ids, torch.Tensor)
               else np.asarray(obj_ids)).reshape(-1)
        B = int(ids.size)
        R = _as_array(R, (3, 3), "R").reshape(-1, 3, 3)
        t = _as_array(t, (3,), "t").reshape(-1, 3)
        K = _as_array(K, (3, 3), "K")
        K = np.broadcast_to(K, (B, 3, 3)) if K.ndim == 2 else K.reshape(-1, 3, 3)
        if not (R.shape[0] == t.shape[0] == K.shape[0] == B):
            raise ValueError(f"obj_ids, R, t, K disagree on B: {B}, {R.shape[0]}, {t.shape[0]}, "
                             f"{K.shape[0]}")
        if B * height * width >= 2 ** 31 // _NC:
            raise ValueError("batch too large for one kernel (B*H*W*6 must be < 2^31)")
        if B == 0:
            z = torch.zeros(0, _NC, height, width)
            return {k: z[:, a:b] for k, (a, b) in CHANNELS.items()}
        _rotation_check(R, "R")
        rows = self._object_rows(ids.tolist())
        Kinv = _inverse3(K)
        n_occ, J, occ = self._occluder_buffer(occluders, B, Kinv)
        view_buf = mi.Float(self._view_buffer(rows, R, t, Kinv, n_occ))
        occ_buf = mi.Float(occ) if occ is not None else None
        stride = dr.opaque(mi.UInt32, max(J, 1))
        with dr.suspend_grad():
            out = self._trace(view_buf, occ_buf, B, height, width, stride)
        img = out.torch().reshape(B, _NC, height, width)
        return {k: img[:, a:b] for k, (a, b) in CHANNELS.items()}

    def render_coords_ad(self, obj_id: int, R, t, K, height: int, width: int):
        """Differentiable single-view coordinates in Dr.Jit (for gradient checks).

        Args:
            obj_id: object id; R (``mi.Matrix3f``), t (``mi.Vector3f``), K (``mi.Matrix3f``):
                Dr.Jit values, possibly with gradients enabled (``dr.enable_grad``).
        Returns:
            ``(coords mi.Vector3f, mask mi.Bool)`` per pixel (row-major, H*W lanes). The hit
            triangle is found without gradients; the hit point is recomputed differentiably as the
            intersection of the (differentiable) ray with that triangle's plane, so the
            gradients are exact away from silhouettes and triangle edges.
        """
        dr, mi = self._dr, self._mi
        row = self._index[int(obj_id)]
        c_np, s = self.norm_params[int(obj_id)]
        HW = height * width
        idx = dr.arange(mi.UInt32, HW)
        v = idx // width
        u = idx - v * width
        x = mi.Vector3f(mi.Float(u) + 0.5, mi.Float(v) + 0.5, 1.0)
        Rt = R.T
        d = Rt @ (dr.rcp(K) @ x)  # dr.rcp of a matrix is its inverse
        o = mi.Point3f(-(Rt @ t))
        c = mi.Point3f(*c_np.tolist())
        off = mi.Vector3f(*self._offsets[row].tolist())
        with dr.suspend_grad():
            ok, l_near, l_far = self._box_clip(dr.detach(o), dr.detach(d),
                                               mi.Point3f(*self._box_lo[row].tolist()),
                                               mi.Point3f(*self._box_hi[row].tolist()))
            ray = mi.Ray3f(dr.detach(o) + off + l_near * dr.detach(d), dr.detach(d))
            ray.maxt = dr.select(ok, l_far - l_near, 0.0)
            pi = self.scene.ray_intersect_preliminary(ray, self.coherent, ok)
            hit = ok & pi.is_valid()
            prim = dr.select(hit, pi.prim_index, 0)
            faces = self._tri_faces[int(obj_id)]
            verts = self._tri_verts[int(obj_id)]
            tri = [dr.gather(mi.UInt32, faces, prim * 3 + k) for k in range(3)]
            P = [mi.Point3f(dr.gather(mi.Float, verts, i * 3 + 0),
                            dr.gather(mi.Float, verts, i * 3 + 1),
                            dr.gather(mi.Float, verts, i * 3 + 2)) for i in tri]
            nrm = dr.cross(P[1] - P[0], P[2] - P[0])
        lam = dr.dot(nrm, P[0] - o) / dr.dot(nrm, d)
        p = o + lam * d
        coords = dr.select(hit, (p - c) / s, 0.0)
        return coords, hit
