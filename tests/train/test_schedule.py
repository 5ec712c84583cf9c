"""Training schedule: the time-budget cosine, the extractor warm-up and heads-tail switches,
stopping on budget."""

import json
import math

import pytest
import torch

from mrpe_dr.config import ConfigError, load_config
from mrpe_dr.train import OptimConfig, TrainConfig, Trainer, lr_factor

from test_train import TINY


def test_lr_factor_hand_worked():
    cfg = OptimConfig(lr=1.0, steps=110, warmup_steps=10, min_lr_ratio=0.0)
    assert lr_factor(cfg, 0) == pytest.approx(1 / 11)
    assert lr_factor(cfg, 9) == pytest.approx(10 / 11)
    assert lr_factor(cfg, 10) == pytest.approx(1.0)           # cosine starts at 1
    assert lr_factor(cfg, 60) == pytest.approx(0.5)           # half way: (1 + cos(pi/2)) / 2
    assert lr_factor(cfg, 110) == pytest.approx(0.0)
    # by time: the step does not matter after the warm-up, the elapsed share does
    assert lr_factor(cfg, 11, time_frac=0.5) == pytest.approx(0.5)
    assert lr_factor(cfg, 100, time_frac=0.25) == pytest.approx(0.5 * (1 + math.cos(math.pi / 4)))
    assert lr_factor(cfg, 5, time_frac=0.9) == pytest.approx(6 / 11)  # still warming up
    cfg.min_lr_ratio = 0.01
    assert lr_factor(cfg, 500, time_frac=2.0) == pytest.approx(0.01)  # clamped


def _trainer(tiny_ds, tiny_refs, out, extra):
    cfg = load_config(TrainConfig, None, [f"out={out}", f"data.dataset={tiny_ds['root']}",
                                          f"data.refs={tiny_refs}"] + TINY + list(extra))
    return Trainer(cfg)


def test_extractor_warmup_trains_only_the_extractor(tiny_ds, tiny_refs, tmp_path):
    tr = _trainer(tiny_ds, tiny_refs, tmp_path / "w", [
        "optim.steps=4", "optim.batch_size=2", "optim.extractor_warmup=0.5", "optim.warmup_steps=0",
        "log_every=1", "ckpt_every=100"])
    heads0 = {k: v.clone() for k, v in tr.model.state_dict().items() if k.startswith(("multi_head", "single_head"))}
    ext0 = {k: v.clone() for k, v in tr.model.extractor.state_dict().items()}
    it = iter(tr.loader(0))
    assert tr.in_extractor_warmup()
    parts = tr.train_step(next(it))
    tr.step = 1
    assert parts["pose_candidates"] == 0.0 and parts["pose_refined"] == 0.0 and parts["feat"] > 0
    assert all(torch.equal(v, heads0[k]) for k, v in tr.model.state_dict().items()
               if k.startswith(("multi_head", "single_head")))
    assert any(not torch.equal(v, ext0[k]) for k, v in tr.model.extractor.state_dict().items())
    tr.step = 2                                                  # 2 / 4 = 0.5: joint from here
    assert not tr.in_extractor_warmup()
    parts = tr.train_step(next(it))
    assert parts["pose_candidates"] > 0 and parts["pose_refined"] > 0


def test_heads_tail_trains_only_the_heads(tiny_ds, tiny_refs, tmp_path):
    tr = _trainer(tiny_ds, tiny_refs, tmp_path / "h", [
        "optim.steps=4", "optim.batch_size=2", "optim.heads_tail=0.5", "optim.warmup_steps=0",
        "log_every=1", "ckpt_every=100"])
    tr.model.train()
    it = iter(tr.loader(0))
    tr.step = 1                                                  # 1 / 4 < 0.5: joint
    assert not tr.in_heads_tail()
    ext0 = {k: v.clone() for k, v in tr.model.extractor.state_dict().items()}
    parts = tr.train_step(next(it))
    assert parts["grad_norm_extractor"] > 0
    assert any(not torch.equal(v, ext0[k]) for k, v in tr.model.extractor.state_dict().items())
    tr.step = 2                                                  # 2 / 4 = 0.5: heads alone from here
    assert tr.in_heads_tail()
    ext1 = {k: v.clone() for k, v in tr.model.extractor.state_dict().items()}
    heads1 = {k: v.clone() for k, v in tr.model.state_dict().items() if k.startswith(("multi_head", "single_head"))}
    parts = tr.train_step(next(it))
    assert parts["pose_candidates"] > 0 and parts["pose_refined"] > 0 and parts["feat"] > 0
    assert parts["grad_norm_extractor"] == 0 and parts["grad_norm_heads"] > 0
    # weights and BatchNorm statistics alike: the extractor is frozen
    assert all(torch.equal(v, ext1[k]) for k, v in tr.model.extractor.state_dict().items())
    assert any(not torch.equal(v, heads1[k]) for k, v in tr.model.state_dict().items()
               if k.startswith(("multi_head", "single_head")))
    assert tr.model.training and all(m.training for m in tr.model.extractor.modules())


