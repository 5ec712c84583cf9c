"""Online training crops (mrpe_dr.synth.online): every crop checked against independent renders of
the same layout — the modal masks against the FeatureRenderer with every other surface as
occluder, the pose against the amodal silhouette at the crop intrinsics, the image against a crop
of the full path-traced image, visib_fract against the synthesizer's own gt_info; the dataset items
against QueryCropDataset's; a clear error for a dataset that cannot be rendered online; a short
training run with data.online=true."""

from __future__ import annotations

import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

import mrpe_dr  # noqa: F401  (select a usable libLLVM before Mitsuba / Dr.Jit)
from mrpe_dr.config import load_config
from mrpe_dr.data import bop
from mrpe_dr.geometry.camera import crop_image, crop_intrinsics
from mrpe_dr.synth import generate as G
from mrpe_dr.synth.engine import _Engine
from mrpe_dr.synth.online import CropRenderer, OnlineCropDataset, load_dataset_synth_config

sys.path.insert(0, str(Path(__file__).resolve().parent))
from test_generate import TINY, write_models  # noqa: E402

W, H = 320, 240


@pytest.fixture(scope="module")
def online_ds(tmp_path_factory):
    """A 4-image synthetic dataset (4 mesh objects, 320x240) with its synth_config.yaml."""
    md = write_models(tmp_path_factory.mktemp("online_models"))
    out = tmp_path_factory.mktemp("online") / "ds"
    cfg = load_config(G.SynthConfig, TINY, [
        f"out_dir={out}", f"objects=models_dir:{md}", f"camera.width={W}", f"camera.height={H}",
        "render.spp=2", "render.max_depth=2", "render.floor_texture_size=64",
        "render.env_texture_width=16", "splits=[train_pbr]", "train_pbr.num_images=4",
        "train_pbr.images_per_scene=4", "train_pbr.targets=[2,4]", "train_pbr.distractors=[1,2]",
        "distractor_bank=3", "max_tries=4", "contact_sheet_images=0", "seed=3"])
    res = G.generate(cfg, progress=False, log=lambda s: None)
    assert res["complete"]
    return out


@pytest.fixture(scope="module")
def renderer(online_ds):
    return CropRenderer(load_dataset_synth_config(online_ds))


@pytest.fixture(scope="module")
def engine(online_ds, renderer):
    return _Engine(renderer.cfg, renderer.objects)


@pytest.fixture(scope="module")
def samples(renderer):
    return [renderer.sample(np.random.default_rng(k), dzi_shift=0.1, dzi_scale=0.1)
            for k in range(6)]


def _occluded_modal(engine, L, i, K, n):
    """The FeatureRenderer's modal mask of target i of L at intrinsics K (n x n), with every other
    target, the distractors and the floor as occluders."""
    items = engine.annot.scene_items(L)
    oid, R, t = items[i]
    out = engine.annot.fr.render([oid], R[None], t[None], K, n, n,
                                 occluders=[[it for j, it in enumerate(items) if j != i]])
    return out["mask_visib"][0, 0].numpy() > 0.5, out["mask"][0, 0].numpy() > 0.5


def _target_index(s):
    L = s["layout"]
    return [k for k, p in enumerate(L.targets) if p.key == s["obj_id"]][0]


def _iou(a, b):
    return (a & b).sum() / max(1, (a | b).sum())


def test_modal_masks_match_an_independent_occluded_render(samples, engine):
    """Mask at the feature size and at the input size == the FeatureRenderer's modal mask at the
    crop intrinsics (another renderer, occluders explicit), inside the image."""
    for s in samples:
        L, i = s["layout"], _target_index(s)
        for n, m in ((64, s["mask_feat"]), (128, s["mask_in"])):
            K_c = crop_intrinsics(s["K"], s["box"], n)
            ref, _ = _occluded_modal(engine, L, i, K_c, n)
            u, v = np.meshgrid(np.arange(n) + 0.5, np.arange(n) + 0.5)
            A = s["K"] @ np.linalg.inv(K_c)
            x, y = A[0, 0] * u + A[0, 2], A[1, 1] * v + A[1, 2]
            ref &= (x >= 0) & (x < W) & (y >= 0) & (y < H)
            assert m.shape == (n, n) and ref.sum() > 20
            assert _iou(m > 0.5, ref) > 0.97, (n, _iou(m > 0.5, ref))


def test_pose_and_K_put_the_silhouette_on_the_mask(samples, engine):
    """The returned (R, t) rendered at the returned crop intrinsics covers the modal mask (what
    the training step does with them), and the visible object fills most of the crop."""
    for s in samples:
        K_f = crop_intrinsics(s["K"], s["box"], 64)
        out = engine.annot.fr.render([s["obj_id"]], s["R"][None], s["t"][None], K_f, 64, 64)
        amodal = out["mask"][0, 0].numpy() > 0.5
        m = s["mask_feat"] > 0.5
        assert (m & amodal).sum() >= 0.99 * m.sum()
        assert m.sum() >= 0.2 * amodal.sum()


