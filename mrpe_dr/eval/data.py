"""Inputs of the evaluation: the split's targets, GT and cameras, the metric models, the boxes
(GT or detections), unit conversion for the scorer, depth for VSD."""

from __future__ import annotations

import os
from collections import Counter, defaultdict

import numpy as np

from ..data import bop
from .config import MM, EvalConfig, EvalError


def load_split(cfg: EvalConfig) -> dict:
    """Targets, GT, GT info, cameras of the evaluated images (after the obj/scene/max filters).

    Returns dict(targets [dicts], images [(scene, im)] sorted, gts {(s, i): [dict(obj_id, R, t
    metres, visib_fract, bbox_visib, gt_idx)]}, cams {(s, i): dict(K, depth_scale)},
    obj_ids (sorted target objects), notes).
    """
    root = cfg.dataset
    if not root:
        raise EvalError("key 'dataset' is required (the BOP dataset root)")
    if not os.path.isdir(root):
        raise EvalError(f"dataset folder {root} does not exist")
    targets = bop.load_test_targets(bop.test_targets_path(root))
    notes = []
    if cfg.obj_ids:
        keep = set(cfg.obj_ids)
        targets = [t for t in targets if t["obj_id"] in keep]
    if cfg.scene_ids:
        keep = set(cfg.scene_ids)
        targets = [t for t in targets if t["scene_id"] in keep]
    if not targets:
        raise EvalError(f"nothing to evaluate: {bop.test_targets_path(root)} lists no target"
                        + (" of the selected objects/scenes (obj_ids=..., scene_ids=...)"
                           if cfg.obj_ids or cfg.scene_ids else ""))
    images = sorted({(t["scene_id"], t["im_id"]) for t in targets})
    if cfg.max_images and len(images) > cfg.max_images:
        notes.append(f"only the first {cfg.max_images} of {len(images)} target images are "
                     f"evaluated (max_images)")
        images = images[:cfg.max_images]
        keep = set(images)
        targets = [t for t in targets if (t["scene_id"], t["im_id"]) in keep]
    gts, cams = {}, {}
    for sid in sorted({s for s, _ in images}):
        sg = bop.load_scene_gt(bop.scene_gt_path(root, cfg.split, sid))
        si_path = bop.scene_gt_info_path(root, cfg.split, sid)
        si = bop.load_scene_gt_info(si_path)
        sc_path = bop.scene_camera_path(root, cfg.split, sid)
        sc = bop.load_scene_camera(sc_path)
        for s, i in images:
            if s != sid:
                continue
            if i not in sg:
                raise bop.BopError(f"im_id {i} is a target but has no ground truth",
                                   bop.scene_gt_path(root, cfg.split, sid), "im_id")
            if i not in sc:
                raise bop.BopError(f"im_id {i} is a target but has no camera", sc_path, "im_id")
            infos = si.get(i)
            if infos is None or len(infos) != len(sg[i]):
                raise bop.BopError(f"im_id {i}: expected {len(sg[i])} entries as in "
                                   f"scene_gt.json, got {0 if infos is None else len(infos)}",
                                   si_path, "im_id")
            gts[(s, i)] = [{"obj_id": int(g["obj_id"]), "R": np.asarray(g["cam_R_m2c"]),
                            "t": np.asarray(g["cam_t_m2c"]), "visib_fract": inf.get("visib_fract"),
                            "bbox_visib": inf.get("bbox_visib"), "gt_idx": gi}
                           for gi, (g, inf) in enumerate(zip(sg[i], infos))]
            cams[(s, i)] = {"K": np.asarray(sc[i]["cam_K"], np.float64),
                            "depth_scale": float(sc[i]["depth_scale"])}
    # every image (and depth image, for VSD) must have the camera's size: a depth image at
    # half size would make VSD compare the wrong pixels (unreadable RGB: skipped and counted)
    from ..data.validate import check_split_image_sizes

    files = [(bop.rgb_path(root, cfg.split, s, i), "rgb") for s, i in images]
    if cfg.vsd:
        files += [(bop.depth_path(root, cfg.split, s, i), "depth") for s, i in images]
    check_split_image_sizes(root, cfg.split, files, skip_unreadable=True)
    return {"targets": targets, "images": images, "gts": gts, "cams": cams,
            "obj_ids": sorted({t["obj_id"] for t in targets}), "notes": notes}


