"""Import meshes (obj / ply / glb / gltf / stl / off) into a BOP ``models/`` folder.

Conventions
    * A :class:`MeshSpec` names one file, its BOP ``obj_id``, the unit of its coordinates
      (``"m"``, ``"cm"`` or ``"mm"``, stated by the user; nothing is guessed) and its symmetries in
      **BOP models_info form** (each discrete one a 4x4, or 16 row-major numbers, with the
      translation in **mm**; each continuous one ``{"axis": [3], "offset": [3] mm}``), expressed in
      the object frame of the file. The frame is kept as it is (no re-centring), so ground-truth
      poses written for the file stay valid.
    * Output: ``<out_dir>/models/obj_XXXXXX.ply`` (mm, vertex normals, vertex colours) and
      ``models_info.json`` (diameter, bbox, symmetries;
      :func:`mrpe_dr.data.bop.compute_model_info`),
      written into a temporary folder and renamed into place (all or nothing).
    * Colours, in this order: a texture image is baked into per-vertex colours (bilinear lookup
      at each vertex's UV; OBJ ``map_Kd`` and PLY ``comment TextureFile`` images are read with
      OpenCV, so Pillow is not needed; glTF embedded images need Pillow, else a warning);
      else colours stored in the file (vertex or face colours); else ``MeshSpec.color``; else
      :data:`DEFAULT_COLOR`.
    * Vertex normals are the file's when it has them (trimesh keeps OBJ ``vn``), else
      area-weighted face normals.

YCB-Video
    :func:`ycbv_specs` lists the 21 YCB-V meshes of ``shared/data/ycbv_models`` (metres, BOP ycbv
    object frame) with plain colours for the 16 untextured ones and the symmetries of the five
    objects that YCB-V evaluates with ADD-S (:data:`YCBV_SYMMETRIES`). The BOP ycbv
    ``models_info.json`` was not available to us, so those symmetries were *measured on the meshes*
    with the helpers below: candidate rotations (180 and 90 degrees about the frame axes and the
    principal axes, through the surface's area centroid), refined by ICP against the surface
    (:func:`refine_symmetry`), kept when the mean surface distance of the transformed surface
    samples is below 1 % and the 95th percentile below 2.5 % of the diameter
    (:func:`symmetry_residual`, both ways). The result (fractions of the diameter:
    mean / p95 / max):

    - 13 ``024_bowl``: continuous about its axis, (0.0009, 0.0092, 1) through (-0.31, 0.48, 0) mm,
      0.53 degrees from ``z`` (0.11 / 0.34 / 0.82 %; the plain ``z`` axis through the origin also
      passes, with 0.34 / 0.92 / 1.6 %).
    - 16 ``036_wood_block`` (square cross-section): the dihedral group D4 about its long axis
      (~``z``) through its centre (-1.3, -0.9, -22.6) mm: 90/180/270 degrees about the long
      axis and the four 180-degree flips about the face normals and diagonals of the square
      (0.14-0.26 / <= 0.65 / <= 0.95 %). The D4 is built exactly from the refined 90-degree
      rotation and one refined flip.
    - 19 ``051_large_clamp`` and 20 ``052_extra_large_clamp``: 180 degrees about the long axis of
      the clamp (turning it over; 9.1 degrees from ``y`` resp. 6.8 degrees from ``x``):
      0.30 / 1.3 / 3.7 % and 0.22 / 1.0 / 3.2 %.
    - 21 ``061_foam_brick``: 180 degrees about ~``z`` (0.43 / 1.2 / 2.7 %); the flips about x and y
      fail (p95 ~ 5 %) on this scan.

    Object 18 ``040_large_marker`` is nearly a cylinder and BOP's ycbv ``models_info.json`` is
    reported to list a symmetry for it, but the PoseCNN / YCB-V ADD-S set (the five above) does
    not include it, so none is declared here; pass ``symmetries_continuous`` in its MeshSpec to
    change that.
"""

from __future__ import annotations

import dataclasses
import importlib.util
import math
import os
import re
import warnings
from pathlib import Path
from typing import Iterable, Mapping, Sequence

import numpy as np
import trimesh

__all__ = ["MeshSpec", "MeshImportError", "UNITS", "DEFAULT_COLOR", "YCBV_SYMMETRIES",
           "YCBV_COLORS", "load_mesh", "import_meshes", "ycbv_specs", "default_ycbv_root",
           "surface_distance", "symmetry_residual", "continuous_symmetry_residual",
           "refine_symmetry"]

