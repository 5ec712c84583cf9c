"""The BOP dataset layout: the path of every file (models, camera, targets, scenes, images,
masks) and :func:`list_scenes`."""

from __future__ import annotations

import os

from .errors import BopError


# ----------------------------------------------------------------------------------------------
# dataset layout
# ----------------------------------------------------------------------------------------------

def models_dir(root, model_type: str | None = None) -> str:
    """``<root>/models`` (or ``<root>/models_<model_type>``, e.g. ``eval``)."""
    return os.path.join(os.fspath(root), "models" if not model_type else f"models_{model_type}")


def models_info_path(root, model_type: str | None = None) -> str:
    return os.path.join(models_dir(root, model_type), "models_info.json")


def model_path(root, obj_id: int, model_type: str | None = None) -> str:
    """``<root>/models/obj_{obj_id:06d}.ply``."""
    return os.path.join(models_dir(root, model_type), f"obj_{int(obj_id):06d}.ply")


def camera_path(root) -> str:
    return os.path.join(os.fspath(root), "camera.json")


def test_targets_path(root, name: str = "test_targets_bop19.json") -> str:
    return os.path.join(os.fspath(root), name)


def split_dir(root, split: str) -> str:
    return os.path.join(os.fspath(root), split)


def scene_dir(root, split: str, scene_id: int) -> str:
    """``<root>/<split>/<scene_id:06d>``."""
    return os.path.join(split_dir(root, split), f"{int(scene_id):06d}")


def scene_camera_path(root, split, scene_id) -> str:
    return os.path.join(scene_dir(root, split, scene_id), "scene_camera.json")


def scene_gt_path(root, split, scene_id) -> str:
    return os.path.join(scene_dir(root, split, scene_id), "scene_gt.json")


def scene_gt_info_path(root, split, scene_id) -> str:
    return os.path.join(scene_dir(root, split, scene_id), "scene_gt_info.json")


def rgb_path(root, split, scene_id, im_id, ext: str | None = None) -> str:
    """``rgb/{im_id:06d}.png``; with ``ext=None`` an existing ``.jpg`` is returned when there is
    no ``.png`` (for reading); pass ``ext`` (e.g. ``".jpg"``) to choose when writing."""
    base = os.path.join(scene_dir(root, split, scene_id), "rgb", f"{int(im_id):06d}")
    if ext is not None:
        return base + (ext if ext.startswith(".") else "." + ext)
    if not os.path.exists(base + ".png"):
        for e in (".jpg", ".jpeg"):
            if os.path.exists(base + e):
                return base + e
    return base + ".png"


def depth_path(root, split, scene_id, im_id) -> str:
    return os.path.join(scene_dir(root, split, scene_id), "depth", f"{int(im_id):06d}.png")


def mask_path(root, split, scene_id, im_id, gt_idx) -> str:
    """``mask/{im_id:06d}_{gt_idx:06d}.png`` (amodal silhouette)."""
    return os.path.join(scene_dir(root, split, scene_id), "mask",
                        f"{int(im_id):06d}_{int(gt_idx):06d}.png")


def mask_visib_path(root, split, scene_id, im_id, gt_idx) -> str:
    """``mask_visib/{im_id:06d}_{gt_idx:06d}.png`` (visible part)."""
    return os.path.join(scene_dir(root, split, scene_id), "mask_visib",
                        f"{int(im_id):06d}_{int(gt_idx):06d}.png")


def list_scenes(root, split: str) -> list[int]:
    """Sorted scene ids: the 6-digit sub-folders of ``<root>/<split>``."""
    d = split_dir(root, split)
    if not os.path.isdir(d):
        raise BopError("split folder not found (expected a folder of 6-digit scene folders)", d)
    return sorted(int(n) for n in os.listdir(d)
                  if len(n) == 6 and n.isdigit() and os.path.isdir(os.path.join(d, n)))
