"""References from real-BOP-like ground truth: rotations orthonormal only to ~1e-2 (LM-O) are
rendered and stored as the nearest exact rotation instead of being refused by the renderer."""

import json

import numpy as np

from mrpe_dr.data import bop


def test_references_from_gt_rotations_with_1e_2_noise(ds_copy, tmp_path):
    from mrpe_dr.refs.render_refs import load_refs
    from mrpe_dr.refs.render_refs import RefsConfig, build_references

    rng = np.random.default_rng(0)
    for sid in bop.list_scenes(ds_copy, "train_pbr"):
        p = bop.scene_gt_path(ds_copy, "train_pbr", sid)
        gt = json.loads(open(p).read())
        for im, insts in gt.items():
            for g in insts:
                R = np.asarray(g["cam_R_m2c"], np.float64).reshape(3, 3)
                g["cam_R_m2c"] = (R + rng.uniform(-4e-3, 4e-3, (3, 3))).ravel().tolist()
        with open(p, "w") as f:
            json.dump(gt, f)
    out = tmp_path / "refs"
    build_references(RefsConfig(dataset=str(ds_copy), split="train_pbr", out=str(out), num_refs=2,
                                n_freqs=3, contact_sheet=False, progress=False))
    refs = load_refs(out, [1, 2])
    for o in (1, 2):
        R = np.asarray(refs[o]["R"], np.float64)
        err = np.abs(R @ np.swapaxes(R, -1, -2) - np.eye(3)).max()
        assert err < 1e-5, (o, err)
        assert float(np.asarray(refs[o]["mask_amodal"]).sum()) > 0