UNITS: dict[str, float] = {"m": 1.0, "cm": 0.01, "mm": 0.001}   # metres per file unit
DEFAULT_COLOR = (180, 180, 180)
SUPPORTED = (".obj", ".ply", ".glb", ".gltf", ".stl", ".off")


class MeshImportError(ValueError):
    """Bad import input; the message names the file and the field."""


@dataclasses.dataclass(frozen=True)
class MeshSpec:
    """One mesh to import. ``units``: unit of the file's coordinates (``"m"``, ``"cm"``,
    ``"mm"``). Symmetries in BOP form in the file's frame (translations/offsets in **mm**).
    ``color``: RGB 0-255 used when the file has neither a texture image nor colours."""

    path: str | os.PathLike
    obj_id: int
    units: str
    symmetries_discrete: Sequence = ()
    symmetries_continuous: Sequence = ()
    color: Sequence[int] | None = None


# ----------------------------------------------------------------------------------------------
# loading
# ----------------------------------------------------------------------------------------------

def _fail(path, field: str, msg: str) -> MeshImportError:
    return MeshImportError(f"{os.fspath(path)}: field '{field}': {msg}")


def _check_spec(spec: MeshSpec, i: int) -> tuple[Path, float]:
    if not isinstance(spec, MeshSpec):
        raise MeshImportError(f"specs[{i}]: expected a MeshSpec, got {type(spec).__name__}")
    path = Path(spec.path)
    if isinstance(spec.obj_id, bool) or not isinstance(spec.obj_id, (int, np.integer)) \
            or spec.obj_id < 1:
        raise _fail(path, "obj_id", f"expected a positive int, got {spec.obj_id!r}")
    if not isinstance(spec.units, str) or spec.units not in UNITS:
        raise _fail(path, "units", f"unknown units {spec.units!r}; expected one of "
                                   f"{sorted(UNITS)}")
    if path.suffix.lower() not in SUPPORTED:
        raise _fail(path, "path", f"unsupported mesh format {path.suffix!r}; expected one of "
                                  f"{', '.join(SUPPORTED)}")
    if not path.is_file():
        raise _fail(path, "path", "mesh file not found")
    if spec.color is not None:
        c = np.asarray(spec.color)
        if c.shape != (3,) or not np.issubdtype(c.dtype, np.number) or c.min() < 0 \
                or c.max() > 255:
            raise _fail(path, "color", f"expected 3 numbers in [0, 255], got {spec.color!r}")
    _check_symmetries(spec, path)
    return path, UNITS[spec.units]


def _check_symmetries(spec: MeshSpec, path: Path) -> None:
    for i, T in enumerate(spec.symmetries_discrete or ()):
        m = np.asarray(T, np.float64)
        if m.size != 16:
            raise _fail(path, f"symmetries_discrete[{i}]",
                        f"expected a 4x4 matrix or 16 numbers, got shape {m.shape}")
        m = m.reshape(4, 4)
        R = m[:3, :3]
        if not (np.allclose(m[3], [0, 0, 0, 1]) and np.allclose(R @ R.T, np.eye(3), atol=1e-4)
                and np.linalg.det(R) > 0):
            raise _fail(path, f"symmetries_discrete[{i}]",
                        "not a rotation + translation (rotation part orthonormal with det +1, "
                        "last row 0 0 0 1)")
    for i, c in enumerate(spec.symmetries_continuous or ()):
        if not isinstance(c, Mapping) or "axis" not in c:
            raise _fail(path, f"symmetries_continuous[{i}]",
                        f"expected {{'axis': [3], 'offset': [3] mm}}, got {c!r}")
        axis = np.asarray(c["axis"], np.float64).reshape(-1)
        off = np.asarray(c.get("offset", (0, 0, 0)), np.float64).reshape(-1)
        if axis.size != 3 or off.size != 3 or not np.linalg.norm(axis) > 0:
            raise _fail(path, f"symmetries_continuous[{i}]",
                        "axis must be a non-zero 3-vector and offset a 3-vector (mm)")


