"""Signed distance functions and the surface-nets mesher of the procedural object library.

Small frame helpers (rotations, local frames, BOP symmetry matrices), numpy SDF primitives
vectorised over points (N, 3) (negative inside; sphere, ellipsoid, round box, capsule, round cone,
torus, 2-D polygon, solid of revolution) with smooth union / intersection, and
:func:`sdf_to_mesh`, which turns an SDF into a watertight triangle mesh by surface nets. Used by
:mod:`mrpe_dr.synth.procedural`, which builds the objects from them.
"""

from __future__ import annotations

import math
from typing import Callable

import numpy as np
import trimesh

__all__ = ["sdf_to_mesh"]


# ----------------------------------------------------------------------------------------------
# small linear-algebra helpers
# ----------------------------------------------------------------------------------------------

def _rot(axis, angle: float) -> np.ndarray:
    """Rotation matrix about ``axis`` by ``angle`` radians (right hand)."""
    a = np.asarray(axis, np.float64)
    a = a / np.linalg.norm(a)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + math.sin(angle) * K + (1 - math.cos(angle)) * K @ K


def _frame_z(d) -> np.ndarray:
    """A rotation (world = R @ local) whose local z axis is the direction ``d``."""
    z = np.asarray(d, np.float64)
    z = z / np.linalg.norm(z)
    helper = np.array([0.0, 1.0, 0.0]) if abs(z[1]) < 0.9 else np.array([1.0, 0.0, 0.0])
    x = np.cross(helper, z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return np.stack([x, y, z], 1)


def _local(p: np.ndarray, c, R=None) -> np.ndarray:
    """World points -> local coordinates of a frame at ``c`` with axes ``R`` (world = R l + c)."""
    q = p - np.asarray(c, np.float64)
    return q if R is None else q @ R


def _sym(R: np.ndarray, center_m=(0.0, 0.0, 0.0)) -> np.ndarray:
    """4x4 symmetry ``x -> R (x - c) + c`` in BOP form (translation in mm)."""
    c = np.asarray(center_m, np.float64)
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = (c - R @ c) * 1000.0
    return T


# ----------------------------------------------------------------------------------------------
# signed distance functions (numpy, vectorised over points (N, 3); negative inside)
# ----------------------------------------------------------------------------------------------

def _sphere(p, c, r):
    return np.linalg.norm(p - np.asarray(c, np.float64), axis=1) - r


def _ellipsoid(p, c, radii, R=None):
    """Bound of Quilez' ellipsoid distance (exact on the surface, good near it)."""
    q = _local(p, c, R)
    r = np.asarray(radii, np.float64)
    k0 = np.linalg.norm(q / r, axis=1)
    k1 = np.linalg.norm(q / (r * r), axis=1)
    return k0 * (k0 - 1.0) / np.maximum(k1, 1e-12)


def _round_box(p, c, half, r, R=None):
    q = np.abs(_local(p, c, R)) - (np.asarray(half, np.float64) - r)
    return (np.linalg.norm(np.maximum(q, 0.0), axis=1)
            + np.minimum(q.max(axis=1), 0.0) - r)


def _capsule(p, a, b, r):
    a = np.asarray(a, np.float64)
    ba = np.asarray(b, np.float64) - a
    pa = p - a
    h = np.clip(pa @ ba / (ba @ ba), 0.0, 1.0)
    return np.linalg.norm(pa - h[:, None] * ba, axis=1) - r


def _round_cone(p, a, b, ra, rb):
    """Quilez' round cone: spheres of radius ``ra`` at ``a`` and ``rb`` at ``b``, hulled."""
    a = np.asarray(a, np.float64)
    ba = np.asarray(b, np.float64) - a
    l2 = ba @ ba
    rr = ra - rb
    a2 = l2 - rr * rr
    il2 = 1.0 / l2
    pa = p - a
    y = pa @ ba
    z = y - l2
    xv = pa * l2 - np.outer(y, ba)
    x2 = np.einsum("ij,ij->i", xv, xv)
    y2 = y * y * l2
    z2 = z * z * l2
    k = math.copysign(1.0, rr) * rr * rr * x2
    d = np.where(
        np.sign(z) * a2 * z2 > k, np.sqrt(x2 + z2) * il2 - rb,
        np.where(np.sign(y) * a2 * y2 < k, np.sqrt(x2 + y2) * il2 - ra,
                 (np.sqrt(x2 * a2 * il2) + y * rr) * il2 - ra))
    return d


def _torus(p, c, R_major, r_minor, R=None):
    """Torus about the local z axis."""
    q = _local(p, c, R)
    ring = np.linalg.norm(q[:, :2], axis=1) - R_major
    return np.hypot(ring, q[:, 2]) - r_minor


def _polygon2d(q2: np.ndarray, poly: np.ndarray) -> np.ndarray:
    """Signed distance of 2-D points to a closed polygon (Quilez' sdPolygon), negative inside."""
    v = np.asarray(poly, np.float64)
    d = np.sum((q2 - v[0]) ** 2, axis=1)
    s = np.ones(len(q2))
    n = len(v)
    for i in range(n):
        vi, vj = v[i], v[i - 1]
        e = vj - vi
        w = q2 - vi
        t = np.clip((w @ e) / (e @ e), 0.0, 1.0)
        b = w - t[:, None] * e
        d = np.minimum(d, np.einsum("ij,ij->i", b, b))
        c1 = q2[:, 1] >= vi[1]
        c2 = q2[:, 1] < vj[1]
        c3 = e[0] * w[:, 1] > e[1] * w[:, 0]
        flip = (c1 & c2 & c3) | (~c1 & ~c2 & ~c3)
        s = np.where(flip, -s, s)
    return s * np.sqrt(d)


def _revolved(p, c, profile, R=None):
    """Solid of revolution about the local z axis; ``profile`` (M, 2) lists (rho, z) from the
    axis at the bottom to the axis at the top (rho >= 0). Exact distance (the meridian section is
    the profile mirrored about rho = 0)."""
    prof = np.asarray(profile, np.float64)
    mirror = prof[::-1].copy()
    mirror[:, 0] *= -1
    poly = np.concatenate([prof, mirror[1:-1]], 0)
    q = _local(p, c, R)
    q2 = np.stack([np.linalg.norm(q[:, :2], axis=1), q[:, 2]], 1)
    return _polygon2d(q2, poly)


def _smin(a, b, k):
    """Polynomial smooth minimum (union) with blend radius ``k``."""
    if k <= 0:
        return np.minimum(a, b)
    h = np.clip(0.5 + 0.5 * (b - a) / k, 0.0, 1.0)
    return b + (a - b) * h - k * h * (1.0 - h)


def _smax(a, b, k):
    return -_smin(-a, -b, k)


def _union(ds, k):
    out = ds[0]
    for d in ds[1:]:
        out = _smin(out, d, k)
    return out


# ----------------------------------------------------------------------------------------------
# surface nets: SDF -> watertight triangle mesh
# ----------------------------------------------------------------------------------------------

def _sdf_gradient(sdf, p, eps):
    g = np.empty_like(p)
    for i in range(3):
        e = np.zeros(3)
        e[i] = eps
        g[:, i] = (sdf(p + e) - sdf(p - e)) / (2 * eps)
    return g


def _is_two_manifold(faces: np.ndarray) -> bool:
    """Every undirected edge is shared by exactly two faces (closed, no fins)."""
    e = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]], 0), 1)
    _, counts = np.unique(e, axis=0, return_counts=True)
    return bool(np.all(counts == 2))


