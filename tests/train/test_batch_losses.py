"""mrpe_dr.eval.losses: the loss of a batch measured without update equals the loss the training
step logs for it, the crops are spread over each object's instances, and the command reports
both sides per object with the instance-weighted mean over all."""

import json

import pytest
import torch

from mrpe_dr.checkpoint import save_checkpoint
from mrpe_dr.config import load_config
from mrpe_dr.eval import losses as el
from mrpe_dr.train import TrainConfig, Trainer

NOAUG = ["aug.occlusion=false", "aug.dzi=false", "aug.color=false"]


def _trainer(tiny_ds, tiny_refs, out, extra=()):
    from test_train import TINY

    cfg = load_config(TrainConfig, None, [f"out={out}", f"data.dataset={tiny_ds['root']}",
                                          f"data.refs={tiny_refs}", "optim.batch_size=2",
                                          "optim.steps=2", "optim.warmup_steps=0"]
                      + TINY + NOAUG + list(extra))
    return Trainer(cfg)


def test_batch_losses_equal_the_training_steps_log(tiny_ds, tiny_refs, tmp_path):
    tr = _trainer(tiny_ds, tiny_refs, tmp_path / "t")
    tr.model.train()
    batch = next(iter(tr.loader(0)))
    w0 = {k: v.clone() for k, v in tr.model.state_dict().items()}
    measured = tr.batch_losses(batch)
    # no update: only BatchNorm's running statistics move (train mode), no weight
    for k, v in tr.model.state_dict().items():
        if "running" not in k and "num_batches" not in k:
            assert torch.equal(v, w0[k]), k
    logged = tr.train_step(batch)                     # its parts are those before its update
    for k in ("total", "L_G", "L_E", "L_M", "pose_candidates", "pose_refined", "L_G_f0", "L_G_f2"):
        assert measured[k] == pytest.approx(logged[k], rel=1e-5, abs=1e-6), k
    assert measured["pose_refined"] > 0 and measured["L_G"] > 0


def test_spread_items_hand_worked():
    items = [{"obj_id": 1, "i": i} for i in range(10)] + [{"obj_id": 2, "i": 0}]
    out = el.spread_items(items, [1, 2, 3], 4)
    assert [it["i"] for it in out[1]] == [0, 3, 6, 9]            # linspace(0, 9, 4) rounded
    assert [it["i"] for it in out[2]] == [0]                     # fewer than 4: all
    assert 3 not in out                                          # no instance: left out
    assert len(el.spread_items(items, [1], 0)[1]) == 10          # 0: all


def test_command_reports_both_sides(tiny_ds, tiny_refs, tmp_path):
    tr = _trainer(tiny_ds, tiny_refs, tmp_path / "t")
    ck = save_checkpoint(tmp_path / "t" / "last.pt", tr.state())
    out = tmp_path / "rep"
    assert el.main(["--checkpoint", str(ck), "--per-object", "3", "--batch", "2",
                    "--out", str(out)]) == 0
    rep = json.loads((out / "losses.json").read_text())
    for side, split in (("train", "train_pbr"), ("held_out", "test")):
        r = rep[side]
        assert r["split"] == split and set(r["objects"]) == {"1", "2"}
        assert all(1 <= o["n"] <= 3 for o in r["objects"].values())
        assert r["n"] == sum(o["n"] for o in r["objects"].values())
        mean = sum(o["n"] * o["parts"]["total"] for o in r["objects"].values()) / r["n"]
        assert r["all"]["total"] == pytest.approx(mean)
    # the two sides are other crops: their losses differ
    assert rep["train"]["all"]["total"] != pytest.approx(rep["held_out"]["all"]["total"])
    md = (out / "losses.md").read_text()
    assert "| all |" in md and "pose_refined" in md


def test_checkpoint_without_config_is_a_clear_error(tiny_ckpt, tmp_path, capsys):
    assert el.main(["--checkpoint", str(tiny_ckpt), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert str(tiny_ckpt) in err and "config" in err