def _mtl_texture(obj_path: Path) -> Path | None:
    """The ``map_Kd`` image of the first material library of an OBJ (None if there is none)."""
    try:
        text = obj_path.read_text(errors="replace")
    except OSError:
        return None
    for lib in re.findall(r"^\s*mtllib\s+(.+?)\s*$", text, flags=re.M):
        mtl = obj_path.parent / lib
        if not mtl.is_file():
            continue
        for m in re.finditer(r"^\s*map_Kd\s+(.+?)\s*$", mtl.read_text(errors="replace"),
                             flags=re.M):
            name = m.group(1).split()[-1]    # options (-s, -o, ...) come before the file name
            img = mtl.parent / name
            if img.is_file():
                return img
    return None


def _ply_texture(ply_path: Path) -> Path | None:
    """The image named by a PLY header's ``comment TextureFile <name>`` (BOP models use it)."""
    try:
        with open(ply_path, "rb") as fh:
            head = fh.read(65536)
    except OSError:
        return None
    end = head.find(b"end_header")
    for line in head[:end if end >= 0 else len(head)].decode("latin-1").splitlines():
        parts = line.split()
        if len(parts) >= 3 and parts[0] == "comment" and parts[1].lower() == "texturefile":
            img = ply_path.parent / " ".join(parts[2:])
            if img.is_file():
                return img
    return None


def _read_rgb(path: Path) -> np.ndarray:
    import cv2

    im = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if im is None:
        raise _fail(path, "texture", "cannot read the texture image")
    if im.ndim == 2:
        im = np.stack([im] * 3, -1)
    if im.dtype != np.uint8:
        im = (im.astype(np.float64) / np.iinfo(im.dtype).max * 255.0).round().astype(np.uint8)
    return np.ascontiguousarray(im[:, :, 2::-1] if im.shape[2] >= 3 else im)


def _bake_texture(uv: np.ndarray, image: np.ndarray) -> np.ndarray:
    """Bilinear texture lookup at UVs (OpenGL convention: v = 0 is the bottom row of the image,
    texel centres at (i + 0.5) / size). UVs outside [0, 1] repeat; inside, the lookup clamps to
    the edge texels (so v = 1 is the top row, not wrapped to the bottom one)."""
    h, w = image.shape[:2]
    uv = np.asarray(uv, np.float64)
    uvw = np.where((uv >= 0.0) & (uv <= 1.0), uv, uv % 1.0)
    u = uvw[:, 0] * w - 0.5
    v = (1.0 - uvw[:, 1]) * h - 0.5
    x0 = np.floor(u).astype(np.int64)
    y0 = np.floor(v).astype(np.int64)
    fx = (u - x0)[:, None]
    fy = (v - y0)[:, None]
    img = image[:, :, :3].astype(np.float64)

    def at(x, y):
        return img[np.clip(y, 0, h - 1), np.clip(x, 0, w - 1)]
    c = (at(x0, y0) * (1 - fx) * (1 - fy) + at(x0 + 1, y0) * fx * (1 - fy)
         + at(x0, y0 + 1) * (1 - fx) * fy + at(x0 + 1, y0 + 1) * fx * fy)
    return np.clip(np.round(c), 0, 255).astype(np.uint8)


def _texture_image(mesh: trimesh.Trimesh, path: Path) -> np.ndarray | None:
    mat = getattr(mesh.visual, "material", None)
    for attr in ("image", "baseColorTexture"):
        try:   # without Pillow trimesh leaves a placeholder that raises when touched
            img = getattr(mat, attr, None)
            arr = None if img is None else np.asarray(img)
        except Exception:
            arr = None
        if arr is not None and arr.ndim in (2, 3) and arr.size:
            if arr.ndim == 2:
                arr = np.stack([arr] * 3, -1)
            return arr[:, :, :3].astype(np.uint8)
    suffix = path.suffix.lower()
    tex = _mtl_texture(path) if suffix == ".obj" else _ply_texture(path) if suffix == ".ply" \
        else None
    if tex is not None:
        return _read_rgb(tex)
    if suffix in (".glb", ".gltf") and importlib.util.find_spec("PIL") is None:
        warnings.warn(f"{path}: Pillow is not installed, so trimesh cannot decode the embedded "
                      f"texture images of glTF files; using the plain colour instead",
                      stacklevel=3)
    return None


