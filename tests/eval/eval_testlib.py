"""Helpers of the eval tests: a tiny BOP dataset (test + train_pbr), GT rows, untrained checkpoints.

The dataset is rendered with our FeatureRenderer: two objects, an asymmetric 'L' of boxes (id 1)
and a cylinder (id 2, declared continuously symmetric about z in models_info.json); images
160x120 whose object pixels are coloured by their normalised coordinates ``(p_n + 1) / 2`` (the
visible part), noise elsewhere; exact ``mask/``, ``mask_visib/`` (other instances occlude: a
z-buffer of the instances rendered alone),
``depth/`` (closest surface, ``depth_scale`` 0.1 so that a reader ignoring it fails VSD),
``scene_gt(_info).json``, ``scene_camera.json``, ``camera.json`` and ``test_targets_bop19.json``
(every instance is a target). The test split has 4 images in 2 scenes and 8 targets; scene 2
holds two instances of object 1.
"""

from __future__ import annotations

import mrpe_dr  # noqa: F401

import numpy as np
import torch
import trimesh

from mrpe_dr.data import bop
from mrpe_dr.geometry.rotations import random_rotations

W, H, F = 160, 120, 220.0
K = np.array([[F, 0, W / 2], [0, F, H / 2], [0, 0, 1.0]])
DEPTH_SCALE = 0.1

# (obj_id, t) of each instance, per (scene, image)
TEST_LAYOUT = {
    (1, 0): [(1, (-0.05, 0.0, 0.40)), (2, (0.055, 0.005, 0.42))],
    (1, 1): [(1, (-0.03, 0.0, 0.42)), (2, (-0.005, 0.01, 0.33))],
    (1, 2): [(1, (0.0, 0.0, 0.40))],
    (2, 0): [(1, (-0.055, -0.015, 0.42)), (1, (0.055, -0.015, 0.45)), (2, (0.0, 0.04, 0.40))],
}
N_TARGETS = sum(len(v) for v in TEST_LAYOUT.values())


def eval_meshes() -> dict[int, trimesh.Trimesh]:
    a = trimesh.creation.box([0.06, 0.02, 0.025])
    b = trimesh.creation.box([0.02, 0.045, 0.025]).apply_translation([0.02, 0.03, 0.0])
    c = trimesh.creation.box([0.015, 0.015, 0.015]).apply_translation([-0.02, 0.0, 0.018])
    obj1 = trimesh.util.concatenate([a, b, c])
    obj2 = trimesh.creation.cylinder(radius=0.02, height=0.05, sections=24)
    return {1: obj1, 2: obj2}


def _bbox(mask):
    ys, xs = np.nonzero(mask)
    if len(xs) == 0:
        return [-1, -1, -1, -1]
    return [int(xs.min()), int(ys.min()), int(xs.max() - xs.min() + 1), int(ys.max() - ys.min() + 1)]


def _write_split(root, renderer, split, layout, seed):
    g = torch.Generator().manual_seed(seed)
    rng = np.random.default_rng(seed)
    by_scene: dict[int, dict] = {}
    for (sid, im), insts in sorted(layout.items()):
        ids = [o for o, _ in insts]
        R = random_rotations(len(ids), dtype=torch.float64, generator=g).numpy()
        t = np.array([tt for _, tt in insts], np.float64)
        out = renderer.render(torch.tensor(ids), torch.from_numpy(R), torch.from_numpy(t),
                              torch.from_numpy(K), H, W)
        # modal masks from the depth of every instance rendered alone (a z-buffer)
        dep = out["depth"][:, 0].numpy().astype(np.float64)
        dep = np.where(out["mask"][:, 0].numpy() > 0.5, dep, np.inf)
        front = dep.argmin(0)
        rgb = (rng.random((H, W, 3)) * 80 + 60).astype(np.uint8)
        depth = np.zeros((H, W))
        gts, infos = [], []
        for k, o in enumerate(ids):
            m_all = out["mask"][k, 0].numpy() > 0.5
            m_vis = m_all & (front == k)
            col = (out["coords"][k].numpy().transpose(1, 2, 0) + 1) * 0.5 * 255 + 0.5
            rgb[m_vis] = np.clip(col[m_vis], 0, 255).astype(np.uint8)
            d = out["depth"][k, 0].numpy()
            depth[m_vis] = d[m_vis]
            bop.save_mask(bop.mask_path(root, split, sid, im, k), m_all)
            bop.save_mask(bop.mask_visib_path(root, split, sid, im, k), m_vis)
            n_all, n_vis = int(m_all.sum()), int(m_vis.sum())
            infos.append({"bbox_obj": _bbox(m_all), "bbox_visib": _bbox(m_vis),
                          "px_count_all": n_all, "px_count_valid": n_all,
                          "px_count_visib": n_vis, "visib_fract": n_vis / max(n_all, 1)})
            gts.append({"obj_id": o, "cam_R_m2c": R[k], "cam_t_m2c": t[k]})
        bop.save_image(bop.rgb_path(root, split, sid, im, ".png"), rgb)
        bop.save_depth(bop.depth_path(root, split, sid, im), depth, DEPTH_SCALE)
        sc = by_scene.setdefault(sid, {"cam": {}, "gt": {}, "info": {}})
        sc["cam"][im] = {"cam_K": K, "depth_scale": DEPTH_SCALE}
        sc["gt"][im], sc["info"][im] = gts, infos
    for sid, sc in by_scene.items():
        bop.save_scene_camera(bop.scene_camera_path(root, split, sid), sc["cam"])
        bop.save_scene_gt(bop.scene_gt_path(root, split, sid), sc["gt"])
        bop.save_scene_gt_info(bop.scene_gt_info_path(root, split, sid), sc["info"])


