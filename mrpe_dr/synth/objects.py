"""The meshes of a synthetic scene: the target objects (:class:`SynthObject`; from the procedural
library, the YCB-V meshes or a BOP models folder, also exported as the dataset's BOP ``models/``),
the distractor primitives and the floor."""

from __future__ import annotations

import math
import os
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import cv2
import numpy as np
import trimesh

from mrpe_dr.data import bop
from mrpe_dr.fsio import atomic_copy

from .appearance import _srgb_to_linear
from .config import SynthConfig, SynthError


# ----------------------------------------------------------------------------------------------
# objects
# ----------------------------------------------------------------------------------------------

@dataclass
class SynthObject:
    """One target object as the renderers need it (metres, object frame)."""

    obj_id: int
    name: str
    mesh: trimesh.Trimesh
    colors: np.ndarray | None = None
    """(N, 3) float32 linear albedo per vertex (None: texture or grey)"""
    uv: np.ndarray | None = None
    """(N, 2) texture coordinates (Mitsuba convention: v = 0 is the top row of the texture)"""
    texture: np.ndarray | None = None
    """(H, W, 3) float32 linear texture"""
    smooth: bool = True
    """smooth shading (vertex normals) or flat"""
    center: np.ndarray = field(default_factory=lambda: np.zeros(3))
    """bounding-sphere centre (bbox centre, object frame)"""
    radius: float = 0.0
    """bounding-sphere radius"""
    hull: np.ndarray | None = None
    """(M, 3) convex-hull vertices (lowest-point computations)"""
    stable: tuple[np.ndarray, np.ndarray] | None = None
    """(transforms (P, 4, 4), probabilities (P,)) of resting poses on z = 0, if computed"""


def _albedo(c: np.ndarray) -> np.ndarray:
    """sRGB uint8/float colours -> linear albedo clipped to [0.02, 0.9] (no perfect black/white)."""
    c = np.asarray(c)
    c = c[:, :3].astype(np.float64) / (255.0 if c.dtype == np.uint8 or c.max() > 1.0 else 1.0)
    return np.clip(_srgb_to_linear(c), 0.02, 0.9).astype(np.float32)


def _is_smooth(mesh: trimesh.Trimesh) -> bool:
    """Flat shading for meshes with sharp edges that share vertices (a box of 8 vertices)."""
    try:
        fn = mesh.face_normals
        vn = mesh.vertex_normals
        dev = np.einsum("fi,fki->fk", fn, vn[mesh.faces])  # cos between face and its vertices
        return float((dev < math.cos(math.radians(40))).mean()) < 0.02
    except Exception:  # pragma: no cover - degenerate meshes
        return True


def _prepare(obj_id: int, name: str, mesh: trimesh.Trimesh, texture: np.ndarray | None = None,
             uv: np.ndarray | None = None, colors: np.ndarray | None = None) -> SynthObject:
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise SynthError(f"object {obj_id} ({name}): expected a triangle mesh with faces")
    if colors is None and texture is None:
        vis = mesh.visual
        if getattr(vis, "kind", None) == "texture" and getattr(vis, "uv", None) is not None \
                and getattr(getattr(vis, "material", None), "image", None) is not None:
            img = np.asarray(vis.material.image.convert("RGB"))
            texture = _srgb_to_linear(img / 255.0).astype(np.float32)
            uv = np.asarray(vis.uv, np.float64)
        elif getattr(vis, "kind", None) in ("vertex", "face"):  # face colours -> per vertex
            colors = _albedo(np.asarray(vis.vertex_colors))
    if texture is not None:
        if uv is None or len(uv) != len(mesh.vertices):
            raise SynthError(f"object {obj_id} ({name}): a texture needs one uv per vertex")
        uv = np.stack([uv[:, 0], 1.0 - uv[:, 1]], 1)  # OBJ/PLY v = 0 at the bottom -> Mitsuba top
        uv = np.mod(uv, 1.0) if (uv.min() < 0 or uv.max() > 1) else uv
    if colors is None and texture is None:
        colors = np.full((len(mesh.vertices), 3), 0.45, np.float32)
    v = np.asarray(mesh.vertices, np.float64)
    lo, hi = v.min(0), v.max(0)
    center = 0.5 * (lo + hi)
    radius = float(np.linalg.norm(v - center, axis=1).max())
    try:
        hull = np.asarray(mesh.convex_hull.vertices, np.float64)
    except Exception:  # scipy missing or a degenerate hull: the lowest vertex is the same
        hull = v
    stable = None
    try:
        T, p = trimesh.poses.compute_stable_poses(mesh, sigma=0.0, n_samples=1)
        if len(T):
            keep = p > 1e-3
            T, p = np.asarray(T)[keep], np.asarray(p)[keep]
            stable = (T, p / p.sum()) if len(T) else None
    except Exception:  # scipy not installed: resting objects use random orientations
        stable = None
    return SynthObject(obj_id, name, mesh, colors, uv, texture, _is_smooth(mesh), center, radius,
                       hull, stable)