def sdf_to_mesh(sdf: Callable[[np.ndarray], np.ndarray], lo, hi, h: float,
                project_steps: int = 2, attempts: int = 8) -> trimesh.Trimesh:
    """Watertight mesh of the zero level set of ``sdf`` (see :func:`_surface_nets`).

    Surface nets can leave an edge shared by four faces where a thin sliver of the solid grazes
    a grid face (an ambiguous face); then the grid spacing is reduced by 2.5 % and the surface
    meshed again, up to ``attempts`` times (deterministic). Raises ``ValueError`` if no attempt
    gives a closed 2-manifold."""
    for i in range(attempts):
        mesh = _surface_nets(sdf, lo, hi, h * (1.0 - 0.025 * i), project_steps)
        if _is_two_manifold(np.asarray(mesh.faces)):
            return mesh
    raise ValueError(f"sdf_to_mesh: no closed 2-manifold mesh after {attempts} grid spacings "
                     f"from h={h}; use a smaller h")


def _surface_nets(sdf: Callable[[np.ndarray], np.ndarray], lo, hi, h: float,
                  project_steps: int = 2) -> trimesh.Trimesh:
    """Mesh the zero level set of ``sdf`` (points (N,3) -> (N,), negative inside) inside the box
    ``[lo, hi]`` with naive surface nets on a grid of spacing ``h`` (padded by 2 cells, centred on
    the box, so a grid symmetric about the box centre). One vertex per surface cell (the mean of
    its edge crossings, then ``project_steps`` Newton steps onto the level set, each at most h/2),
    one quad per crossing grid edge split along its shorter diagonal; faces point outwards.
    Raises ``ValueError`` if the surface reaches the grid border. The result may have
    non-manifold edges (see :func:`sdf_to_mesh`)."""
    lo = np.asarray(lo, np.float64)
    hi = np.asarray(hi, np.float64)
    n = np.ceil((hi - lo) / h).astype(int) + 5
    start = (lo + hi) / 2 - (n - 1) / 2 * h
    axes = [start[i] + h * np.arange(n[i]) for i in range(3)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    f = sdf(grid).reshape(n)
    inside = f < 0
    border = np.zeros(tuple(n), bool)
    border[[0, -1], :, :] = border[:, [0, -1], :] = border[:, :, [0, -1]] = True
    if np.any(inside & border):
        raise ValueError("sdf_to_mesh: the surface reaches the border of the grid box "
                         f"[{lo.tolist()}, {hi.tolist()}]; enlarge the box")
    cshape = tuple(n - 1)
    vsum = np.zeros(cshape + (3,))
    vcnt = np.zeros(cshape)
    quads = []
    for ax in range(3):
        s0 = [slice(None)] * 3
        s1 = [slice(None)] * 3
        s0[ax] = slice(0, -1)
        s1[ax] = slice(1, None)
        in0 = inside[tuple(s0)]
        cross = in0 != inside[tuple(s1)]
        idx = np.argwhere(cross)
        a = f[tuple(s0)][cross]
        b = f[tuple(s1)][cross]
        t = a / (a - b)
        pts = start + h * idx.astype(np.float64)
        pts[:, ax] += t * h
        o1, o2 = [i for i in range(3) if i != ax]
        corners = []
        for d1, d2 in ((-1, -1), (0, -1), (0, 0), (-1, 0)):
            ci = idx.copy()
            ci[:, o1] += d1
            ci[:, o2] += d2
            np.add.at(vsum, (ci[:, 0], ci[:, 1], ci[:, 2]), pts)
            np.add.at(vcnt, (ci[:, 0], ci[:, 1], ci[:, 2]), 1.0)
            corners.append(np.ravel_multi_index(ci.T, cshape))
        q = np.stack(corners, 1)
        # (o1, o2) counter-clockwise has normal +ax for ax = x, z and -ax for ax = y; the
        # outward normal points from the inside end of the edge to the outside end
        flip = in0[cross] if ax == 1 else ~in0[cross]
        q[flip] = q[flip][:, ::-1]
        quads.append(q)
    quads = np.concatenate(quads, 0)
    active = vcnt.reshape(-1) > 0
    remap = -np.ones(active.size, np.int64)
    remap[active] = np.arange(active.sum())
    verts = vsum.reshape(-1, 3)[active] / vcnt.reshape(-1)[active][:, None]
    quads = remap[quads]
    for _ in range(project_steps):
        d = sdf(verts)
        g = _sdf_gradient(sdf, verts, 0.05 * h)
        step = d[:, None] * g / np.maximum(np.einsum("ij,ij->i", g, g), 1e-12)[:, None]
        norm = np.linalg.norm(step, axis=1, keepdims=True)
        step *= np.minimum(1.0, 0.5 * h / np.maximum(norm, 1e-12))
        verts = verts - step
    a, b, c, d = quads.T
    diag_ac = np.linalg.norm(verts[a] - verts[c], axis=1)
    diag_bd = np.linalg.norm(verts[b] - verts[d], axis=1)
    use_ac = diag_ac <= diag_bd
    tris = np.concatenate([
        np.stack([a, b, c], 1)[use_ac], np.stack([a, c, d], 1)[use_ac],
        np.stack([a, b, d], 1)[~use_ac], np.stack([b, c, d], 1)[~use_ac]], 0)
    return trimesh.Trimesh(verts, tris, process=False)