def test_eval_mode_restores_each_submodules_mode():
    from mrpe_dr.train.modes import eval_mode, freeze_batchnorm

    net = torch.nn.Sequential(torch.nn.Conv2d(1, 2, 1), torch.nn.BatchNorm2d(2))
    net.train()
    freeze_batchnorm(net)                                        # the BatchNorm in eval, the conv not
    with eval_mode(net):
        assert not any(m.training for m in net.modules())
    assert net.training and net[0].training and not net[1].training


def test_heads_tail_and_extractor_warmup_may_not_overlap(tmp_path):
    with pytest.raises(ConfigError, match="heads_tail"):
        load_config(TrainConfig, None, ["optim.extractor_warmup=0.6", "optim.heads_tail=0.5"])


def test_time_budget_stops_and_is_kept_in_the_checkpoint(tiny_ds, tiny_refs, tmp_path):
    # a fake clock: every step takes exactly 6 s, the budget is 0.5 min = 5 steps
    clock = {"t": 0.0}

    def fake():
        clock["t"] += 6.0  # read at the start and at the end of a step: dt = 6
        return clock["t"]
    out = tmp_path / "b"
    extra = ["optim.steps=1000", "optim.batch_size=2", "optim.time_budget_min=0.5",
             "optim.warmup_steps=0", "optim.min_lr_ratio=0.0", "log_every=1", "ckpt_every=100",
             "model.n_iters_train=0"]
    tr = _trainer(tiny_ds, tiny_refs, out, extra)
    tr.clock = fake
    tr.run()
    assert tr.step == 5 and tr.train_time == pytest.approx(30.0)
    rows = [json.loads(l) for l in (out / "log.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows] == [1, 2, 3, 4, 5]
    base = tr.cfg.optim.lr
    # the lr follows the elapsed share of the budget: after k steps, cos over k * 6 / 30
    for r in rows:
        want = base * 0.5 * (1 + math.cos(math.pi * min(1.0, r["step"] * 6 / 30)))
        assert r["lr"] == pytest.approx(want, abs=1e-9)
    from mrpe_dr.checkpoint import load_checkpoint
    assert load_checkpoint(out / "last.pt")["train_time_s"] == pytest.approx(30.0)
    # a resumed run with a larger budget continues from the spent time
    tr2 = _trainer(tiny_ds, tiny_refs, out, extra[:2] + ["optim.time_budget_min=0.7"] + extra[3:])
    tr2.clock = fake
    tr2.run()
    assert tr2.step == 7 and tr2.train_time == pytest.approx(42.0)


def test_pe_curriculum_weights_follow_the_progress(tiny_ds, tiny_refs, tmp_path):
    tr = _trainer(tiny_ds, tiny_refs, tmp_path / "c", [
        "optim.steps=10", "loss.pe_curriculum=0.5"])  # TINY: n_freqs 3, 2 ramped slots of 0.25
    tr.step = 0
    assert tr.feature_weights().tolist() == [1.0] * 6 + [0.0] * 12
    tr.step = 4  # progress 0.4: 2^1 full, 2^2 at (0.4 - 0.25) / 0.25 = 0.6
    assert tr.feature_weights().tolist() == pytest.approx([1.0] * 12 + [0.6] * 6)
    tr.step = 5
    assert tr.feature_weights().tolist() == [1.0] * 18
    plain = _trainer(tiny_ds, tiny_refs, tmp_path / "p", ["optim.steps=10"])
    assert plain.feature_weights() is None


def test_sym_canonical_renders_the_feature_target_at_the_canonical_pose(tiny_ds, tiny_refs, tmp_path):
    """loss.sym_canonical: the ground-truth features of the symmetric object (2, a continuous
    symmetry about z) are rendered at the member of its symmetry class closest to the identity, those
    of the asymmetric one at its pose; off, at the ground-truth pose."""
    from mrpe_dr.geometry import canonical_symmetric_pose

    for on in (False, True):
        tr = _trainer(tiny_ds, tiny_refs, tmp_path / f"s{on}", [
            "optim.steps=4", "optim.batch_size=4", "optim.warmup_steps=0", "log_every=1",
            "ckpt_every=100", f"loss.sym_canonical={str(on).lower()}"])
        seen = []
        render = tr.render

        def spy(obj_ids, R, t, K, h, w):
            seen.append((obj_ids.clone(), R.clone(), t.clone()))
            return render(obj_ids, R, t, K, h, w)

        tr.render = spy
        it = iter(tr.loader(0))
        batch = next(it)
        while len(set(batch["obj_id"].tolist())) < 2:
            batch = next(it)
        tr.train_step(batch)
        ids, R, t = seen[0]  # the first render is the feature target's
        assert torch.equal(ids, batch["obj_id"])
        oi = batch["obj_index"]
        R_c, t_c, idx = canonical_symmetric_pose(batch["R"], batch["t"], tr.sym_R[oi], tr.sym_t[oi])
        asym = batch["obj_id"] != 2
        assert bool((idx[asym] == 0).all()) and bool((idx[~asym] != 0).all())
        torch.testing.assert_close(R, R_c if on else batch["R"])
        torch.testing.assert_close(t, t_c if on else batch["t"])