def _colours(mesh: trimesh.Trimesh, path: Path, fallback) -> tuple[np.ndarray, str]:
    vis = mesh.visual
    n = len(mesh.vertices)
    if getattr(vis, "kind", None) == "texture" and getattr(vis, "uv", None) is not None \
            and len(vis.uv) == n:
        img = _texture_image(mesh, path)
        if img is not None:
            return _bake_texture(np.asarray(vis.uv), img), "texture"
    if getattr(vis, "kind", None) in ("vertex", "face"):
        return np.asarray(vis.vertex_colors)[:, :3].astype(np.uint8), "file colours"
    col = DEFAULT_COLOR if fallback is None else fallback
    return np.tile(np.round(np.asarray(col, np.float64)).astype(np.uint8), (n, 1)), "plain"


def _load_trimesh(path: Path) -> list[trimesh.Trimesh]:
    try:
        loaded = trimesh.load(str(path), process=False)
    except Exception as e:  # trimesh raises many types for broken files
        raise _fail(path, "path", f"cannot read the mesh ({type(e).__name__}: {e})") from e
    if isinstance(loaded, trimesh.Scene):
        meshes = [g for g in loaded.dump() if isinstance(g, trimesh.Trimesh)]
    elif isinstance(loaded, trimesh.Trimesh):
        meshes = [loaded]
    else:
        meshes = []
    meshes = [m for m in meshes if len(m.faces)]
    if not meshes:
        raise _fail(path, "path", "the file holds no triangle mesh (point clouds are not "
                                  "supported)")
    return meshes


def load_mesh(spec: MeshSpec) -> trimesh.Trimesh:
    """The mesh of ``spec`` in **metres** with per-vertex colours (``visual.vertex_colors``)
    and vertex normals, in the file's object frame. Raises :class:`MeshImportError`."""
    path, scale = _check_spec(spec, 0)
    parts = []
    for m in _load_trimesh(path):
        rgb, _ = _colours(m, path, spec.color)
        normals = np.asarray(m.vertex_normals)   # the file's if it has them, else computed
        part = trimesh.Trimesh(np.asarray(m.vertices, np.float64) * scale,
                               np.asarray(m.faces, np.int64),
                               vertex_normals=normals,
                               vertex_colors=np.concatenate([rgb, np.full((len(rgb), 1), 255,
                                                                          np.uint8)], 1),
                               process=False)
        parts.append(part)
    mesh = parts[0] if len(parts) == 1 else trimesh.util.concatenate(parts)
    if not np.all(np.isfinite(mesh.vertices)):
        raise _fail(path, "path", "vertex coordinates must be finite")
    return mesh


def import_meshes(specs: Iterable[MeshSpec], out_dir) -> Path:
    """Import ``specs`` into ``<out_dir>/models`` (BOP: ``obj_XXXXXX.ply`` in mm with normals and
    vertex colours, ``models_info.json`` with diameter, bbox and the given symmetries); returns
    the ``models`` folder. All specs are checked before anything is written; a duplicate
    ``obj_id`` is an error naming both files."""
    from ..data.bop.models import write_models_dir

    specs = list(specs)
    if not specs:
        raise MeshImportError("import_meshes: field 'specs': expected at least one MeshSpec")
    seen: dict[int, Path] = {}
    for i, s in enumerate(specs):
        path, _ = _check_spec(s, i)
        if int(s.obj_id) in seen:
            raise _fail(path, "obj_id", f"duplicate obj_id {s.obj_id} (also used by "
                                        f"{seen[int(s.obj_id)]})")
        seen[int(s.obj_id)] = path
    entries = []
    for s in sorted(specs, key=lambda s: int(s.obj_id)):
        mesh = load_mesh(s)
        entries.append((int(s.obj_id), np.asarray(mesh.vertices), np.asarray(mesh.faces),
                        np.asarray(mesh.vertex_normals),
                        np.asarray(mesh.visual.vertex_colors)[:, :3],
                        [np.asarray(T, np.float64).reshape(4, 4) for T in s.symmetries_discrete],
                        [dict(c) for c in s.symmetries_continuous]))
    return write_models_dir(entries, out_dir, "import_meshes")


# ----------------------------------------------------------------------------------------------
# symmetry measurement (used to derive and to test YCBV_SYMMETRIES)
# ----------------------------------------------------------------------------------------------

