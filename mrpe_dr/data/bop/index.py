"""The split index: :func:`load_split_index`, one record per annotated instance of a split (pose,
camera, gt_info and file paths), with the obj ids checked against the models."""

from __future__ import annotations

import os
from typing import Iterable

from .errors import BopError
from .models import load_models_info
from .paths import (depth_path, list_scenes, mask_path, mask_visib_path, model_path,
                    models_info_path, rgb_path, scene_camera_path, scene_gt_info_path,
                    scene_gt_path)
from .scenes import load_scene_camera, load_scene_gt, load_scene_gt_info


def load_split_index(root, split: str, scene_ids: Iterable[int] | None = None,
                     check_models: bool = True) -> list[dict]:
    """Flatten a split into one record per annotated instance, ordered by (scene, image, gt):
    dict(scene_id, im_id, gt_idx, obj_id, R (3,3), t (3,) m, K (3,3), depth_scale, bbox_obj,
    bbox_visib, px_count_all, px_count_valid, px_count_visib, visib_fract, rgb_path, depth_path,
    mask_path, mask_visib_path). Needs ``scene_camera.json``, ``scene_gt.json`` and
    ``scene_gt_info.json`` per scene (consistent image ids and gt counts). With ``check_models``
    every obj_id must have a model: an entry of ``models/models_info.json`` when that file exists,
    else the file ``models/obj_XXXXXX.ply``."""
    scenes = list_scenes(root, split) if scene_ids is None else [int(s) for s in scene_ids]
    known = None
    if check_models and os.path.isfile(models_info_path(root)):
        known = set(load_models_info(models_info_path(root)))
    have_ply: dict[int, bool] = {}
    out = []
    for sid in scenes:
        p_cam, p_gt, p_info = (scene_camera_path(root, split, sid), scene_gt_path(root, split, sid),
                               scene_gt_info_path(root, split, sid))
        cams, gts, infos = load_scene_camera(p_cam), load_scene_gt(p_gt), load_scene_gt_info(p_info)
        for im_id in sorted(gts):
            if im_id not in cams:
                raise BopError(f"im_id {im_id}: no camera entry (the image is in {p_gt})", p_cam,
                               "im_id")
            if im_id not in infos or len(infos[im_id]) != len(gts[im_id]):
                n = len(infos.get(im_id, []))
                raise BopError(f"im_id {im_id}: expected {len(gts[im_id])} entries as in {p_gt}, "
                               f"got {n}", p_info, "im_id")
            cam = cams[im_id]
            rgb = rgb_path(root, split, sid, im_id)
            for gi, (g, inf) in enumerate(zip(gts[im_id], infos[im_id])):
                oid = g["obj_id"]
                if check_models:
                    if known is not None:
                        if oid not in known:
                            raise BopError(f"im_id {im_id} gt {gi}: field 'obj_id' = {oid} has no "
                                           f"model ({models_info_path(root)} has obj ids "
                                           f"{sorted(known)})", p_gt, "obj_id")
                    else:
                        if oid not in have_ply:
                            have_ply[oid] = os.path.isfile(model_path(root, oid))
                        if not have_ply[oid]:
                            raise BopError(f"im_id {im_id} gt {gi}: field 'obj_id' = {oid} has no "
                                           f"model (expected {model_path(root, oid)})", p_gt,
                                           "obj_id")
                out.append({
                    "scene_id": sid, "im_id": im_id, "gt_idx": gi, "obj_id": oid,
                    "R": g["cam_R_m2c"], "t": g["cam_t_m2c"], "K": cam["cam_K"],
                    "depth_scale": cam["depth_scale"],
                    "bbox_obj": inf["bbox_obj"], "bbox_visib": inf["bbox_visib"],
                    "px_count_all": inf["px_count_all"], "px_count_valid": inf["px_count_valid"],
                    "px_count_visib": inf["px_count_visib"], "visib_fract": inf["visib_fract"],
                    "rgb_path": rgb, "depth_path": depth_path(root, split, sid, im_id),
                    "mask_path": mask_path(root, split, sid, im_id, gi),
                    "mask_visib_path": mask_visib_path(root, split, sid, im_id, gi),
                })
    return out
