"""Ctrl-C in training (issue 29): the checkpoint of the step it stopped at, and an exact resume."""

import json

import pytest
import torch

from mrpe_dr.checkpoint import load_checkpoint
from mrpe_dr.config import load_config
from mrpe_dr.train import TrainConfig, Trainer

TINY = ["data.num_workers=0", "model.extractor.n_freqs=3",
        "model.extractor.widths=[16,16,16,16]", "model.extractor.decoder_widths=[16,16,16,16,16,16]",
        "model.extractor.embed_dim=8", "model.head.conv_widths=[16,16,16]",
        "model.head.fc_dims=[64,64]", "model.head.groups=4", "progress=false",
        "optim.steps=4", "optim.batch_size=2", "model.n_iters_train=1", "ckpt_every=2", "log_every=2",
        "aug.occlusion_prob=1.0", "data.obj_ids=[1]"]


def _trainer(ds, refs, out, extra=()) -> Trainer:
    return Trainer(load_config(TrainConfig, None, [f"out={out}", f"data.dataset={ds['root']}",
                                                   f"data.refs={refs}"] + TINY + list(extra)))


def _logged_steps(out) -> list[int]:
    return [json.loads(l)["step"] for l in (out / "log.jsonl").read_text().splitlines()]


def _ctrl_c_at(monkeypatch, step: int, inside_update: bool = False) -> None:
    """Make ``Trainer.train_step`` raise KeyboardInterrupt when the trainer is at ``step``: before
    the step, or (``inside_update``) after the optimizer updated the weights and before the
    scheduler closed the step."""
    orig = Trainer.train_step

    def step_fn(self, batch):
        if self.step == step and not inside_update:
            raise KeyboardInterrupt
        if self.step == step:
            def sched_step(*a, **k):
                raise KeyboardInterrupt
            monkeypatch.setattr(self.sched, "step", sched_step)
        return orig(self, batch)
    monkeypatch.setattr(Trainer, "train_step", step_fn)


def test_ctrl_c_writes_the_checkpoint_of_its_step_and_the_resume_is_exact(
        tiny_ds, tiny_refs, tmp_path, monkeypatch, capsys):
    full = _trainer(tiny_ds, tiny_refs, tmp_path / "full")
    full.run()
    ref = {k: v.clone() for k, v in full.model.state_dict().items()}

    out = tmp_path / "stopped"
    _ctrl_c_at(monkeypatch, 3)  # between checkpoints (ckpt_every=2) and log lines (log_every=2)
    with pytest.raises(KeyboardInterrupt):
        _trainer(tiny_ds, tiny_refs, out).run()
    assert f"interrupted at step 3; wrote {out / 'last.pt'}" in capsys.readouterr().err
    assert load_checkpoint(out / "last.pt")["step"] == 3  # not the step-2 checkpoint
    assert _logged_steps(out) == [2, 3]  # the log line of the step it stopped at
    monkeypatch.undo()

    torch.manual_seed(999)  # the global RNG must not matter
    # optim.fused may change on a resume: the checkpoint's groups say fused, the config does not
    resumed = _trainer(tiny_ds, tiny_refs, out, ["optim.fused=false"])
    resumed.run()
    assert resumed.step == 4
    assert not resumed.opt.param_groups[0]["fused"]
    for k, v in resumed.model.state_dict().items():
        assert torch.allclose(v, ref[k], atol=1e-6, rtol=1e-5), k
    assert _logged_steps(out) == [2, 3, 4]


def test_ctrl_c_inside_the_weight_update_keeps_the_last_checkpoint(
        tiny_ds, tiny_refs, tmp_path, monkeypatch, capsys):
    """Half a step is not a state to resume from: the previous checkpoint stays."""
    out = tmp_path / "half"
    _ctrl_c_at(monkeypatch, 2, inside_update=True)
    tr = _trainer(tiny_ds, tiny_refs, out)
    with pytest.raises(KeyboardInterrupt):
        tr.run()
    assert tr.updates_done() is None
    assert "inside the weight update of step 3" in capsys.readouterr().err
    assert load_checkpoint(out / "last.pt")["step"] == 2
    assert _logged_steps(out) == [2]


def test_sigterm_writes_the_checkpoint_of_its_step(tiny_ds, tiny_refs, tmp_path, monkeypatch,
                                                   capsys):
    """``kill`` (SIGTERM) stops training as Ctrl-C does: the checkpoint of the step it was at,
    not the last periodic one; the process's SIGTERM handler is restored afterwards."""
    import os
    import signal

    reached = []  # without the trainer's handler SIGTERM lands here (and not on pytest's life)

    def fallback(signum, frame):
        reached.append(signum)
    before = signal.signal(signal.SIGTERM, fallback)
    orig = Trainer.train_step

    def step_fn(self, batch):
        if self.step == 3:
            os.kill(os.getpid(), signal.SIGTERM)
        return orig(self, batch)
    monkeypatch.setattr(Trainer, "train_step", step_fn)
    out = tmp_path / "killed"
    try:
        with pytest.raises(KeyboardInterrupt):
            _trainer(tiny_ds, tiny_refs, out).run()
        assert f"interrupted at step 3; wrote {out / 'last.pt'}" in capsys.readouterr().err
        assert load_checkpoint(out / "last.pt")["step"] == 3  # ckpt_every=2: not the step-2 one
        assert not reached and signal.getsignal(signal.SIGTERM) is fallback
    finally:
        signal.signal(signal.SIGTERM, before)