def surface_distance(mesh: trimesh.Trimesh, points, k: int = 12) -> np.ndarray:
    """Distance (mesh units) from each point to the mesh surface: the exact point-triangle
    distance, minimised over the ``k`` triangles with the nearest centroids (exact for points
    near the surface, an upper bound far from it). No rtree needed."""
    from scipy.spatial import cKDTree

    pts = np.asarray(points, np.float64).reshape(-1, 3)
    tri = np.asarray(mesh.triangles)
    k = int(min(k, len(tri)))
    _, idx = cKDTree(tri.mean(1)).query(pts, k=k)
    idx = idx.reshape(len(pts), k)
    rep = np.repeat(pts, k, 0)
    cp = trimesh.triangles.closest_point(tri[idx.reshape(-1)], rep)
    return np.linalg.norm(cp - rep, axis=1).reshape(-1, k).min(1)


def _diameter_m(mesh: trimesh.Trimesh) -> float:
    from scipy.spatial.distance import pdist

    hull = np.asarray(mesh.convex_hull.vertices)
    return float(pdist(hull).max())


def _samples(mesh, n, seed):
    pts, _ = trimesh.sample.sample_surface(mesh, n, seed=seed)
    return np.asarray(pts)


def symmetry_residual(mesh: trimesh.Trimesh, T_mm, n_samples: int = 4000,
                      seed: int = 0) -> dict:
    """How well the BOP-form transform ``T_mm`` (4x4, translation in mm; ``mesh`` in metres)
    maps the surface onto itself: area-uniform surface samples are transformed (both ways:
    by ``T`` and by its inverse) and their distances to the surface measured. Returns
    ``{"mean", "p95", "max"}`` as fractions of the diameter (the worse of the two ways)."""
    T = np.asarray(T_mm, np.float64).reshape(4, 4).copy()
    T[:3, 3] /= 1000.0
    Ti = np.linalg.inv(T)
    s = _samples(mesh, n_samples, seed)
    diam = _diameter_m(mesh)
    out = {"mean": 0.0, "p95": 0.0, "max": 0.0}
    for M in (T, Ti):
        d = surface_distance(mesh, s @ M[:3, :3].T + M[:3, 3]) / diam
        out = {"mean": max(out["mean"], float(d.mean())),
               "p95": max(out["p95"], float(np.percentile(d, 95))),
               "max": max(out["max"], float(d.max()))}
    return out


def _rotation(axis, angle) -> np.ndarray:
    a = np.asarray(axis, np.float64)
    a = a / np.linalg.norm(a)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + math.sin(angle) * K + (1 - math.cos(angle)) * K @ K


def _about(axis, angle, point_m) -> np.ndarray:
    """BOP-form 4x4 (mm) of the rotation by ``angle`` about the line ``point + s axis``."""
    R = _rotation(axis, angle)
    p = np.asarray(point_m, np.float64)
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = (p - R @ p) * 1000.0
    return T


def continuous_symmetry_residual(mesh: trimesh.Trimesh, axis, offset_mm,
                                 angles=(0.3, 1.0, 1.9, 2.6, 3.6, 4.5, 5.5),
                                 n_samples: int = 4000, seed: int = 0) -> dict:
    """:func:`symmetry_residual` of rotations by ``angles`` about ``axis`` through
    ``offset_mm``; the worst over the angles."""
    out = {"mean": 0.0, "p95": 0.0, "max": 0.0}
    for a in angles:
        r = symmetry_residual(mesh, _about(axis, a, np.asarray(offset_mm) / 1000.0),
                              n_samples, seed)
        out = {k: max(out[k], r[k]) for k in out}
    return out


