"""The training program: the whole chain learns (overfit), exact resume, 2-process DDP."""

import math
import os
import socket
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from mrpe_dr.config import load_config
from mrpe_dr.train import StepSampler, TrainConfig, Trainer

REPO = Path(__file__).resolve().parents[2]

TINY = ["data.num_workers=0", "model.extractor.n_freqs=3",
        "model.extractor.widths=[16,16,16,16]", "model.extractor.decoder_widths=[16,16,16,16,16,16]",
        "model.extractor.embed_dim=8", "model.head.conv_widths=[16,16,16]",
        "model.head.fc_dims=[64,64]", "model.head.groups=4", "progress=false"]


def _cfg(ds, refs, out, extra):
    return load_config(TrainConfig, None, [f"out={out}", f"data.dataset={ds['root']}",
                                           f"data.refs={refs}"] + TINY + list(extra))


def test_step_sampler_is_a_pure_function_of_step():
    a = list(StepSampler(10, 4, 7, start=0, seed=3))
    b = list(StepSampler(10, 4, 7, start=4, seed=3))
    assert a[4:] == b
    # two ranks split each global batch without overlap
    r0 = list(StepSampler(16, 4, 2, seed=1, rank=0, world=2))
    r1 = list(StepSampler(16, 4, 2, seed=1, rank=1, world=2))
    for x, y in zip(r0, r1):
        assert not {i for i, _ in x} & {i for i, _ in y}


def test_overfit_few_samples(tiny_ds, tiny_refs, tmp_path):
    """A few hundred steps on 4 samples: grid loss near zero, refined poses within 0.1 d."""
    cfg = _cfg(tiny_ds, tiny_refs, tmp_path / "run", [
        "data.obj_ids=[1]", "data.max_samples=4", "aug.occlusion=false", "aug.dzi=false",
        "aug.color=false", "optim.steps=300", "optim.batch_size=4", "optim.lr=1e-3",
        "optim.warmup_steps=10", "log_every=50", "ckpt_every=1000"])
    torch.manual_seed(0)
    tr = Trainer(cfg)
    first = tr.train_step(next(iter(tr.loader(0))))
    tr.step = 1
    last = tr.run()
    assert last["pose_refined"] < 0.25 * first["pose_refined"]
    assert last["pose_refined_2"] < 0.03
    # the trained model, in eval mode, puts the 4 training samples within 0.1 d
    tr.model.eval()
    batch = next(iter(tr.loader(0)))
    with torch.no_grad():
        out = tr.model(batch["image"], batch["obj_index"], batch["K"], tr.refs,
                       render_fn=tr.render, n_iters=2)
    from mrpe_dr.data import bop
    pts = torch.tensor(bop.load_model(tiny_ds["root"], 1)["pts"], dtype=torch.float32)
    d = float(tr.diameters[0])
    for k in range(len(batch["R"])):
        p_e = pts @ out["R"][k].T + out["t"][k]
        p_g = pts @ batch["R"][k].T + batch["t"][k]
        add = float((p_e - p_g).norm(dim=1).mean())
        assert add < 0.1 * d, (k, add / d)
    # the medoid stage is worse than the refined one: refinement does something
    assert (out["t_m"] - batch["t"]).norm(dim=1).mean() >= (out["t"] - batch["t"]).norm(dim=1).mean() - 1e-4


class _Kill(Exception):
    pass