def _read_models_dir(folder: Path) -> dict[int, tuple[str, trimesh.Trimesh, np.ndarray | None,
                                                      np.ndarray | None, np.ndarray | None]]:
    info_path = folder / "models_info.json"
    infos = bop.load_models_info(info_path)  # BopError names the file
    out = {}
    for oid in infos:
        path = folder / f"obj_{oid:06d}.ply"
        ply = bop.read_ply(path)
        if len(ply["faces"]) == 0:
            raise SynthError(f"{path}: the model has no faces (a mesh is needed to render it)")
        mesh = trimesh.Trimesh(ply["pts"], ply["faces"], process=False)
        tex, uv, col = None, None, None
        if ply["texture_file"] and ply["texcoords"] is not None:
            tpath = folder / ply["texture_file"]
            img = cv2.imread(str(tpath), cv2.IMREAD_COLOR)
            if img is None:
                raise SynthError(f"{path}: texture file {tpath} cannot be read")
            tex = _srgb_to_linear(cv2.cvtColor(img, cv2.COLOR_BGR2RGB) / 255.0).astype(np.float32)
            uv = ply["texcoords"]
        elif ply["colors"] is not None:
            col = _albedo(ply["colors"])
        out[oid] = (f"obj_{oid:06d}", mesh, tex, uv, col)
    return out


def load_objects(cfg: SynthConfig, dataset_root: str | os.PathLike | None = None
                 ) -> dict[int, SynthObject]:
    """The target objects of ``cfg.objects``; with ``dataset_root`` also writes the BOP models
    folder ``<dataset_root>/models`` (``obj_XXXXXX.ply`` in mm + ``models_info.json``)."""
    models_out = None if dataset_root is None else Path(bop.models_dir(dataset_root))
    src = cfg.objects
    raw: dict[int, tuple] = {}
    export: Callable[[], None] | None = None
    if src == "procedural":
        from mrpe_dr.synth.procedural import export_models, procedural_objects

        objs = procedural_objects(cfg.objects_seed)
        objs = _subset(objs, cfg.obj_ids, src)
        raw = {oid: (o.name, o.mesh, None, None, None) for oid, o in objs.items()}
        if models_out is not None:
            export = lambda: export_models(objs, dataset_root)  # noqa: E731
    elif src == "ycbv":
        from mrpe_dr.synth import mesh_import

        folder = Path(cfg.ycbv_dir)
        if not folder.is_dir():
            raise SynthError(f"key 'ycbv_dir': {folder} is not a folder (objects: ycbv needs the "
                             f"YCB-V meshes)")
        specs = mesh_import.ycbv_specs(folder)
        if cfg.obj_ids:
            missing = sorted(set(cfg.obj_ids) - {int(s.obj_id) for s in specs})
            if missing:
                raise SynthError(f"key 'obj_ids': {missing} are not YCB-V objects of {folder}")
            specs = [s for s in specs if int(s.obj_id) in set(cfg.obj_ids)]
        raw = {int(s.obj_id): (Path(s.path).parent.name, mesh_import.load_mesh(s), None, None, None)
               for s in specs}
        if models_out is not None:
            export = lambda: mesh_import.import_meshes(specs, dataset_root)  # noqa: E731
    else:
        folder = Path(src[len("models_dir:"):].strip())
        if not folder.is_dir():
            raise SynthError(f"key 'objects': {folder} is not a folder (objects: models_dir:PATH "
                             f"expects a BOP models folder with models_info.json)")
        raw = _subset(_read_models_dir(folder), cfg.obj_ids, src)

        def export() -> None:
            out = Path(models_out)
            if out.resolve() == folder.resolve():
                return
            out.mkdir(parents=True, exist_ok=True)
            infos = bop.load_models_info(folder / "models_info.json")
            for oid in raw:
                ply = folder / f"obj_{oid:06d}.ply"
                atomic_copy(ply, out / ply.name)
                tf = bop.read_ply(ply)["texture_file"]
                if tf and (folder / tf).is_file():
                    atomic_copy(folder / tf, out / Path(tf).name)
            bop.save_models_info(out / "models_info.json", {k: infos[k] for k in raw})
    if not raw:
        raise SynthError(f"key 'objects': {src} gave no objects")
    out = {int(oid): _prepare(int(oid), name, mesh, tex, uv, col)
           for oid, (name, mesh, tex, uv, col) in sorted(raw.items())}
    if export is not None and models_out is not None:
        export()
    return out