def refine_symmetry(mesh: trimesh.Trimesh, axis0, angle: float, point0_m=None,
                    iters: int = 20, n_samples: int = 4000, seed: int = 0) -> np.ndarray:
    """Refine a candidate rotational symmetry (by ``angle`` about ``axis0`` through
    ``point0_m``, default the area centroid of the surface, which every rotational symmetry of
    the surface fixes, so it lies on the axis) by point-to-plane ICP of the rotated surface
    samples onto the surface (the 90 % nearest matches), then snap it to an exact rotation by
    ``angle`` about the refined axis through the refined point. Returns the BOP-form 4x4 (mm)."""
    from scipy.spatial import cKDTree

    s = _samples(mesh, n_samples, seed)
    p0 = s.mean(0) if point0_m is None else np.asarray(point0_m, np.float64)
    T = np.eye(4)
    T[:3, :3] = _rotation(axis0, angle)
    T[:3, 3] = p0 - T[:3, :3] @ p0
    tri = np.asarray(mesh.triangles)
    fn = np.asarray(mesh.face_normals)
    tree = cKDTree(tri.mean(1))
    k = int(min(8, len(tri)))
    for _ in range(iters):
        X = s @ T[:3, :3].T + T[:3, 3]
        _, idx = tree.query(X, k=k)
        idx = idx.reshape(len(X), k)
        rep = np.repeat(X, k, 0)
        cp = trimesh.triangles.closest_point(tri[idx.reshape(-1)], rep).reshape(-1, k, 3)
        d = np.linalg.norm(cp - X[:, None], axis=2)
        best = d.argmin(1)
        Y = cp[np.arange(len(X)), best]
        N = fn[idx[np.arange(len(X)), best]]
        dist = d.min(1)
        keep = dist <= np.percentile(dist, 90)
        Xk, Yk, Nk = X[keep], Y[keep], N[keep]
        # linearised point-to-plane: ((X + w x X + t - Y) . N)^2 -> [X x N, N] [w; t] = (Y - X).N
        A = np.concatenate([np.cross(Xk, Nk), Nk], 1)
        b = np.einsum("ij,ij->i", Yk - Xk, Nk)
        sol = np.linalg.lstsq(A, b, rcond=None)[0]
        w, t = sol[:3], sol[3:]
        dR = _rotation(w, np.linalg.norm(w)) if np.linalg.norm(w) > 0 else np.eye(3)
        T = np.block([[dR, t[:, None]], [np.zeros((1, 3)), np.ones((1, 1))]]) @ T
    # snap: axis of the refined rotation, exact angle, point on the axis from (I - R) p = t
    R = T[:3, :3]
    w = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    if np.linalg.norm(w) < 1e-6:   # ~180 degrees: axis from R + I = 2 a a^T
        M = R + np.eye(3)
        ax = M[:, np.argmax(np.linalg.norm(M, axis=0))]
    else:
        ax = w
    ax = ax / np.linalg.norm(ax)
    if ax @ np.asarray(axis0, np.float64) < 0:
        ax = -ax
    Rs = _rotation(ax, angle)
    p = np.linalg.lstsq(np.eye(3) - Rs, T[:3, 3], rcond=None)[0]
    p = p - ax * (ax @ (p - p0))   # the point of the axis nearest to p0 along the axis
    return _about(ax, angle, p)


# ----------------------------------------------------------------------------------------------
# YCB-Video
# ----------------------------------------------------------------------------------------------

def _ycbv_raw() -> dict[int, dict]:
    d16 = [
        [5.1e-05, -0.999954, -0.009602, -2.388079, 0.999989, 6e-06, 0.004638, 0.442782,
         -0.004637, -0.009602, 0.999943, -0.015904, 0.0, 0.0, 0.0, 1.0],
        [-0.999899, 3.5e-05, -0.014239, -2.830809, 3.5e-05, -0.999988, -0.004965, -1.945342,
         -0.014239, -0.004965, 0.999886, -0.024985, 0.0, 0.0, 0.0, 1.0],
        [5.1e-05, 0.999989, -0.004637, -0.44273, -0.999954, 6e-06, -0.009602, -2.388124,
         -0.009602, 0.004638, 0.999943, -0.009081, 0.0, 0.0, 0.0, 1.0],
        [0.910294, -0.413771, 0.012574, -0.207473, -0.413771, -0.910377, -0.002724, -2.331657,
         0.012574, -0.002724, -0.999917, -45.206222, 0.0, 0.0, 0.0, 1.0],
        [-0.910395, 0.413736, 0.001665, -1.979729, 0.413736, 0.910364, 0.007688, 0.610712,
         0.001665, 0.007688, -0.999969, -45.211537, 0.0, 0.0, 0.0, 1.0],
        [0.413678, 0.91034, 0.012325, 0.377535, 0.91034, -0.413785, 0.007937, 0.025649,
         0.012325, 0.007937, -0.999893, -45.196205, 0.0, 0.0, 0.0, 1.0],
        [-0.413779, -0.910375, 0.001914, -2.564737, -0.910375, 0.413773, -0.002972, -1.746595,
         0.001914, -0.002972, -0.999994, -45.221554, 0.0, 0.0, 0.0, 1.0]]
    d19 = [[-0.956657, -0.290742, -0.016647, 1.638351, -0.290742, 0.950263, 0.111666, 0.265193,
            -0.016647, 0.111666, -0.993606, -0.365896, 0.0, 0.0, 0.0, 1.0]]
    d20 = [[0.971992, 0.234964, -0.004743, -0.179859, 0.234964, -0.972004, -0.000565, 1.523587,
            -0.004743, -0.000565, -0.999989, 0.697254, 0.0, 0.0, 0.0, 1.0]]
    d21 = [[-0.999967, -3.1e-05, 0.008183, 0.434955, -3.1e-05, -0.999972, -0.007514, -0.227607,
            0.008183, -0.007514, 0.999938, -0.002635, 0.0, 0.0, 0.0, 1.0]]
    return {
        13: {"symmetries_continuous": [{"axis": [0.0009, 0.0092, 1.0],
                                        "offset": [-0.31, 0.48, 0.0]}]},
        16: {"symmetries_discrete": [np.array(t).reshape(4, 4) for t in d16]},
        19: {"symmetries_discrete": [np.array(t).reshape(4, 4) for t in d19]},
        20: {"symmetries_discrete": [np.array(t).reshape(4, 4) for t in d20]},
        21: {"symmetries_discrete": [np.array(t).reshape(4, 4) for t in d21]},
    }


