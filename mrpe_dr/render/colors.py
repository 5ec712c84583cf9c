"""Surface colour (albedo) of the objects as a function of normalized object coordinates: the
content of the paper's ``(R, G, B)`` geometric feature (ablation I (a), the render-and-compare
input of DeepIM / CosyPose).

The feature renderer traces coordinates, not colour; the colour of a surface point is looked up
here as the colour of the **nearest point** of a dense sampling of the surface: the vertices plus,
on every triangle, the lattice that splits its longest edge into pieces no longer than ``spacing``
times the normalization scale ``s`` (default 0.02: ~1-2 mm on LINEMOD-sized objects), with
colours interpolated barycentrically (so a low-poly mesh is coloured like its smooth-shaded
render). A KD-tree over those points in
normalized coordinates (the renderer's ``(p - c) / s``) answers the queries. Vertex colours come
from the model PLY (``red green blue``); a textured model (``texture_u texture_v`` +
``texture_file``, as the BOP YCB-V models) gets the texture sampled at each vertex's uv (bilinear,
v up; then interpolated like vertex colours, so texture detail finer than the original vertex
spacing is lost). The colour is unlit albedo, like the references' other channels.
"""

from __future__ import annotations

from pathlib import Path
from typing import Mapping, Sequence

import numpy as np
import torch

__all__ = ["SurfaceColors", "texture_vertex_colors"]


def texture_vertex_colors(texcoords: np.ndarray, texture: np.ndarray) -> np.ndarray:
    """Bilinear texture lookup at per-vertex uv.

    Args:
        texcoords: (N, 2) uv in [0, 1] (OpenGL: v = 0 is the bottom row of the image; wrapped).
        texture: (H, W, 3) uint8 RGB.
    Returns:
        (N, 3) uint8.
    """
    import cv2

    h, w = texture.shape[:2]
    uv = np.mod(np.asarray(texcoords, np.float64), 1.0)
    x = (uv[:, 0] * w - 0.5).astype(np.float32)
    y = ((1.0 - uv[:, 1]) * h - 0.5).astype(np.float32)
    out = cv2.remap(np.ascontiguousarray(texture), x[:, None], y[:, None], cv2.INTER_LINEAR,
                    borderMode=cv2.BORDER_REPLICATE)
    return out.reshape(-1, 3).astype(np.uint8)


def _lattice(k: int) -> np.ndarray:
    """Barycentric coordinates of the (k+1)(k+2)/2 points of a triangle's k-subdivision lattice."""
    i, j = np.meshgrid(np.arange(k + 1), np.arange(k + 1), indexing="ij")
    keep = i + j <= k
    a, b = i[keep] / k, j[keep] / k
    return np.stack((1 - a - b, a, b), axis=1)


def _dense_surface(v: np.ndarray, f: np.ndarray, col: np.ndarray, max_edge: float):
    """Points on every triangle at lattice spacing <= max_edge (each triangle's longest edge split
    into k equal parts), with barycentrically interpolated colours. -> (points, colours)."""
    if len(f) == 0:
        return v, col
    tri = v[f]  # (F, 3, 3)
    edge = np.linalg.norm(tri - np.roll(tri, 1, axis=1), axis=2).max(axis=1)
    ks = np.clip(np.ceil(edge / max_edge).astype(np.int64), 1, 256)
    pts, cols = [v], [col]
    for k in np.unique(ks):
        sel = ks == k
        L = _lattice(int(k))  # (P, 3)
        pts.append(np.einsum("pk,fkc->fpc", L, tri[sel]).reshape(-1, 3))
        cols.append(np.einsum("pk,fkc->fpc", L, col[f[sel]]).reshape(-1, 3))
    return np.concatenate(pts), np.concatenate(cols)


class SurfaceColors:
    """Per-object nearest-vertex colour lookup.

    Args:
        vertices: ``{obj_id: (N, 3)}`` vertices (metres, the renderer's meshes).
        colors: ``{obj_id: (N, 3)}`` uint8 (or float in [0, 1]) vertex colours.
        faces: ``{obj_id: (F, 3)}`` triangles, to sample densely (None: the vertices only).
        spacing: lattice spacing on the triangles, in units of the normalization scale.
    """

    def __init__(self, vertices: Mapping[int, np.ndarray], colors: Mapping[int, np.ndarray],
                 faces: Mapping[int, np.ndarray] | None = None, spacing: float = 0.02):
        from scipy.spatial import cKDTree

        from ..geometry.encoding import normalization_params

        self._trees, self._cols = {}, {}
        for o, v in vertices.items():
            v = np.asarray(v, np.float64)
            col = np.asarray(colors[o])
            if col.shape != (len(v), 3):
                raise ValueError(f"object {o}: colours must be ({len(v)}, 3), got {col.shape}")
            col = col.astype(np.float64) / 255.0 if col.dtype == np.uint8 else col.astype(np.float64)
            c, s = normalization_params(v)
            if faces is not None and o in faces:
                v, col = _dense_surface(v, np.asarray(faces[o], np.int64), col, spacing * float(s))
            self._trees[int(o)] = cKDTree((v - c) / s)
            self._cols[int(o)] = col.astype(np.float32)

    @classmethod
    def from_dataset(cls, root, obj_ids: Sequence[int]) -> "SurfaceColors":
        """From the BOP models ``<root>/models/obj_XXXXXX.ply`` (vertex colours or texture)."""
        from ..data import bop

        verts, cols, tris = {}, {}, {}
        for o in obj_ids:
            path = bop.model_path(root, int(o))
            m = bop.read_ply(path)
            if m["colors"] is not None:
                col = m["colors"]
            elif m["texcoords"] is not None and m["texture_file"]:
                tex_path = Path(path).parent / m["texture_file"]
                tex = bop.load_image(tex_path)
                col = texture_vertex_colors(m["texcoords"], tex[..., :3])
            else:
                raise bop.BopError("the 'rgb' geometric feature needs vertex colours (red green "
                                   "blue) or a texture (texture_u texture_v + TextureFile) in the "
                                   "model", path, "red green blue")
            verts[int(o)], cols[int(o)] = m["pts"], col
            tris[int(o)] = m["faces"]
        return cls(verts, cols, tris)

    def add_to(self, render_out: dict, obj_ids) -> dict:
        """A render output (``coords``, ``mask``, ...) with ``color`` added: what the network's
        render function returns for feature 'rgb'."""
        return dict(render_out, color=self.lookup(obj_ids, render_out["coords"], render_out["mask"]))

    def lookup(self, obj_ids, coords: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """Colours of coordinate images.

        Args:
            obj_ids: (B,) BOP ids; coords: (B, 3, H, W) normalized coordinates; mask (B, 1, H, W).
        Returns:
            (B, 3, H, W) float32 in [0, 1] on the device of ``coords``; 0 outside the mask.
        """
        ids = [int(o) for o in (obj_ids.tolist() if isinstance(obj_ids, torch.Tensor) else obj_ids)]
        B, _, H, W = coords.shape
        c = coords.detach().cpu().double().numpy()
        m = (mask.detach().cpu().numpy() > 0.5)[:, 0]
        out = np.zeros((B, H, W, 3), np.float32)
        for b, o in enumerate(ids):
            if o not in self._trees:
                raise KeyError(f"object {o} has no surface colours (have {sorted(self._trees)})")
            sel = m[b]
            if not sel.any():
                continue
            pts = c[b].transpose(1, 2, 0)[sel]
            _, idx = self._trees[o].query(pts)
            out[b][sel] = self._cols[o][idx]
        return torch.from_numpy(out).permute(0, 3, 1, 2).contiguous().to(coords.device)