def _check_source(cfg: SynthConfig) -> None:
    """Fail early (naming the key) when the object source folder is missing."""
    if cfg.objects == "ycbv" and not Path(cfg.ycbv_dir).is_dir():
        raise SynthError(f"key 'ycbv_dir': {cfg.ycbv_dir} is not a folder (objects: ycbv needs the "
                         f"YCB-V meshes)")
    if cfg.objects.startswith("models_dir:"):
        folder = Path(cfg.objects[len("models_dir:"):].strip())
        if not (folder / "models_info.json").is_file():
            raise SynthError(f"key 'objects': {folder} is not a folder with models_info.json "
                             f"(objects: models_dir:PATH expects a BOP models folder)")


def _subset(objs: dict, ids: list[int], src: str) -> dict:
    if not ids:
        return dict(objs)
    missing = sorted(set(ids) - set(objs))
    if missing:
        raise SynthError(f"key 'obj_ids': {missing} not among the objects of {src} "
                         f"({sorted(objs)})")
    return {k: objs[k] for k in sorted(set(ids))}


# ----------------------------------------------------------------------------------------------
# distractors, floor
# ----------------------------------------------------------------------------------------------

def make_distractor_bank(seed: int, n: int, size_range_m: tuple[float, float]
                         ) -> list[trimesh.Trimesh]:
    """``n`` random primitives (box, sphere, cylinder, cone, capsule, torus) with sizes (largest
    extent) in ``size_range_m`` metres, drawn from ``seed``; centred at their bbox centre."""
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), zlib.crc32(b"distractors")]))
    bank = []
    for _ in range(n):
        kind = rng.choice(["box", "sphere", "cylinder", "cone", "capsule", "torus"])
        s = rng.uniform(*size_range_m)
        a = rng.uniform(0.3, 1.0, 3)
        a = a / a.max() * s
        if kind == "box":
            m = trimesh.creation.box(extents=a)
        elif kind == "sphere":
            m = trimesh.creation.icosphere(subdivisions=2, radius=0.5 * s)
            m.apply_scale([1.0, a[1] / s * 0.5 + 0.5, a[2] / s * 0.5 + 0.5])
        elif kind == "cylinder":
            m = trimesh.creation.cylinder(radius=0.5 * a[0], height=a[2], sections=24)
        elif kind == "cone":
            m = trimesh.creation.cone(radius=0.5 * a[0], height=a[2], sections=24)
        elif kind == "capsule":
            m = trimesh.creation.capsule(height=max(a[2] - a[0], 1e-3), radius=0.5 * a[0],
                                         count=[12, 12])
        else:
            R = 0.5 * s
            m = trimesh.creation.torus(major_radius=R * 0.7, minor_radius=R * rng.uniform(0.12, 0.3),
                                       major_sections=24, minor_sections=12)
        v = np.asarray(m.vertices)
        m.apply_translation(-0.5 * (v.min(0) + v.max(0)))
        bank.append(trimesh.Trimesh(m.vertices, m.faces, process=False))
    return bank


def floor_mesh(size: float) -> trimesh.Trimesh:
    """The floor: a size x size square at z = 0 (world frame), normal +z, 2 triangles."""
    h = 0.5 * size
    v = np.array([[-h, -h, 0.0], [h, -h, 0.0], [h, h, 0.0], [-h, h, 0.0]])
    return trimesh.Trimesh(v, np.array([[0, 1, 2], [0, 2, 3]]), process=False)