def metric_models(root, obj_ids, max_sym_disc_step: float = 0.01):
    """``(models for the metrics (mm), trimeshes (m))`` of the objects: models for
    :func:`mrpe_dr.metrics.scores.evaluate_split` are ``{pts (N,3) mm, diameter mm, syms,
    symmetric}``; ``symmetric`` is True when models_info lists any symmetry (ADD-S then)."""
    import trimesh

    infos = bop.load_models_info(bop.models_info_path(root))
    models, meshes = {}, {}
    for o in obj_ids:
        if o not in infos:
            raise bop.BopError(f"object {o} is a target but has no entry (models_info.json has "
                               f"{sorted(infos)})", bop.models_info_path(root), "obj_id")
        info = infos[o]
        m = bop.load_model(root, o)
        syms = bop.get_symmetry_transformations(info, max_sym_disc_step)
        models[o] = {"pts": m["pts"] * MM, "diameter": float(info["diameter"]), "syms": syms,
                     "symmetric": bool(info.get("symmetries_discrete"))
                     or bool(info.get("symmetries_continuous"))}
        meshes[o] = trimesh.Trimesh(m["pts"], m["faces"], process=False)
    return models, meshes


def _valid_gt_ids(im_gts, im_targets) -> list[int]:
    from ..metrics.scores import gt_valid_mask

    mask = gt_valid_mask(im_gts, im_targets)
    return [g for g, ok in enumerate(mask) if ok]


def gt_boxes(im_gts, im_targets, jitter: float = 0.0, rng: np.random.Generator | None = None):
    """GT detections of one image: ``([dict(obj_id, bbox, score, gt_idx)], n_empty)``: the
    ``bbox_visib`` of the valid GT instances of the target objects (``inst_count`` most visible
    per object), ``score = visib_fract``; boxes with zero size (fully occluded) are counted in
    ``n_empty``. ``jitter > 0`` perturbs centre and size (module docstring)."""
    dets, n_empty = [], 0
    for g in _valid_gt_ids(im_gts, im_targets):
        gt = im_gts[g]
        bb = gt.get("bbox_visib")
        if bb is None or bb[2] <= 0 or bb[3] <= 0:
            n_empty += 1
            continue
        x, y, w, h = (float(v) for v in bb)
        if jitter > 0:
            if rng is None:
                raise ValueError("gt_boxes: jitter > 0 needs a random generator")
            dx, dy, sw, sh = rng.uniform(-jitter, jitter, 4)
            cx, cy = x + 0.5 * w + dx * w, y + 0.5 * h + dy * h
            w, h = w * (1 + sw), h * (1 + sh)
            x, y = cx - 0.5 * w, cy - 0.5 * h
        vf = gt.get("visib_fract")
        dets.append({"obj_id": int(gt["obj_id"]), "bbox": [x, y, w, h],
                     "score": 1.0 if vf is None else float(vf), "gt_idx": g})
    return dets, n_empty


def select_detections(dets, im_targets, known, per_target: int = -1):
    """Detections of one image to estimate: drop unknown objects and non-targets, keep the best
    ``per_target`` by score per object (-1: the target's inst_count, 0: all). Returns
    ``(kept, Counter of skip reasons)``."""
    skipped = Counter()
    by_obj = defaultdict(list)
    for d in dets:
        o = int(d["obj_id"])
        if o not in known:
            skipped["unknown_object"] += 1
        elif o not in im_targets:
            skipped["detection_not_a_target"] += 1
        else:
            by_obj[o].append(d)
    kept = []
    for o, lst in by_obj.items():
        lst = sorted(lst, key=lambda d: -float(d["score"]))
        n = int(im_targets[o]["inst_count"]) if per_target < 0 else (per_target or len(lst))
        if len(lst) > n:
            skipped["detection_beyond_per_target"] += len(lst) - n
        kept += lst[:n]
    return kept, skipped


def _im_targets(targets):
    out = defaultdict(dict)
    for t in targets:
        out[(t["scene_id"], t["im_id"])][t["obj_id"]] = t
    return out


def _gts_mm(gts):
    return {k: [{"obj_id": g["obj_id"], "R": g["R"], "t": g["t"] * MM,
                 "visib_fract": g["visib_fract"]} for g in v] for k, v in gts.items()}


def _rows_mm(rows):
    return [{"scene_id": r["scene_id"], "im_id": r["im_id"], "obj_id": r["obj_id"],
             "score": r["score"], "R": np.asarray(r["R"], np.float64),
             "t": np.asarray(r["t"], np.float64) * MM} for r in rows]


def _is_rotation(R) -> bool:
    """Whether ``R`` is scored as a rotation: as bop_toolkit, float noise in the orthonormality
    is accepted (:mod:`mrpe_dr.data.validate`)."""
    from ..data.validate import rotation_problem

    return rotation_problem(R) is None



