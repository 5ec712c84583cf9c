"""Per-scene annotation files (``scene_camera.json``, ``scene_gt.json``, ``scene_gt_info.json``)
and the dataset-level ``camera.json``: load (mm -> m, validated) and save (m -> mm)."""

from __future__ import annotations

from typing import Iterable, Mapping

import numpy as np

from .checks import check_rotation  # a scaled or zero matrix is not a pose
from .errors import BopError, _arr_out, _fail, checked_number, checked_vector, required_field
from .files import MM_PER_M, _int_keys, _json_value, save_json, load_json


# ----------------------------------------------------------------------------------------------
# scene_camera.json / scene_gt.json / scene_gt_info.json
# ----------------------------------------------------------------------------------------------

def load_scene_camera(path) -> dict[int, dict]:
    """``scene_camera.json`` -> {im_id: dict(cam_K (3,3), depth_scale float, [cam_R_w2c (3,3),
    cam_t_w2c (3,) metres], other fields unchanged)}."""
    raw = _int_keys(load_json(path, dict), path, "im_id")
    out = {}
    for im_id in sorted(raw):
        e, where = raw[im_id], f"im_id {im_id}"
        if not isinstance(e, dict):
            raise BopError(f"{where}: expected a JSON object, got {type(e).__name__}", path)
        d = dict(e)
        d["cam_K"] = checked_vector(required_field(e, "cam_K", path, where), 9, path, where, "cam_K",
                          "3x3 row-major").reshape(3, 3)
        d["depth_scale"] = checked_number(required_field(e, "depth_scale", path, where), path, where, "depth_scale",
                                nonneg=True)
        if "cam_R_w2c" in e:
            d["cam_R_w2c"] = checked_vector(e["cam_R_w2c"], 9, path, where, "cam_R_w2c",
                                  "3x3 row-major").reshape(3, 3)
        if "cam_t_w2c" in e:
            d["cam_t_w2c"] = checked_vector(e["cam_t_w2c"], 3, path, where, "cam_t_w2c", "mm") / MM_PER_M
        out[im_id] = d
    return out


def save_scene_camera(path, data: Mapping[int, Mapping]) -> None:
    """Write ``scene_camera.json`` from {im_id: dict(cam_K (3,3), depth_scale, [cam_R_w2c,
    cam_t_w2c metres], ...)}."""
    out = {}
    for im_id, e in data.items():
        im_id = checked_number(im_id, path, "", "im_id", integer=True)
        where = f"im_id {im_id}"
        d = {k: _json_value(v) for k, v in e.items()}
        d["cam_K"] = _arr_out(required_field(e, "cam_K", path, where), (3, 3), path, where,
                              "cam_K").reshape(-1).tolist()
        d["depth_scale"] = checked_number(required_field(e, "depth_scale", path, where), path, where, "depth_scale",
                                nonneg=True)
        if "cam_R_w2c" in e:
            d["cam_R_w2c"] = _arr_out(e["cam_R_w2c"], (3, 3), path, where,
                                      "cam_R_w2c").reshape(-1).tolist()
        if "cam_t_w2c" in e:
            d["cam_t_w2c"] = (_arr_out(e["cam_t_w2c"], (3,), path, where, "cam_t_w2c")
                              * MM_PER_M).tolist()
        out[im_id] = d
    save_json(path, out)


def _gt_list(raw, path, im_id):
    if not isinstance(raw, list):
        raise BopError(f"im_id {im_id}: expected a list of annotations, got "
                       f"{type(raw).__name__}", path)
    return raw


def load_scene_gt(path) -> dict[int, list[dict]]:
    """``scene_gt.json`` -> {im_id: [dict(obj_id int, cam_R_m2c (3,3), cam_t_m2c (3,) metres,
    other fields unchanged)]} (list order = gt index)."""
    raw = _int_keys(load_json(path, dict), path, "im_id")
    out = {}
    for im_id in sorted(raw):
        lst = []
        for gi, e in enumerate(_gt_list(raw[im_id], path, im_id)):
            where = f"im_id {im_id} gt {gi}"
            if not isinstance(e, dict):
                raise BopError(f"{where}: expected a JSON object, got {type(e).__name__}", path)
            d = dict(e)
            d["obj_id"] = checked_number(required_field(e, "obj_id", path, where), path, where, "obj_id",
                               integer=True)
            d["cam_R_m2c"] = checked_vector(required_field(e, "cam_R_m2c", path, where), 9, path, where, "cam_R_m2c",
                                  "3x3 row-major").reshape(3, 3)
            check_rotation(d["cam_R_m2c"], path, where, "cam_R_m2c")
            d["cam_t_m2c"] = checked_vector(required_field(e, "cam_t_m2c", path, where), 3, path, where, "cam_t_m2c",
                                  "mm") / MM_PER_M
            lst.append(d)
        out[im_id] = lst
    return out