def test_resume_after_kill_matches_uninterrupted(tiny_ds, tiny_refs, tmp_path, monkeypatch):
    extra = ["optim.steps=6", "optim.batch_size=3", "ckpt_every=3", "log_every=1",
             "aug.occlusion_prob=1.0", "snapshot_every=2"]
    torch.manual_seed(123)
    full = Trainer(_cfg(tiny_ds, tiny_refs, tmp_path / "full", extra))
    full.run()
    ref = {k: v.clone() for k, v in full.model.state_dict().items()}

    killed = Trainer(_cfg(tiny_ds, tiny_refs, tmp_path / "killed", extra))
    orig = Trainer.train_step

    def dying(self, batch):
        if self.step == 4:
            raise _Kill()
        return orig(self, batch)
    monkeypatch.setattr(Trainer, "train_step", dying)
    with pytest.raises(_Kill):
        killed.run()
    monkeypatch.setattr(Trainer, "train_step", orig)
    torch.manual_seed(999)  # the global RNG must not matter
    resumed = Trainer(_cfg(tiny_ds, tiny_refs, tmp_path / "killed", extra))
    resumed.run()
    assert resumed.step == 6
    for k, v in resumed.model.state_dict().items():
        assert torch.allclose(v, ref[k], atol=1e-6, rtol=1e-5), k
    lines = (tmp_path / "killed" / "log.jsonl").read_text().splitlines()
    assert [int(__import__("json").loads(l)["step"]) for l in lines] == [1, 2, 3, 4, 5, 6]
    assert (tmp_path / "killed" / "loss.png").exists()
    assert (tmp_path / "killed" / "config.yaml").exists()
    # snapshots: weights only, at every 2 steps; the last one is the final model
    snaps = sorted(p.name for p in (tmp_path / "full" / "snapshots").iterdir())
    assert snaps == ["step_000002.pt", "step_000004.pt", "step_000006.pt"]
    from mrpe_dr.checkpoint import load_checkpoint
    snap = load_checkpoint(tmp_path / "full" / "snapshots" / "step_000006.pt")
    assert snap["step"] == 6 and "optimizer" not in snap and "scheduler" not in snap
    for k, v in snap["model"].items():
        assert torch.equal(v, ref[k]), k
    early = load_checkpoint(tmp_path / "full" / "snapshots" / "step_000002.pt")
    assert early["step"] == 2
    assert any(not torch.equal(v, ref[k]) for k, v in early["model"].items())
    # resuming with the other pose-head activation would load the weights into different maths:
    # the run identity refuses it
    from mrpe_dr.config import ConfigError
    other = Trainer(_cfg(tiny_ds, tiny_refs, tmp_path / "killed",
                         extra + ["optim.steps=8", "model.head.fc_activation=relu"]))
    with pytest.raises(ConfigError, match="fc_activation"):
        other.run()


_DDP_SCRIPT = r"""
import sys, torch
import mrpe_dr
from mrpe_dr.config import load_config
from mrpe_dr.train import TrainConfig, Trainer
cfg = load_config(TrainConfig, None, sys.argv[2:])
tr = Trainer(cfg)
tr.run()
torch.save(dict(tr.model.named_parameters()), sys.argv[1] + f"/rank{tr.rank}.pt")
"""


def test_two_process_gloo_keeps_replicas_identical(tiny_ds, tiny_refs, tmp_path):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    args = [f"out={tmp_path / 'ddp'}", f"data.dataset={tiny_ds['root']}", f"data.refs={tiny_refs}",
            "optim.steps=3", "optim.batch_size=2", "ckpt_every=3", "threads=1"] + TINY
    procs = []
    for rank in range(2):
        env = dict(os.environ, WORLD_SIZE="2", RANK=str(rank), LOCAL_RANK=str(rank),
                   MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), PYTHONPATH=str(REPO))
        procs.append(subprocess.Popen([sys.executable, "-c", _DDP_SCRIPT, str(tmp_path)] + args,
                                      env=env, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT))
    outs = [p.communicate(timeout=300)[0].decode() for p in procs]
    assert all(p.returncode == 0 for p in procs), outs
    a = torch.load(tmp_path / "rank0.pt")
    b = torch.load(tmp_path / "rank1.pt")
    # parameters (not BatchNorm running stats: DDP broadcasts those from rank 0 at every forward,
    # and rank 0 writes the checkpoint)
    init = dict(Trainer(_cfg(tiny_ds, tiny_refs, tmp_path / "init", ["optim.steps=1"])).model.named_parameters())
    moved = False
    for k in a:
        assert torch.equal(a[k], b[k]), k
        moved |= not torch.equal(a[k], init[k])
    assert moved
    assert (tmp_path / "ddp" / "last.pt").exists()


@pytest.mark.parametrize("train", [False, True])
def test_dataset_crop_matches_render_at_crop_K(tiny_ds, train, tmp_path):
    """The 64x64 crop K of an item renders the object exactly where its cropped mask is."""
    from mrpe_dr.data.dataset import QueryCropDataset, collate

    ds = QueryCropDataset(tiny_ds["root"], "train_pbr", [1, 2], train=train, min_visib_fract=0.9)
    b = collate([ds[(i, 0)] for i in range(len(ds))])
    r = tiny_ds["renderer"].render(b["obj_id"], b["R"], b["t"], b["K"], 64, 64)
    inter = (r["mask"] * b["mask_visib"]).sum((1, 2, 3))
    union = ((r["mask"] + b["mask_visib"]) > 0).float().sum((1, 2, 3))
    assert (inter / union).min() > 0.9
    # the input-size mask is the same crop at twice the resolution
    down = torch.nn.functional.avg_pool2d(b["mask_visib_in"], 2)
    assert ((down > 0.5).float() - b["mask_visib"]).abs().mean() < 0.02