def test_crop_image_matches_a_crop_of_the_full_render(samples, engine):
    """The online crop looks like the crop of the full 320x240 path-traced image of the same
    layout (compared after a blur, which removes the Monte Carlo noise): a crop rendered at the
    wrong place, flipped or without the scene would not correlate."""
    for s in samples:
        L = s["layout"]
        engine.mits.set_layout(L)
        full = G.MitsubaScene.expose(engine.mits.render_linear(1, spp=16), L.exposure)
        ref = crop_image(full, s["box"], 128).astype(np.float32) / 255.0
        on = s["rgb"]
        a = cv2.GaussianBlur(on, (0, 0), 3).ravel()
        b = cv2.GaussianBlur(ref, (0, 0), 3).ravel()
        corr = np.corrcoef(a, b)[0, 1]
        assert corr > 0.85, corr
        # exposure like the full image's: mean brightness within 25 %
        assert abs(on.mean() - ref.mean()) < 0.25 * ref.mean() + 0.02, (on.mean(), ref.mean())


def test_visib_fract_matches_the_synthesizers_gt_info(samples, engine, renderer):
    """visib_fract from the 64x64 grid == the generator's full-image value (BOP definition)."""
    for s in samples:
        L, i = s["layout"], _target_index(s)
        engine.mits.set_geometry(L)
        mask, visib, depth = engine.evaluate(L)
        info = engine.annot.gt_info(L, mask, visib, depth)[i]
        assert abs(s["visib_fract"] - info["visib_fract"]) < 0.06, (s["visib_fract"], info)
        assert s["visib_fract"] >= 0.2


def test_dataset_items_are_query_crop_items(online_ds):
    """Same keys, shapes and dtypes as QueryCropDataset; a pure function of (index, epoch)."""
    from mrpe_dr.data.dataset import QueryCropDataset

    ids = sorted(bop.load_models_info(bop.models_info_path(online_ds)))
    off = QueryCropDataset(online_ds, "train_pbr", ids, min_visib_fract=0.0)[0]
    ds = OnlineCropDataset(online_ds, ids)
    a, b, c = ds[(3, 0)], ds[(3, 0)], ds[(4, 0)]
    assert set(a) == set(off)
    for k in off:
        assert a[k].shape == off[k].shape and a[k].dtype == off[k].dtype, k
    for k in a:
        assert torch.equal(a[k], b[k]), k
    assert not torch.equal(a["image"], c["image"])
    assert 0.0 <= float(a["image"].min()) and float(a["image"].max()) <= 1.0
    assert int(a["obj_id"]) in ids and ids[int(a["obj_index"])] == int(a["obj_id"])


def test_clear_errors(online_ds, tmp_path):
    """A dataset without synth_config.yaml, or whose models are not the synthesizer's objects."""
    import shutil

    from mrpe_dr.synth.config import SynthError

    with pytest.raises(SynthError, match="synth_config.yaml: not found"):
        OnlineCropDataset(tmp_path, [1])
    bad = tmp_path / "bad"
    shutil.copytree(online_ds / "models", bad / "models")
    shutil.copy(online_ds / "synth_config.yaml", bad / "synth_config.yaml")
    infos = bop.load_models_info(bad / "models" / "models_info.json")
    infos[2]["diameter"] *= 1.5
    bop.save_models_info(bad / "models" / "models_info.json", infos)
    with pytest.raises(SynthError, match="obj_id 2 has diameter"):
        OnlineCropDataset(bad, [1, 2])


def test_training_with_online_crops(online_ds, tmp_path):
    """Three training steps on online crops: finite losses, and the run resumes."""
    from eval_testlib import build_tiny_refs  # tests/eval, on the path by tests/conftest.py

    from mrpe_dr.train import TrainConfig, Trainer

    refs = build_tiny_refs(online_ds, tmp_path / "refs")
    tiny = ["data.num_workers=0", "model.extractor.n_freqs=3",
            "model.extractor.widths=[16,16,16,16]",
            "model.extractor.decoder_widths=[16,16,16,16,16,16]", "model.extractor.embed_dim=8",
            "model.head.conv_widths=[16,16,16]", "model.head.fc_dims=[64,64]",
            "model.head.groups=4", "progress=false", "optim.batch_size=2", "log_every=1",
            "ckpt_every=1", "data.online=true", "data.online_spp=1"]
    cfg = load_config(TrainConfig, None, [f"out={tmp_path / 'run'}", f"data.dataset={online_ds}",
                                          f"data.refs={refs}", "optim.steps=2"] + tiny)
    last = Trainer(cfg).run()
    assert last["step"] == 2 and np.isfinite(last["total"])
    cfg = load_config(TrainConfig, None, [f"out={tmp_path / 'run'}", f"data.dataset={online_ds}",
                                          f"data.refs={refs}", "optim.steps=3"] + tiny)
    last = Trainer(cfg).run()
    assert last["step"] == 3 and np.isfinite(last["total"])