def build_tiny_dataset(root) -> dict:
    """Write the dataset under ``root`` (see the module docstring)."""
    from mrpe_dr.render import FeatureRenderer

    meshes = eval_meshes()
    infos = {}
    for o, m in meshes.items():
        bop.write_ply(bop.model_path(root, o), m.vertices, m.faces)
        sym = [{"axis": [0, 0, 1], "offset": [0, 0, 0]}] if o == 2 else None
        infos[o] = bop.compute_model_info(np.asarray(m.vertices), symmetries_continuous=sym)
    bop.save_models_info(bop.models_info_path(root), infos)
    bop.save_camera_json(bop.camera_path(root), K, W, H, DEPTH_SCALE)
    renderer = FeatureRenderer(meshes)
    _write_split(root, renderer, "test", TEST_LAYOUT, seed=1)
    train = {(0, i): [(1, (-0.06, 0.0, 0.42)), (2, (0.06, 0.0, 0.42))] for i in range(6)}
    _write_split(root, renderer, "train_pbr", train, seed=2)
    targets = []
    for (sid, im), insts in sorted(TEST_LAYOUT.items()):
        cnt: dict[int, int] = {}
        for o, _ in insts:
            cnt[o] = cnt.get(o, 0) + 1
        targets += [{"scene_id": sid, "im_id": im, "obj_id": o, "inst_count": n}
                    for o, n in sorted(cnt.items())]
    bop.save_test_targets(bop.test_targets_path(root), targets)
    return {"root": str(root), "meshes": meshes, "renderer": renderer}


def gt_rows(root, split="test", time_per_image=0.25):
    """The ground truth of the split as result rows (metres), ``time`` per image."""
    rows = []
    for sid in bop.list_scenes(root, split):
        gts = bop.load_scene_gt(bop.scene_gt_path(root, split, sid))
        for im, lst in gts.items():
            for g in lst:
                rows.append({"scene_id": sid, "im_id": im, "obj_id": g["obj_id"], "score": 1.0,
                             "R": g["cam_R_m2c"], "t": g["cam_t_m2c"], "time": time_per_image})
    return rows


def tiny_model_config(n_objects: int, n_freqs: int = 3, feature: str = "pe"):
    from mrpe_dr.model import MRPEConfig
    from mrpe_dr.model.extractor import ExtractorConfig
    from mrpe_dr.model.heads import PoseHeadConfig

    return MRPEConfig(extractor=ExtractorConfig(widths=(8, 8, 8, 8), decoder_widths=(8,) * 6,
                                                input_size=128, n_objects=n_objects,
                                                n_freqs=n_freqs, embed_dim=8, feature=feature),
                      head=PoseHeadConfig(conv_widths=(8, 8, 8), fc_dims=(16, 16), groups=4))


def make_checkpoint(path, obj_ids, refs_dir, dataset, seed=0):
    """A freshly initialised (untrained) MRPE saved as an mrpe_dr checkpoint (``obj_ids`` in
    the order of its class embedding)."""
    from mrpe_dr.checkpoint import save_checkpoint
    from mrpe_dr.config import to_dict
    from mrpe_dr.model import MRPE

    torch.manual_seed(seed)
    cfg = tiny_model_config(len(obj_ids))
    model = MRPE(cfg)
    # the heads' output layers start at zero (identity updates); small random weights make every
    # stage move the pose, so that the stages of the tests differ
    with torch.no_grad():
        for head in (model.multi_head, model.single_head):
            for lin in (head.rot, head.xyz):
                lin.weight.normal_(0.0, 0.02)
    save_checkpoint(path, {"model": model.state_dict(), "model_config": to_dict(cfg),
                           "obj_ids": list(obj_ids), "n_freqs": cfg.extractor.n_freqs,
                           "feature": cfg.extractor.feature, "refs_dir": str(refs_dir),
                           "dataset": str(dataset), "config": {}, "step": 0})
    return path


def build_tiny_refs(dataset_root, out):
    """References (M = 2, N = 3) of the tiny dataset's train_pbr split in ``out``."""
    from mrpe_dr.refs.render_refs import RefsConfig, build_references

    build_references(RefsConfig(dataset=str(dataset_root), split="train_pbr", out=str(out),
                                num_refs=2, n_freqs=3, contact_sheet=False, progress=False))
    return out

