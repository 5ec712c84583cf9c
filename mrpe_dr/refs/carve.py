"""Mesh-less setting: space carving of a visual hull from reference masks (DProST style).

Without a CAD model, MRPE (following DProST) replaces the mesh by the surface of a voxel volume
carved from the M reference silhouettes and renders the coordinate features from that surface.

Definitions used here:

* A **volume** is a regular grid of ``D0 x D1 x D2`` voxels over the box ``bounds = [lo, hi]``
  (object frame, metres); voxel ``(i, j, k)`` has its centre at ``lo + (idx + 0.5) * size`` with
  ``size = (hi - lo) / D`` (axis 0 = object x).
* **Silhouette field**: each mask (``True`` = object) gets a signed distance image in pixels,
  ``+d - 0.5`` inside (``d`` = distance of the pixel centre to the nearest background pixel
  centre) and ``-(d - 0.5)`` outside, so that its bilinear interpolation changes sign on the
  boundary between object and background pixels. For a 3D point this value is sampled
  bilinearly at its projection, converted to metres with ``z / f`` (its depth over the mean
  focal length) and the minimum over the views is taken: a positive value means the point lies
  inside every silhouette cone (inside the visual hull), and near the hull surface it
  approximates the signed distance to it. Points behind a camera or projecting outside a mask
  image are outside.
* **Occupancy**: a voxel is kept iff its centre is inside the hull, i.e. the field at its centre
  is ``> 0`` (its projection lies inside the silhouette in every view, the silhouette boundary
  being taken half-way between object and background pixel centres).
* **Surface**: :func:`occupancy_to_mesh` extracts the zero level of the field (or of a boolean
  occupancy, taken as +-0.5) with *naive surface nets* (one vertex per boundary cell of voxel
  centres, placed at the mean of the linearly interpolated sign changes on its edges; one quad,
  two triangles, per sign-changing edge). ``skimage`` (needed by trimesh's marching cubes) is
  not a dependency. The grid is padded with outside values so the surface is always closed
  (every edge is shared by an even number of triangles) and consistently oriented (normals
  outward); in the rare ambiguous cells (two sheets through one cell) four triangles share an
  edge, so the surface is not always a 2-manifold, which does not matter for rendering.
  Optional Taubin smoothing removes the staircase of a boolean occupancy.

The bounds: :func:`bounds_from_masks` estimates an object-frame box from the masks and poses
alone (no mesh): a sphere around the object origin large enough for every silhouette, carved
coarsely and shrunk to the occupied voxels plus a margin. The reference pipeline can use the
models_info.json box instead (``carve_bounds: models_info``).
"""

from __future__ import annotations

import numpy as np
import trimesh

__all__ = ["mask_signed_distance", "voxel_centers", "visual_hull_field", "carve_visual_hull",
           "occupancy_to_mesh", "taubin_smooth", "bounds_from_masks", "chamfer_distance"]


def _res3(resolution) -> tuple[int, int, int]:
    if np.ndim(resolution) == 0:
        r = (int(resolution),) * 3
    else:
        r = tuple(int(v) for v in resolution)
    if len(r) != 3 or min(r) < 2:
        raise ValueError(f"resolution must be an int or 3 ints >= 2, got {resolution}")
    return r  # type: ignore[return-value]


def _bounds(bounds) -> np.ndarray:
    b = np.asarray(bounds, dtype=np.float64)
    if b.shape != (2, 3) or not np.all(b[1] > b[0]):
        raise ValueError(f"bounds must be [[xmin, ymin, zmin], [xmax, ymax, zmax]] with max > min, got {b}")
    return b


def voxel_centers(bounds, resolution) -> np.ndarray:
    """(D0, D1, D2, 3) float64 centres of the voxels of ``bounds`` (see module docstring)."""
    b = _bounds(bounds)
    D = _res3(resolution)
    axes = [b[0, a] + (np.arange(D[a]) + 0.5) * (b[1, a] - b[0, a]) / D[a] for a in range(3)]
    return np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1)