def _image_width(cfg, split) -> float:
    """The image width for the MSPD normalisation: camera.json's, else the first readable target
    image's (an unreadable one is skipped and counted elsewhere), else BOP's 640."""
    from ..data.validate import image_size

    cam_json = bop.camera_path(cfg.dataset)
    if os.path.isfile(cam_json):
        return float(bop.load_camera_json(cam_json)["width"])
    for s, i in split["images"]:
        try:
            return float(image_size(bop.rgb_path(cfg.dataset, cfg.split, s, i))[0])
        except bop.BopError:
            continue
    return 640.0


def _cameras(cfg, split, want_depth: bool, notes: list):
    cams = {}
    missing = []
    for (s, i), c in split["cams"].items():
        entry = {"K": c["K"]}
        if want_depth:
            p = bop.depth_path(cfg.dataset, cfg.split, s, i)
            if os.path.isfile(p):
                entry["depth"] = (lambda p=p, ds=c["depth_scale"]:
                                  bop.load_depth(p, ds).astype(np.float64) * MM)
            else:
                missing.append((s, i))
        cams[(s, i)] = entry
    if want_depth and missing:
        folder = os.path.join(bop.split_dir(cfg.dataset, cfg.split), f"{missing[0][0]:06d}", "depth")
        notes.append(f"VSD skipped: {len(missing)} target image(s) have no depth image (first: "
                     f"{bop.depth_path(cfg.dataset, cfg.split, *missing[0])}; folder {folder})")
        for e in cams.values():
            e.pop("depth", None)
        return cams, False
    return cams, want_depth


def _render_depth_fn(renderer):
    """``render_depth`` for VSD. A rotation with float noise (scored as it is, as bop_toolkit
    does) is rendered with its nearest rotation, which the rigid renderer needs; at the noise of
    the BOP ground truth (1e-2) the depth differs by less than 1 % of the object radius."""
    from ..data.validate import nearest_rotation

    def render_depth(obj_id, R, t_mm, K, H, W):
        r = renderer.render([int(obj_id)], nearest_rotation(R).reshape(1, 3, 3),
                            np.asarray(t_mm, np.float64).reshape(1, 3) / MM,
                            np.asarray(K, np.float64), int(H), int(W))
        return r["depth"][0, 0].numpy().astype(np.float64) * MM
    return render_depth



# ----------------------------------------------------------------------------------------------
# the diagnostics' inputs (eval-features, eval-refine): a checkpoint on a dataset's crops
# ----------------------------------------------------------------------------------------------

def model_on_dataset(checkpoint, dataset):
    """``(ck, obj_ids, infos, model)``: the checkpoint, its objects, the dataset's models_info and
    the network (eval mode), after checking that the dataset holds the checkpoint's objects
    (CheckpointError naming both otherwise)."""
    from ..checkpoint import build_model, check_objects, load_checkpoint

    ck = load_checkpoint(checkpoint)
    obj_ids = [int(o) for o in ck["obj_ids"]]
    infos = bop.load_models_info(bop.models_info_path(dataset))
    check_objects(ck, [o for o in obj_ids if o in infos], f"dataset {dataset}")
    return ck, obj_ids, infos, build_model(ck).eval()


def sampled_crops(dataset, split, obj_ids, input_size: int, min_visib: float, scene_ids=None,
                  max_items: int = 0, keep_objs=None, what: str = ""):
    """``(ds, idx)``: the split's test crops (:class:`~mrpe_dr.data.dataset.QueryCropDataset`,
    ``train=False``) of the objects ``keep_objs`` (default: all of ``obj_ids``) in the scenes
    ``scene_ids`` (default: all), and at most ``max_items`` of their indices drawn with seed 0
    (sorted; 0: all). BopError, naming ``what`` and the filters, when no crop is left."""
    from ..data.dataset import QueryCropDataset

    ds = QueryCropDataset(dataset, split, obj_ids, input_size=input_size,
                          min_visib_fract=min_visib, train=False)
    keep = set(int(o) for o in (obj_ids if keep_objs is None else keep_objs))
    scenes = set(int(s) for s in scene_ids) if scene_ids else None
    ds.items = [it for it in ds.items
                if it["obj_id"] in keep and (scenes is None or it["scene_id"] in scenes)]
    if not ds.items:
        of = f" of the checkpoint's {what}" if what else ""
        where = f" in scenes {list(scene_ids)}" if scene_ids else ""
        raise bop.BopError(f"{bop.split_dir(dataset, split)}: no instance{of}{where} with "
                           f"visib_fract >= {min_visib}")
    idx = list(range(len(ds)))
    if max_items and len(idx) > max_items:
        idx = sorted(np.random.default_rng(0).choice(len(idx), max_items, replace=False).tolist())
    return ds, idx
