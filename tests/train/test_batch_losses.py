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


def test_batch_losses_in_eval_mode_keep_the_training_iterations(tiny_ds, tiny_refs, tmp_path):
    tr = _trainer(tiny_ds, tiny_refs, tmp_path / "t", ["model.n_iters_train=2",
                                                       "model.n_iters_test=1"])
    tr.model.eval()
    parts = tr.batch_losses(next(iter(tr.loader(0))))
    assert {"pose_refined_1", "pose_refined_2"} <= set(parts) and "pose_refined_3" not in parts


def test_spread_items_hand_worked():
    items = [{"obj_id": 1, "i": i} for i in range(10)] + [{"obj_id": 2, "i": 0}]
    out = el.spread_items(items, [1, 2, 3], 4)
    assert [it["i"] for it in out[1]] == [0, 3, 6, 9]            # linspace(0, 9, 4) rounded
    assert [it["i"] for it in out[2]] == [0]                     # fewer than 4: all
    assert 3 not in out                                          # no instance: left out
    assert len(el.spread_items(items, [1], 0)[1]) == 10          # 0: all


def test_each_object_is_measured_on_its_own_crops_at_the_checkpoints_step(
        tiny_ds, tiny_refs, tmp_path, monkeypatch):
    tr = _trainer(tiny_ds, tiny_refs, tmp_path / "t", ["optim.steps=8"])
    tr.step = 6
    ck = save_checkpoint(tmp_path / "t" / "last.pt", tr.state())
    seen = []

    def fake(self, batch):  # a batch's "loss" is its object id; its size and the progress logged
        seen.append((len(batch["obj_id"]), self.progress(), not self.model.training))
        return {"total": float(batch["obj_id"].float().mean()), "n": float(len(batch["obj_id"]))}

    monkeypatch.setattr(Trainer, "batch_losses", fake)
    rep = el.run(ck, per_object=3, batch=2, bar=False)
    assert all(p == pytest.approx(6 / 8) and ev for _, p, ev in seen)  # step 6 of 8, eval mode
    for side in ("train", "held_out"):
        objs = rep[side]["objects"]
        assert set(objs) == {1, 2} and all(1 <= r["n"] <= 3 for r in objs.values())
        for o, r in objs.items():
            assert r["parts"]["total"] == pytest.approx(o)           # only object o's crops
            # batches of 2 and 1 (n = 3): the instance-weighted mean of the batch sizes
            if r["n"] == 3:
                assert r["parts"]["n"] == pytest.approx((2 * 2 + 1 * 1) / 3)
        assert rep[side]["all"]["total"] == pytest.approx(1.5)        # plain mean of 1 and 2
    assert sum(b for b, _, _ in seen) == sum(rep[s]["n"] for s in ("train", "held_out"))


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
        assert r["all"]["total"] > 0 and r["all"]["pose_refined"] > 0
    # the two sides are other crops: their losses differ
    assert rep["train"]["all"]["total"] != pytest.approx(rep["held_out"]["all"]["total"])
    md = (out / "losses.md").read_text()
    assert "| mean of 2 |" in md and "| 1 |" in md and "| 2 |" in md


def test_no_held_out_instance_is_a_clear_error(tiny_ds, tiny_refs, tmp_path, capsys):
    tr = _trainer(tiny_ds, tiny_refs, tmp_path / "t")
    ck = save_checkpoint(tmp_path / "t" / "last.pt", tr.state())
    assert el.main(["--checkpoint", str(ck), "--scene-ids", "99", "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert "test" in err and "99" in err and "no instance" in err


def test_checkpoint_without_config_is_a_clear_error(tiny_ckpt, tmp_path, capsys):
    assert el.main(["--checkpoint", str(tiny_ckpt), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert str(tiny_ckpt) in err and "config" in err