def mask_signed_distance(mask: np.ndarray) -> np.ndarray:
    """Signed distance image of a silhouette in pixels (positive inside, see module docstring).

    Args:
        mask: (H, W) bool.
    Returns:
        (H, W) float32; ``>= 0.5`` on object pixels and ``<= -0.5`` on background pixels.
    """
    import cv2

    m = np.asarray(mask).astype(bool)
    if m.ndim != 2:
        raise ValueError(f"mask must have shape (H, W), got {m.shape}")
    H, W = m.shape
    big = float(H + W)
    if m.all():
        return np.full((H, W), big, np.float32)
    if not m.any():
        return np.full((H, W), -big, np.float32)
    d_in = cv2.distanceTransform(m.astype(np.uint8), cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
    d_out = cv2.distanceTransform((~m).astype(np.uint8), cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
    return np.where(m, d_in - 0.5, -(d_out - 0.5)).astype(np.float32)


def _sample_bilinear(img: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Bilinear sample of (H, W) ``img`` at continuous edge-convention coords (centre i + 0.5)."""
    H, W = img.shape
    x = u - 0.5
    y = v - 0.5
    x0 = np.floor(x)
    y0 = np.floor(y)
    fx = x - x0
    fy = y - y0
    x0 = x0.astype(np.int64)
    y0 = y0.astype(np.int64)
    xa, xb = np.clip(x0, 0, W - 1), np.clip(x0 + 1, 0, W - 1)
    ya, yb = np.clip(y0, 0, H - 1), np.clip(y0 + 1, 0, H - 1)
    return ((img[ya, xa] * (1 - fx) + img[ya, xb] * fx) * (1 - fy)
            + (img[yb, xa] * (1 - fx) + img[yb, xb] * fx) * fy)


def _check_views(masks, K, R, t):
    masks = np.asarray(masks)
    if masks.ndim != 3:
        raise ValueError(f"masks must have shape (V, H, W), got {masks.shape}")
    V = masks.shape[0]
    K = np.asarray(K, dtype=np.float64).reshape(V, 3, 3)
    R = np.asarray(R, dtype=np.float64).reshape(V, 3, 3)
    t = np.asarray(t, dtype=np.float64).reshape(V, 3)
    if V == 0:
        raise ValueError("need at least one view to carve")
    return masks.astype(bool), K, R, t


def visual_hull_field(masks, K, R, t, bounds, resolution, chunk: int = 1 << 18) -> np.ndarray:
    """Approximate signed distance (metres, positive inside) to the visual hull at voxel centres.

    Args:
        masks: (V, H, W) bool silhouettes (``True`` = object) in the images of ``K``.
        K: (V, 3, 3) intrinsics; R: (V, 3, 3), t: (V, 3) object-to-camera poses (metres).
        bounds: (2, 3) object-frame box [lo, hi]; resolution: int or 3 ints.
        chunk: points per batch (memory bound).
    Returns:
        (D0, D1, D2) float32.
    """
    masks, K, R, t = _check_views(masks, K, R, t)
    D = _res3(resolution)
    pts = voxel_centers(bounds, D).reshape(-1, 3).astype(np.float32)
    sds = [mask_signed_distance(m) for m in masks]
    H, W = masks.shape[1:]
    big = np.float32(H + W)
    P = np.concatenate([K @ R, (K @ t[:, :, None])], axis=2).astype(np.float32)  # (V, 3, 4)
    inv_f = (2.0 / (K[:, 0, 0] + K[:, 1, 1])).astype(np.float32)
    out = np.empty(len(pts), np.float32)
    for s in range(0, len(pts), chunk):
        p = pts[s:s + chunk]
        field = np.full(len(p), np.inf, np.float32)
        for v in range(len(masks)):
            h = p @ P[v, :, :3].T + P[v, :, 3]  # (u z, v z, z)
            z = h[:, 2]
            front = z > 1e-6
            zc = np.where(front, z, np.float32(1.0))
            u, w = h[:, 0] / zc, h[:, 1] / zc
            val = _sample_bilinear(sds[v], u, w)
            # outside the image: at most minus the distance to the image
            outside = np.maximum(np.maximum(-u, u - W), np.maximum(-w, w - H))
            val = np.where(outside > 0, np.minimum(val, -outside - 0.5), val)
            val = np.where(front, val * zc * inv_f[v], -big)
            np.minimum(field, val, out=field)
        out[s:s + chunk] = field
    return out.reshape(D)


def carve_visual_hull(masks, K, R, t, bounds, resolution) -> np.ndarray:
    """Space carving: voxels whose centre projects inside the silhouette in every view.

    Args:
        masks: (V, H, W) bool silhouettes; K, R: (V, 3, 3); t: (V, 3) metres.
        bounds: (2, 3) object-frame box; resolution: int (cube grid) or 3 ints.
    Returns:
        (D0, D1, D2) bool occupancy (``visual_hull_field(...) > 0``, see module docstring).
    """
    return visual_hull_field(masks, K, R, t, bounds, resolution) > 0


def taubin_smooth(mesh: trimesh.Trimesh, iterations: int = 10, lamb: float = 0.5,
                  mu: float = -0.53) -> trimesh.Trimesh:
    """Taubin (volume-preserving) Laplacian smoothing with uniform weights; returns a new mesh."""
    v = np.asarray(mesh.vertices, dtype=np.float64).copy()
    if iterations <= 0 or len(v) == 0:
        return mesh.copy()
    e = np.asarray(mesh.edges_unique)
    deg = np.bincount(e.ravel(), minlength=len(v)).astype(np.float64)
    deg = np.maximum(deg, 1.0)[:, None]

    def lap(x):
        acc = np.zeros_like(x)
        np.add.at(acc, e[:, 0], x[e[:, 1]])
        np.add.at(acc, e[:, 1], x[e[:, 0]])
        return acc / deg - x

    for _ in range(int(iterations)):
        v = v + lamb * lap(v)
        v = v + mu * lap(v)
    return trimesh.Trimesh(v, np.asarray(mesh.faces), process=False)


def _axis_quads(F, inside, a: int, C, vsum, vcnt):
    """The quads of the sign-changing edges along axis ``a`` (oriented outward), their crossing
    points accumulated into the 4 cells around each edge (``vsum`` / ``vcnt``, in place); None
    without a crossing."""
    unit = np.eye(3, dtype=np.int64)
    # edges along axis a between sample idx and idx + e_a
    sl0 = [slice(None)] * 3
    sl1 = [slice(None)] * 3
    sl0[a] = slice(0, -1)
    sl1[a] = slice(1, None)
    f0, f1 = F[tuple(sl0)], F[tuple(sl1)]
    in0, in1 = inside[tuple(sl0)], inside[tuple(sl1)]
    cross = in0 != in1
    idx = np.argwhere(cross)  # (E, 3) lower sample of each crossing edge
    if len(idx) == 0:
        return None
    a0, a1 = f0[cross], f1[cross]
    frac = np.clip(a0 / (a0 - a1), 0.0, 1.0)
    pos = (idx + frac[:, None] * unit[a]).astype(np.float64)  # in sample index units
    # the 4 cells sharing this edge: offsets -1/0 in the two other axes
    b1, b2 = [x for x in range(3) if x != a]
    cells = []
    for o1, o2 in ((-1, -1), (0, -1), (0, 0), (-1, 0)):
        c = idx.copy()
        c[:, b1] += o1
        c[:, b2] += o2
        cells.append(c)
    lin = [np.ravel_multi_index(c.T, C) for c in cells]
    for li in lin:
        np.add.at(vsum, li, pos)
        np.add.at(vcnt, li, 1.0)
    q = np.stack(lin, axis=1)  # CCW around +a in the (b1, b2) plane
    # the right-hand order (b1, b2) gives normal +a when b1 x b2 = +a (true for a=0,1,2 with
    # (b1, b2) = (1, 2), (0, 2), (0, 1)? (0, 2) gives -y) -> fix the sign per axis
    sign = 1 if a != 1 else -1
    outward_pos = in0[cross]  # inside at the lower end -> surface normal points +a
    flip = outward_pos != (sign > 0)
    q[flip] = q[flip][:, ::-1]
    return q


def occupancy_to_mesh(occ, bounds, smooth_iterations: int = 0) -> trimesh.Trimesh:
    """Closed surface of an occupancy grid (bool) or of a field's zero level (float, > 0 inside).

    Naive surface nets on the voxel centres (module docstring); the result is closed with
    outward normals (see the module docstring on manifoldness), in the units of ``bounds``.

    Args:
        occ: (D0, D1, D2) bool occupancy or float field (e.g. :func:`visual_hull_field`).
        bounds: (2, 3) the box the grid covers.
        smooth_iterations: Taubin smoothing steps applied afterwards (0: none).
    Returns:
        trimesh.Trimesh. Raises ValueError for an empty occupancy.
    """
    occ = np.asarray(occ)
    if occ.ndim != 3:
        raise ValueError(f"occupancy must have shape (D0, D1, D2), got {occ.shape}")
    b = _bounds(bounds)
    D = np.array(occ.shape)
    size = (b[1] - b[0]) / D
    if occ.dtype == np.bool_:
        F = np.where(occ, 0.5, -0.5)
        pad = -0.5
    else:
        F = occ.astype(np.float64)
        pad = -float(size.min())
    if not (F > 0).any():
        raise ValueError("occupancy is empty: nothing to mesh (all voxels carved away)")
    F = np.pad(F, 1, constant_values=pad)  # sample (i) of F sits at lo + (i - 0.5) * size
    inside = F > 0
    P = np.array(F.shape)  # D + 2 samples per axis -> D + 1 cells per axis
    C = P - 1
    ncell = int(np.prod(C))
    vsum = np.zeros((ncell, 3))
    vcnt = np.zeros(ncell)
    quads = [q for q in (_axis_quads(F, inside, a, C, vsum, vcnt) for a in range(3))
             if q is not None]
    quads = np.concatenate(quads, axis=0)
    used = np.unique(quads)
    remap = -np.ones(ncell, dtype=np.int64)
    remap[used] = np.arange(len(used))
    verts_idx = vsum[used] / vcnt[used][:, None]  # sample index units
    verts = b[0] + (verts_idx - 0.5) * size
    q = remap[quads]
    faces = np.concatenate([q[:, [0, 1, 2]], q[:, [0, 2, 3]]], axis=0)
    mesh = trimesh.Trimesh(verts, faces, process=False)
    if smooth_iterations > 0:
        mesh = taubin_smooth(mesh, smooth_iterations)
    return mesh


def bounds_from_masks(masks, K, R, t, margin: float = 0.05, coarse: int = 32) -> np.ndarray:
    """Object-frame box that contains the visual hull, from masks and poses only (no mesh).

    Every object point ``p`` with ``|p| <= r`` projects within the angle ``asin(r / |t|)`` of the
    ray to the object origin, so ``r0 = max_views |t| sin(theta_max)`` (``theta_max``: the
    largest angle of a silhouette pixel to that ray) is a lower bound of the object radius. The
    hull is carved coarsely in the cube ``[-2 r0, 2 r0]^3`` and the box of the occupied voxels,
    enlarged by one coarse voxel and by ``margin`` of its size on each side, is returned.

    Args:
        masks: (V, H, W) bool; K, R: (V, 3, 3); t: (V, 3) metres.
        margin: relative enlargement of the box per side.
        coarse: resolution of the coarse carving.
    Returns:
        (2, 3) float64 ``[lo, hi]`` in metres.
    """
    masks, K, R, t = _check_views(masks, K, R, t)
    r0 = 0.0
    for m, Kv, tv in zip(masks, K, t):
        vv, uu = np.nonzero(m)
        if len(uu) == 0:
            raise ValueError("a reference mask is empty: cannot bound the object")
        rays = np.stack([uu + 0.5, vv + 0.5, np.ones_like(uu, dtype=np.float64)], 1) @ np.linalg.inv(Kv).T
        rays /= np.linalg.norm(rays, axis=1, keepdims=True)
        d0 = tv / np.linalg.norm(tv)
        cos = np.clip(rays @ d0, -1.0, 1.0)
        sin_max = np.sqrt(1.0 - cos.min() ** 2)
        r0 = max(r0, float(np.linalg.norm(tv) * sin_max))
    half = 2.0 * r0 + 1e-9
    box = np.array([[-half] * 3, [half] * 3])
    occ = carve_visual_hull(masks, K, R, t, box, coarse)
    if not occ.any():
        raise ValueError("the reference silhouettes do not intersect: check the masks and poses")
    vs = (box[1] - box[0]) / coarse
    ii = np.argwhere(occ)
    lo = box[0] + (ii.min(0)) * vs - vs
    hi = box[0] + (ii.max(0) + 1) * vs + vs
    ext = hi - lo
    return np.stack([lo - margin * ext, hi + margin * ext])


def _sample_surface(m: trimesh.Trimesh, n: int, rng: np.random.Generator):
    tri = np.asarray(m.triangles)
    area = np.asarray(m.area_faces)
    fid = rng.choice(len(tri), size=n, p=area / area.sum())
    r1, r2 = rng.random(n), rng.random(n)
    s = np.sqrt(r1)
    w = np.stack([1 - s, s * (1 - r2), s * r2], 1)
    return np.einsum("nk,nkd->nd", w, tri[fid]), fid


def _point_to_mesh(points: np.ndarray, m: trimesh.Trimesh, rng: np.random.Generator,
                   k: int = 8, n_dense: int = 200000) -> np.ndarray:
    """Distance of each point to the surface of ``m``: exact point-triangle distance to the
    triangles of the ``k`` nearest of ``n_dense`` area-weighted surface samples."""
    from scipy.spatial import cKDTree

    dense, fid = _sample_surface(m, n_dense, rng)
    cand = fid[cKDTree(dense).query(points, k=k)[1]]  # (P, k) triangle ids
    tri = np.asarray(m.triangles)
    P = len(points)
    cp = trimesh.triangles.closest_point(tri[cand.ravel()], np.repeat(points, k, axis=0))
    d = np.linalg.norm(cp - np.repeat(points, k, axis=0), axis=1).reshape(P, k)
    return d.min(1)


def chamfer_distance(a: trimesh.Trimesh, b: trimesh.Trimesh, n_points: int = 20000,
                     seed: int = 0, n_dense: int = 200000) -> tuple[float, float]:
    """Mean point-to-surface distances ``(a -> b, b -> a)`` in the units of the meshes.

    ``n_points`` area-weighted samples (fixed seed) of one surface are matched to the other
    *surface*: exact point-triangle distances to the candidate triangles found through a dense
    sampling of ``n_dense`` points, so the number does not include the sampling spacing. The
    symmetric Chamfer distance is the mean of the two. Needs scipy (a dev dependency).
    """
    rng = np.random.default_rng(seed)
    pa, _ = _sample_surface(a, n_points, rng)
    pb, _ = _sample_surface(b, n_points, rng)
    return (float(_point_to_mesh(pa, b, rng, n_dense=n_dense).mean()),
            float(_point_to_mesh(pb, a, rng, n_dense=n_dense).mean()))
