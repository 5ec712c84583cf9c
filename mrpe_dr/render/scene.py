"""Mitsuba meshes and scenes built from in-memory trimesh meshes (no temporary files).

A :func:`mitsuba_mesh` is an ``mi.Mesh`` created with its vertex and face counts and filled through
``mi.traverse`` (``vertex_positions`` / ``faces`` buffers); an optional 4x4 ``to_world`` (object ->
world, e.g. an object pose) is applied to the vertices, as Mitsuba's own mesh loaders do (a mesh
stores world-space vertices). Units are the caller's (metres in the package). Vertex normals are
not set (flat shading), which is what the geometric AOVs need; pass ``with_normals=True`` to give
the path tracer smooth normals from trimesh.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from . import ensure_variant

ensure_variant()

import mitsuba as mi  # noqa: E402

__all__ = ["mitsuba_mesh", "object_scene_dict", "build_scene"]


def _as_matrix(to_world) -> np.ndarray | None:
    if to_world is None:
        return None
    if isinstance(to_world, (mi.ScalarTransform4f,)):
        return np.array(to_world.matrix, dtype=np.float64)
    M = np.asarray(to_world, dtype=np.float64)
    if M.shape != (4, 4):
        raise ValueError(f"to_world must be a 4x4 matrix, got shape {M.shape}")
    return M


def mitsuba_mesh(mesh, name: str = "mesh", to_world=None, bsdf: dict | mi.BSDF | None = None,
                 with_normals: bool = False) -> mi.Mesh:
    """``mi.Mesh`` holding the triangles of a ``trimesh.Trimesh``.

    Args:
        mesh: trimesh mesh (triangles; metres in the package) or ``(vertices (V,3), faces (F,3))``.
        name: Mitsuba mesh name.
        to_world: optional (4, 4) object-to-world matrix (or ``mi.ScalarTransform4f``) applied to
            the vertices.
        bsdf: optional BSDF (dict for ``mi.load_dict`` or instance); Mitsuba's default otherwise.
        with_normals: also store trimesh's vertex normals (smooth shading).
    """
    if isinstance(mesh, tuple):
        verts, faces = mesh
        normals = None
    else:
        verts, faces = mesh.vertices, mesh.faces
        normals = mesh.vertex_normals if with_normals else None
    verts = np.asarray(verts, dtype=np.float64)
    faces = np.asarray(faces)
    if verts.ndim != 2 or verts.shape[1] != 3 or faces.ndim != 2 or faces.shape[1] != 3:
        raise ValueError("mesh needs (V, 3) vertices and (F, 3) triangle faces")
    if len(faces) == 0:
        raise ValueError(f"mesh {name!r} has no faces")
    if faces.min() < 0 or faces.max() >= len(verts):
        raise ValueError(f"mesh {name!r} has face indices outside [0, {len(verts)})")
    M = _as_matrix(to_world)
    if M is not None:
        verts = verts @ M[:3, :3].T + M[:3, 3]
        if normals is not None:
            normals = np.asarray(normals) @ np.linalg.inv(M[:3, :3])
    props = mi.Properties()
    if bsdf is not None:
        props["bsdf"] = mi.load_dict(bsdf) if isinstance(bsdf, dict) else bsdf
    m = mi.Mesh(name, len(verts), len(faces), props=props,
                has_vertex_normals=normals is not None, has_vertex_texcoords=False)
    params = mi.traverse(m)
    params["vertex_positions"] = mi.Float(np.ascontiguousarray(verts, dtype=np.float32).ravel())
    params["faces"] = mi.UInt32(np.ascontiguousarray(faces, dtype=np.uint32).ravel())
    if normals is not None:
        n = np.asarray(normals, dtype=np.float64)
        n = n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
        params["vertex_normals"] = mi.Float(np.ascontiguousarray(n, dtype=np.float32).ravel())
    params.update()
    return m


def object_scene_dict(objects: Mapping[str, object], sensor: dict | None = None,
                      integrator: dict | None = None, extra: Mapping[str, object] | None = None) -> dict:
    """Scene dict for ``mi.load_dict``: ``objects`` maps a shape id to a trimesh mesh, a
    ``(mesh, to_world)`` pair or a ready ``mi.Mesh``; ``extra`` adds any other entries (emitters,
    other shapes). Shape ids are the keys (the ``target`` of our ``mrpe_aov`` integrator)."""
    d: dict = {"type": "scene"}
    if integrator is not None:
        d["integrator"] = integrator
    if sensor is not None:
        d["sensor"] = sensor
    for key, obj in objects.items():
        if key in ("type", "integrator", "sensor"):
            raise ValueError(f"reserved scene key {key!r} used as an object id")
        if isinstance(obj, mi.Mesh):
            d[key] = obj
        elif isinstance(obj, tuple) and len(obj) == 2 and not isinstance(obj[0], np.ndarray):
            d[key] = mitsuba_mesh(obj[0], name=key, to_world=obj[1])
        else:
            d[key] = mitsuba_mesh(obj, name=key)
    for key, val in (extra or {}).items():
        if key in d:
            raise ValueError(f"duplicate scene key {key!r}")
        d[key] = val
    return d


def build_scene(objects: Mapping[str, object], sensor: dict | None = None,
                integrator: dict | None = None, extra: Mapping[str, object] | None = None) -> mi.Scene:
    """``mi.Scene`` from :func:`object_scene_dict` (shape ids = the keys of ``objects``)."""
    return mi.load_dict(object_scene_dict(objects, sensor, integrator, extra))