# Measured on shared/data/ycbv_models with refine_symmetry (see the module docstring): BOP form
# (4x4 with the translation in mm; continuous offset in mm), object frame of the YCB-V meshes.
YCBV_SYMMETRIES: dict[int, dict] = _ycbv_raw()

YCBV_COLORS: dict[str, tuple[int, int, int]] = {
    # plain colours (RGB) for the meshes without a texture image, roughly the real objects'
    "002_master_chef_can": (40, 80, 160), "003_cracker_box": (200, 40, 35),
    "004_sugar_box": (230, 200, 60), "005_tomato_soup_can": (190, 30, 30),
    "006_mustard_bottle": (235, 200, 20), "007_tuna_fish_can": (60, 90, 170),
    "008_pudding_box": (140, 80, 50), "009_gelatin_box": (200, 60, 90),
    "010_potted_meat_can": (70, 110, 170), "019_pitcher_base": (60, 110, 200),
    "021_bleach_cleanser": (235, 235, 225), "024_bowl": (200, 40, 40),
    "025_mug": (210, 45, 45), "035_power_drill": (40, 70, 160),
    "036_wood_block": (205, 165, 110), "052_extra_large_clamp": (220, 120, 30),
}


def default_ycbv_root() -> Path:
    """``<repo>/../shared/data/ycbv_models`` (the project's shared data), from the package
    location."""
    return Path(__file__).resolve().parents[2].parent / "shared" / "data" / "ycbv_models"


def ycbv_specs(root=None) -> list[MeshSpec]:
    """MeshSpecs of the 21 YCB-V objects (``<root>/obj_ids.txt``: ``obj_id name`` per line;
    meshes ``<root>/<name>/textured.obj`` in metres), with :data:`YCBV_SYMMETRIES` and
    :data:`YCBV_COLORS`. ``root`` defaults to :func:`default_ycbv_root`; a relative ``root`` is
    taken relative to the current directory."""
    root = default_ycbv_root() if root is None else Path(root)
    ids_file = root / "obj_ids.txt"
    if not ids_file.is_file():
        raise _fail(ids_file, "root", f"no obj_ids.txt in the YCB-V models folder {root}")
    specs = []
    for ln, line in enumerate(ids_file.read_text().splitlines(), 1):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        fields = line.split()
        if len(fields) != 2 or not fields[0].isdigit():
            raise _fail(ids_file, f"line {ln}", f"expected 'obj_id name', got {line!r}")
        oid, name = int(fields[0]), fields[1]
        sym = YCBV_SYMMETRIES.get(oid, {})
        specs.append(MeshSpec(path=root / name / "textured.obj", obj_id=oid, units="m",
                              symmetries_discrete=tuple(sym.get("symmetries_discrete", ())),
                              symmetries_continuous=tuple(sym.get("symmetries_continuous", ())),
                              color=YCBV_COLORS.get(name)))
    return specs

