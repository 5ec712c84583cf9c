"""Annotation of the synthetic images: amodal masks and BOP ``scene_gt_info`` entries from the
:class:`mrpe_dr.render.FeatureRenderer` (:class:`Annotator`), and bop_toolkit's ``calc_2d_bbox``."""

from __future__ import annotations

import numpy as np
import trimesh

import mrpe_dr  # noqa: F401  (selects a usable libLLVM before Dr.Jit is imported)

from .layout import Layout
from .objects import SynthObject

#: FeatureRenderer ids of the distractor primitives (DISTRACTOR_ID0 + k) and of the floor.
DISTRACTOR_ID0 = 100_000
FLOOR_ID = 200_000


# ----------------------------------------------------------------------------------------------
# annotation: masks and gt_info from the FeatureRenderer
# ----------------------------------------------------------------------------------------------

def calc_2d_bbox(mask: np.ndarray, offset: tuple[int, int] = (0, 0)) -> list[int]:
    """bop_toolkit ``calc_2d_bbox`` of a mask: ``[x_min, y_min, x_max - x_min, y_max - y_min]``
    (shifted by ``-offset``), ``[-1, -1, -1, -1]`` when empty."""
    ys, xs = np.nonzero(mask)
    if len(xs) == 0:
        return [-1, -1, -1, -1]
    x0, y0 = int(xs.min()) - offset[0], int(ys.min()) - offset[1]
    return [x0, y0, int(xs.max() - xs.min()), int(ys.max() - ys.min())]


class Annotator:
    """Amodal masks of the targets of a :class:`Layout` with :class:`mrpe_dr.render.FeatureRenderer`
    (each object rendered alone at its GT pose), and BOP gt_info.

    The renderer also holds the distractor bank (``DISTRACTOR_ID0 + k``) and the floor
    (``FLOOR_ID``, world frame), so that :meth:`masks_fr_occluded` can render modal masks with
    every surface of the scene as occluder (a cross-check of the ray-cast ``mask_visib``).
    """

    def __init__(self, objects: dict[int, SynthObject], bank: list[trimesh.Trimesh],
                 floor: trimesh.Trimesh, K: np.ndarray, width: int, height: int,
                 variant: str = "llvm_ad_rgb"):
        from mrpe_dr.render import FeatureRenderer

        meshes: dict[int, trimesh.Trimesh] = {oid: o.mesh for oid, o in objects.items()}
        for k, m in enumerate(bank):
            meshes[DISTRACTOR_ID0 + k] = m
        meshes[FLOOR_ID] = floor
        self.fr = FeatureRenderer(meshes, variant=variant)
        self.K, self.W, self.H = np.asarray(K, np.float64), int(width), int(height)

    @staticmethod
    def scene_items(L: Layout) -> list[tuple[int, np.ndarray, np.ndarray]]:
        """(FeatureRenderer id, R, t) in the camera frame of every target, distractor and the
        floor of ``L`` (targets first, in order)."""
        items = []
        for i in range(len(L.targets)):
            R, t = L.target_pose(i)
            items.append((L.targets[i].key, R, t))
        for p in L.distractors:
            items.append((DISTRACTOR_ID0 + p.key, L.R_cw @ p.R, L.R_cw @ p.t + L.t_cw))
        if L.use_floor:
            items.append((FLOOR_ID, L.R_cw, L.t_cw))
        return items

    def amodal(self, L: Layout) -> np.ndarray:
        """(N, H, W) bool amodal masks of the N targets (each object alone at its GT pose)."""
        n = len(L.targets)
        if n == 0:
            return np.zeros((0, self.H, self.W), bool)
        poses = [L.target_pose(i) for i in range(n)]
        out = self.fr.render([p.key for p in L.targets], np.stack([R for R, _ in poses]),
                             np.stack([t for _, t in poses]), self.K, self.H, self.W)
        return (out["mask"][:, 0].numpy() > 0.5).copy()

    def masks_fr_occluded(self, L: Layout) -> tuple[np.ndarray, np.ndarray]:
        """(mask, mask_visib) of the targets from the FeatureRenderer with all other targets, the
        distractors and the floor as occluders."""
        n = len(L.targets)
        items = self.scene_items(L)
        occ = [[it for j, it in enumerate(items) if j != i] for i in range(n)]
        out = self.fr.render([it[0] for it in items[:n]], np.stack([it[1] for it in items[:n]]),
                             np.stack([it[2] for it in items[:n]]), self.K, self.H, self.W,
                             occluders=occ)
        return ((out["mask"][:, 0].numpy() > 0.5).copy(),
                (out["mask_visib"][:, 0].numpy() > 0.5).copy())

    def full_silhouette(self, obj_id: int, R: np.ndarray, t: np.ndarray) -> tuple[int, list[int]]:
        """(px_count_all, bbox_obj) of the amodal silhouette on a canvas of 3W x 3H centred on the
        image (bop_toolkit's calc_gt_info), for objects truncated by the image border."""
        Kp = self.K.copy()
        Kp[0, 2] += self.W
        Kp[1, 2] += self.H
        out = self.fr.render([obj_id], R[None], t[None], Kp, 3 * self.H, 3 * self.W)
        m = out["mask"][0, 0].numpy() > 0.5
        return int(m.sum()), calc_2d_bbox(m, (self.W, self.H))

    def gt_info(self, L: Layout, mask: np.ndarray, visib: np.ndarray,
                depth: np.ndarray) -> list[dict]:
        """BOP scene_gt_info entries of the targets (see the module docstring)."""
        infos = []
        for i in range(len(L.targets)):
            m = mask[i]
            if _touches_border(m):
                R, t = L.target_pose(i)
                n_all, bbox = self.full_silhouette(L.targets[i].key, R, t)
                n_all = max(n_all, int(m.sum()))
            else:
                n_all, bbox = int(m.sum()), calc_2d_bbox(m)
            n_vis = int(visib[i].sum())
            infos.append({"bbox_obj": bbox, "bbox_visib": calc_2d_bbox(visib[i]),
                          "px_count_all": n_all, "px_count_valid": int((depth[m] > 0).sum()),
                          "px_count_visib": n_vis,
                          "visib_fract": float(n_vis / n_all) if n_all > 0 else 0.0})
        return infos


def _touches_border(m: np.ndarray) -> bool:
    return bool(m[0].any() or m[-1].any() or m[:, 0].any() or m[:, -1].any())

