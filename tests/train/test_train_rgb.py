"""The 'rgb' geometric feature end to end: training targets are the models' colours, the
checkpoint loads into the estimator and the feature report; colourless models are refused."""

from __future__ import annotations

import math
import shutil

import numpy as np
import pytest

from mrpe_dr.config import load_config
from mrpe_dr.data import bop
from mrpe_dr.train import TrainConfig, Trainer

from test_train import TINY


@pytest.fixture(scope="module")
def coloured_ds(tiny_ds, tmp_path_factory):
    """The tiny dataset with vertex colours in its models (colour = normalized position)."""
    root = tmp_path_factory.mktemp("rgb_bop") / "ds"
    shutil.copytree(tiny_ds["root"], root)
    for o in (1, 2):
        m = bop.read_ply(bop.model_path(root, o))
        v = m["pts"]
        col = ((v - v.min(0)) / np.ptp(v, 0) * 255).round().astype(np.uint8)
        bop.write_ply(bop.model_path(root, o), v, m["faces"], colors=col)
    return str(root)


def _cfg(root, refs, out, extra=()):
    return load_config(TrainConfig, None, [f"out={out}", f"data.dataset={root}", f"data.refs={refs}",
                                           "model.extractor.feature=rgb"] + TINY + list(extra))


def test_rgb_training_targets_estimator_and_feature_report(coloured_ds, tiny_refs, tmp_path):
    cfg = _cfg(coloured_ds, tiny_refs, tmp_path / "run", ["optim.steps=2", "optim.batch_size=2",
                                                            "log_every=1", "ckpt_every=1"])
    tr = Trainer(cfg)
    assert tr.refs.color is not None and tr.refs.color.shape[2] == 3
    batch = next(iter(tr.loader(0)))
    gt = tr.render(batch["obj_id"], batch["R"], batch["t"], batch["K"], 64, 64)
    # the target is 2 c - 1 with c the colour of the rendered point (nearest vertex)
    G = tr.model.encode(gt["coords"], gt["mask"], batch["R"], batch["K"], gt["color"])
    m = gt["mask"][:, 0] > 0.5
    for k, o in enumerate(batch["obj_id"].tolist()):
        c, s = tr.renderer.norm_params[o]
        v = bop.read_ply(bop.model_path(coloured_ds, o))["pts"]
        p = gt["coords"][k].double().numpy().transpose(1, 2, 0) * float(s) + np.asarray(c)
        want = 2 * (p - v.min(0)) / np.ptp(v, 0) - 1
        got = G[k].numpy().transpose(1, 2, 0)
        assert np.abs(got[m[k].numpy()] - want[m[k].numpy()]).mean() < 0.15
    tr.run()
    ck = tmp_path / "run" / "last.pt"
    assert ck.exists()

    from mrpe_dr.infer.estimator import PoseEstimator

    est = PoseEstimator.from_checkpoint(ck, coloured_ds)
    assert est.refs.color is not None
    gts = bop.load_scene_gt(bop.scene_gt_path(coloured_ds, "test", 1))[0]
    infos = bop.load_scene_gt_info(bop.scene_gt_info_path(coloured_ds, "test", 1))[0]
    rgb = bop.load_image(bop.rgb_path(coloured_ds, "test", 1, 0))
    K = bop.load_scene_camera(bop.scene_camera_path(coloured_ds, "test", 1))[0]["cam_K"]
    dets = [{"obj_id": g["obj_id"], "bbox": inf["bbox_visib"], "score": 1.0} for g, inf in zip(gts, infos)]
    res = est.estimate(rgb, K, dets)
    assert len(res) == len(dets) and all(r is not None and np.isfinite(r["t"]).all() for r in res)
    with pytest.raises(ValueError, match="coordinate feature"):
        PoseEstimator.from_checkpoint(ck, coloured_ds, method="pnp")

    from mrpe_dr.eval import features as ef

    rep, _ = ef.evaluate_features(ck, coloured_ds, progress=False)
    assert math.isnan(rep["all"]["coord_err_mm"]) and 0 <= rep["all"]["rgb_l1"] <= 2


def test_rgb_needs_coloured_models(tiny_ds, tiny_refs, tmp_path):
    with pytest.raises(bop.BopError, match="needs vertex colours"):
        Trainer(_cfg(tiny_ds["root"], tiny_refs, tmp_path / "run"))