def save_scene_gt(path, data: Mapping[int, Iterable[Mapping]]) -> None:
    """Write ``scene_gt.json`` from {im_id: [dict(obj_id, cam_R_m2c (3,3), cam_t_m2c (3,) m)]}."""
    out = {}
    for im_id, gts in data.items():
        im_id = checked_number(im_id, path, "", "im_id", integer=True)
        lst = []
        for gi, e in enumerate(gts):
            where = f"im_id {im_id} gt {gi}"
            d = {k: _json_value(v) for k, v in e.items()}
            d["obj_id"] = checked_number(required_field(e, "obj_id", path, where), path, where, "obj_id", integer=True)
            d["cam_R_m2c"] = _arr_out(required_field(e, "cam_R_m2c", path, where), (3, 3), path, where,
                                      "cam_R_m2c").reshape(-1).tolist()
            d["cam_t_m2c"] = (_arr_out(required_field(e, "cam_t_m2c", path, where), (3,), path, where,
                                       "cam_t_m2c") * MM_PER_M).tolist()
            lst.append(d)
        out[im_id] = lst
    save_json(path, out)


_GT_INFO_INT = ("px_count_all", "px_count_valid", "px_count_visib")


def _gt_info_entry(e, path, where) -> dict:
    if not isinstance(e, dict):
        raise BopError(f"{where}: expected a JSON object, got {type(e).__name__}", path)
    d = dict(e)
    for f in ("bbox_obj", "bbox_visib"):
        v = checked_vector(required_field(e, f, path, where), 4, path, where, f, "x, y, width, height")
        if not np.all(v == np.round(v)):
            raise _fail(path, where, f, "4 integers (x, y, width, height)", e[f])
        d[f] = [int(x) for x in v]
    for f in _GT_INFO_INT:
        d[f] = checked_number(required_field(e, f, path, where), path, where, f, integer=True, nonneg=True)
    vf = checked_number(required_field(e, "visib_fract", path, where), path, where, "visib_fract", nonneg=True)
    if vf > 1.0 + 1e-6:
        raise _fail(path, where, "visib_fract", "a number in [0, 1]", vf)
    d["visib_fract"] = vf
    return d


def load_scene_gt_info(path) -> dict[int, list[dict]]:
    """``scene_gt_info.json`` -> {im_id: [dict(bbox_obj [4 int], bbox_visib [4 int],
    px_count_all, px_count_valid, px_count_visib (int), visib_fract float)]}; boxes are
    (x, y, width, height) in pixels ([-1, -1, -1, -1] when empty, as in BOP)."""
    raw = _int_keys(load_json(path, dict), path, "im_id")
    return {im_id: [_gt_info_entry(e, path, f"im_id {im_id} gt {gi}")
                    for gi, e in enumerate(_gt_list(raw[im_id], path, im_id))]
            for im_id in sorted(raw)}


def save_scene_gt_info(path, data: Mapping[int, Iterable[Mapping]]) -> None:
    """Write ``scene_gt_info.json`` (same fields as :func:`load_scene_gt_info`)."""
    out = {}
    for im_id, lst in data.items():
        im_id = checked_number(im_id, path, "", "im_id", integer=True)
        out[im_id] = [_gt_info_entry({k: _json_value(v) for k, v in e.items()}, path,
                                     f"im_id {im_id} gt {gi}") for gi, e in enumerate(lst)]
    save_json(path, out)


# ----------------------------------------------------------------------------------------------
# camera.json
# ----------------------------------------------------------------------------------------------
def save_camera_json(path, K, width: int, height: int, depth_scale: float) -> None:
    """Dataset-level ``camera.json``: ``cx, cy, depth_scale, fx, fy, height, width``."""
    K = _arr_out(K, (3, 3), path, "camera", "K")
    save_json(path, {"cx": float(K[0, 2]), "cy": float(K[1, 2]),
                      "depth_scale": checked_number(depth_scale, path, "camera", "depth_scale", nonneg=True),
                      "fx": float(K[0, 0]), "fy": float(K[1, 1]),
                      "height": checked_number(height, path, "camera", "height", integer=True, nonneg=True),
                      "width": checked_number(width, path, "camera", "width", integer=True, nonneg=True)})


def load_camera_json(path) -> dict:
    """``camera.json`` -> dict(K (3,3), width, height, depth_scale (None if absent))."""
    c = load_json(path, dict)
    w = "camera"
    fx, fy, cx, cy = (checked_number(required_field(c, k, path, w), path, w, k) for k in ("fx", "fy", "cx", "cy"))
    ds = c.get("depth_scale")
    return {"K": np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]]),
            "width": checked_number(required_field(c, "width", path, w), path, w, "width", integer=True),
            "height": checked_number(required_field(c, "height", path, w), path, w, "height", integer=True),
            "depth_scale": None if ds is None else checked_number(ds, path, w, "depth_scale", nonneg=True)}
