"""Extractor-only training: how fast does G_q learn, without the pose heads? (a diagnostic)

    python bench/extractor_only.py [--dataset data/demo] [--feature pe|xyz|...] [--objs 4]
        [--steps 300] [--lr 4e-4] [--norm in|bn]

Trains only the feature extractor (the CPU default network at 128x128) with the feature losses
``lambda (L_G + L_E + L_M)`` on the dataset's ``train_pbr`` crops (dynamic zoom-in, colour
jitter; no occlusion paste), the GT features rendered by the FeatureRenderer at the crop
intrinsics, and every 100 steps prints, on 64 fixed test crops (eval mode): the mean L1 of G_q,
for PE the L1 per frequency, for xyz the L1 of ``gamma_5`` of the prediction per frequency
(one currency with the PE runs), and the modal-mask IoU. ``--objs`` restricts the objects (e.g.
one object, to separate "not enough samples per object" from "cannot learn"); ``--norm bn``
replaces the decoder's AdaIN/InstanceNorm by BatchNorm. Needs ``just demo``'s data (or any BOP
dataset with train_pbr and test). ~0.65 s per step on 2 cores.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from mrpe_dr.data.dataset import QueryCropDataset, collate  # noqa: E402
from mrpe_dr.geometry.camera import object_ray_directions  # noqa: E402
from mrpe_dr.geometry.encoding import positional_encoding_image  # noqa: E402
from mrpe_dr.model.extractor import ExtractorConfig, FeatureExtractor  # noqa: E402
from mrpe_dr.model.losses import feature_losses  # noqa: E402
from mrpe_dr.model.features import decode_geometry, encode_geometry, needs_rays  # noqa: E402
from mrpe_dr.render import FeatureRenderer  # noqa: E402
from mrpe_dr.data.meshes import load_meshes  # noqa: E402
from mrpe_dr.train import StepSampler  # noqa: E402


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter,
                                epilog=__doc__.split("\n\n", 2)[2])
    p.add_argument("--dataset", default="data/demo")
    p.add_argument("--feature", default="pe", choices=["pe", "xyz", "xyz_ray", "pe_ray"])
    p.add_argument("--n-freqs", type=int, default=5)
    p.add_argument("--objs", default="", help="comma-separated object ids (default: all)")
    p.add_argument("--steps", type=int, default=300)
    p.add_argument("--batch", type=int, default=16)
    p.add_argument("--lr", type=float, default=4e-4)
    p.add_argument("--norm", default="in", choices=["in", "bn"])
    p.add_argument("--name", default="run", help="label of the printed lines")
    a = p.parse_args(argv)
    torch.manual_seed(0)
    root = a.dataset
    from mrpe_dr.data import bop

    obj_ids = ([int(x) for x in a.objs.split(",")] if a.objs
               else sorted(bop.load_models_info(bop.models_info_path(root))))
    rend = FeatureRenderer(load_meshes(root, obj_ids))
    ds = QueryCropDataset(root, "train_pbr", obj_ids, min_visib_fract=0.2, train=True)
    te = QueryCropDataset(root, "test", obj_ids, train=False)
    ti = np.random.default_rng(0).choice(len(te), min(64, len(te)), replace=False)
    tb = collate([te[int(i)] for i in ti])
    tgt = rend.render(tb["obj_id"], tb["R"], tb["t"], tb["K"], 64, 64)
    cfg = ExtractorConfig(feature=a.feature, n_freqs=a.n_freqs, n_objects=len(obj_ids))
    net = FeatureExtractor(cfg)
    if a.norm == "bn":
        for d in net.dec:
            d.use_adain, d.norm = False, torch.nn.BatchNorm2d(d.conv.out_channels)
    opt = torch.optim.AdamW(net.parameters(), lr=a.lr, weight_decay=1e-4)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: min(1.0, (s + 1) / 50))

    def encode(r, b):
        rays = object_ray_directions(b["R"], b["K"], 64, 64) if needs_rays(a.feature) else None
        return encode_geometry(r["coords"], r["mask"], a.feature, a.n_freqs, rays)

    def evaluate() -> dict:
        net.eval()
        with torch.no_grad():
            o = net(tb["image"], tb["obj_index"])
        net.train()
        m = tb["mask_visib"] * tgt["mask"]
        err = ((o["G"] - encode(tgt, tb)).abs() * m).sum((0, 2, 3)) / m.sum()
        res = {"L1": round(float(err.mean()), 4)}
        pe5 = positional_encoding_image(decode_geometry(o["G"], a.feature, a.n_freqs), m, 5)
        e5 = ((pe5 - positional_encoding_image(tgt["coords"], m, 5)).abs() * m).sum((0, 2, 3)) / m.sum()
        res["pe5_l1_per_freq"] = [round(float(x), 3) for x in e5.view(5, 6).mean(1)]
        pv, gv = o["mask_visib"] > 0.5, tb["mask_visib"] > 0.5
        res["iou_modal"] = round(float((pv & gv).sum() / (pv | gv).sum()), 3)
        return res

    loader = torch.utils.data.DataLoader(ds, batch_sampler=StepSampler(len(ds), a.batch, a.steps),
                                         collate_fn=collate, num_workers=1)
    t0 = time.time()
    for step, b in enumerate(loader, 1):
        gt = rend.render(b["obj_id"], b["R"], b["t"], b["K"], 64, 64)
        o = net(b["image"], b["obj_index"])
        modal = b["mask_visib"] * gt["mask"]
        L_G, L_E, L_M = feature_losses(o["G"], o["E"], o["mask_visib"], o["mask"], encode(gt, b),
                                       modal, gt["mask"])
        opt.zero_grad()
        (20 * (L_G + L_E + L_M)).backward()
        torch.nn.utils.clip_grad_norm_(net.parameters(), 10.0)
        opt.step()
        sched.step()
        if step % 100 == 0 or step == a.steps:
            r = evaluate()
            r.update(step=step, L_G_train=round(float(L_G.detach()), 4), s=round(time.time() - t0))
            print(a.name, json.dumps(r), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