def test_log_has_grad_norm_and_unweighted_frequency_losses(tiny_ds, tiny_refs, tmp_path):
    import json

    cfg = _cfg(tiny_ds, tiny_refs, tmp_path / "run", [
        "optim.steps=2", "optim.batch_size=2", "log_every=1", "loss.pe_freq_weights=[1,0,0]"])
    Trainer(cfg).run()
    rows = [json.loads(line) for line in (tmp_path / "run" / "log.jsonl").read_text().splitlines()]
    for r in rows:
        assert r["grad_norm"] > 0 and all(f"L_G_f{k}" in r and f"L_E_f{k}" in r for k in range(3))
        # the total is the norm of the extractor's and the heads' norms
        assert r["grad_norm_extractor"] > 0 and r["grad_norm_heads"] > 0
        assert abs(r["grad_norm"] - math.hypot(r["grad_norm_extractor"], r["grad_norm_heads"])) \
            < 1e-4 * r["grad_norm"]
        # the logged L_G is weighted (2^0 alone), the frequency columns are not
        assert abs(r["L_G"] - r["L_G_f0"]) < 1e-4
        assert r["L_G_f2"] > 0


def test_init_from_a_shared_run_expands_into_per_object_parts(tiny_ds, tiny_refs, tmp_path):
    from mrpe_dr.config import ConfigError

    base = ["optim.steps=1", "optim.batch_size=2", "ckpt_every=1"]
    shared = Trainer(_cfg(tiny_ds, tiny_refs, tmp_path / "shared", base))
    shared.run()
    warm = Trainer(_cfg(tiny_ds, tiny_refs, tmp_path / "tail", base + [
        "model.extractor.per_object=tail", f"init_from={tmp_path / 'shared' / 'last.pt'}"]))
    warm.init_weights(tmp_path / "shared" / "last.pt")
    sd, ref = warm.model.state_dict(), shared.model.state_dict()
    for o in range(len(warm.obj_ids)):
        assert torch.equal(sd[f"extractor.parts.{o}.out.weight"], ref["extractor.out.weight"])
    heads = [k for k in ref if k.startswith(("multi_head.", "single_head."))]
    assert heads and all(torch.equal(sd[k], ref[k]) for k in heads)
    wrong = Trainer(_cfg(tiny_ds, tiny_refs, tmp_path / "wide", base + [
        "model.extractor.decoder_widths=[16,16,16,16,16,24]"]))
    with pytest.raises(ConfigError, match="init_from"):
        wrong.init_weights(tmp_path / "shared" / "last.pt")


def test_heads_detach_features_keeps_pose_losses_off_the_extractor(tiny_ds, tiny_refs, tmp_path):
    cfg = _cfg(tiny_ds, tiny_refs, tmp_path / "run", [
        "optim.steps=1", "optim.batch_size=2", "model.heads_detach_features=true"])
    tr = Trainer(cfg)
    batch = next(iter(tr.loader(0)))
    out = tr.model(batch["image"], batch["obj_index"], batch["K"], tr.refs, render_fn=tr.render)
    pose = out["R_c"].sum() + out["t_c"].sum() + sum(R.sum() + t.sum() for R, t in out["refined"])
    pose.backward()
    assert all(p.grad is None for p in tr.model.extractor.parameters())
    assert any(p.grad is not None for p in tr.model.multi_head.parameters())


def _grads(*values):
    ps = [torch.nn.Parameter(torch.zeros(len(v), dtype=torch.float64)) for v in values]
    for p, v in zip(ps, values):
        p.grad = torch.tensor(v, dtype=torch.float64)
    return ps


@pytest.mark.parametrize("per_group", [False, True])
def test_clip_grad_norms_by_hand(per_group):
    from mrpe_dr.train.optim import clip_grad_norms

    # group a: (3, 4), norm 5; group b: (0, 12), norm 12; together 13
    a, b = _grads([3.0, 4.0]), _grads([0.0, 12.0])
    n = clip_grad_norms({"a": a, "b": b}, 6.5, per_group=per_group)
    assert n == pytest.approx({"total": 13.0, "a": 5.0, "b": 12.0})
    if per_group:  # a is under 6.5 and stays; b goes to norm 6.5
        assert a[0].grad.tolist() == pytest.approx([3.0, 4.0])
        assert b[0].grad.tolist() == pytest.approx([0.0, 6.5])
    else:  # one factor 6.5 / 13 = 0.5 for both
        assert a[0].grad.tolist() == pytest.approx([1.5, 2.0])
        assert b[0].grad.tolist() == pytest.approx([0.0, 6.0])


def test_clip_grad_norms_joint_equals_torch_and_measures_without_a_limit():
    from mrpe_dr.train.optim import clip_grad_norms

    g = torch.Generator().manual_seed(0)
    vals = [torch.randn(5, generator=g).tolist() for _ in range(4)]
    ours, ref = _grads(*vals), _grads(*vals)
    n = clip_grad_norms({"x": ours[:1], "y": ours[1:]}, 1.0)
    assert n["total"] == pytest.approx(float(torch.nn.utils.clip_grad_norm_(ref, 1.0)))
    for p, q in zip(ours, ref):
        assert torch.allclose(p.grad, q.grad)
    # a group without gradients counts 0; max_norm 0 changes nothing
    free = [torch.nn.Parameter(torch.zeros(2))]
    before = [p.grad.clone() for p in ours]
    n = clip_grad_norms({"x": ours, "none": free}, 0.0)
    assert n["none"] == 0.0 and n["total"] == pytest.approx(n["x"])
    assert all(torch.equal(p.grad, q) for p, q in zip(ours, before))


def test_optimizer_groups_by_hand():
    from mrpe_dr.train.optim import optimizer_groups

    a, b = [torch.nn.Parameter(torch.zeros(2))], [torch.nn.Parameter(torch.zeros(3))]
    one = optimizer_groups({"extractor": a, "heads": b}, 1e-3)
    assert len(one) == 1 and one[0]["lr"] == 1e-3 and len(one[0]["params"]) == 2
    two = optimizer_groups({"extractor": a, "heads": b}, 1e-3, 3.0)
    assert [g["lr"] for g in two] == [1e-3, pytest.approx(3e-3)]
    assert two[0]["params"][0] is a[0] and two[1]["params"][0] is b[0]


def test_heads_lr_mult_scales_the_heads_rate_through_the_schedule(tiny_ds, tiny_refs, tmp_path):
    """Two groups; the warm-up and cosine scale both alike; the log has both rates; the first
    AdamW step moves a head parameter by ~3x the extractor's rate (|update| = lr at step 1)."""
    import json

    cfg = _cfg(tiny_ds, tiny_refs, tmp_path / "run", [
        "optim.steps=3", "optim.batch_size=2", "log_every=1", "optim.lr=1e-3",
        "optim.warmup_steps=1", "optim.heads_lr_mult=3", "optim.weight_decay=0",
        "optim.grad_clip=0"])
    tr = Trainer(cfg)
    assert len(tr.opt.param_groups) == 2
    ext0 = [p.detach().clone() for p in tr.param_parts["extractor"]]
    heads0 = [p.detach().clone() for p in tr.param_parts["heads"]]
    tr.train_step(next(iter(tr.loader(0))))
    lr0 = 1e-3 * 1 / 2  # warm-up factor of step 0: (0 + 1) / (1 + 1)
    # Adam's first step moves every parameter with a non-zero gradient by lr (sign of the grad)
    d_ext = max(float((p.detach() - q).abs().max()) for p, q in zip(tr.param_parts["extractor"], ext0))
    d_heads = max(float((p.detach() - q).abs().max()) for p, q in zip(tr.param_parts["heads"], heads0))
    assert d_ext == pytest.approx(lr0, rel=1e-3) and d_heads == pytest.approx(3 * lr0, rel=1e-3)
    tr2 = Trainer(_cfg(tiny_ds, tiny_refs, tmp_path / "run2", [
        "optim.steps=3", "optim.batch_size=2", "log_every=1", "optim.heads_lr_mult=3"]))
    tr2.run()
    rows = [json.loads(x) for x in (tmp_path / "run2" / "log.jsonl").read_text().splitlines()]
    assert all(r["lr_heads"] == pytest.approx(3 * r["lr"]) for r in rows)
