"""`just demo` with and without a shipped model (issue 29 item 2), its stages faked: with one it
evaluates the shipped model, fine-tunes it (``init_from``, the shipped network in the config)
and evaluates the fine-tuned one, printing both; ``--from-scratch`` and a version without a
shipped model train from random init; a refused shipped model ends the demo before any stage."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from mrpe_dr import demo, weights
from mrpe_dr.config import load_config, to_dict
from mrpe_dr.train import TrainConfig


def _arg(argv, key):
    for a in argv:
        if a.startswith(key + "="):
            return a.split("=", 1)[1]
    return None


@pytest.fixture
def stages(monkeypatch):
    """Fake synth / refs / train / eval; eval writes a metrics.json into its --out (ADD(-S) 0.1d
    0.8 for the shipped checkpoint, 0.85 for any other)."""
    calls = []

    def fake(name):
        def run(argv):
            calls.append((name, list(argv)))
            if name == "eval":
                o = Path(argv[argv.index("--out") + 1])
                ck = argv[argv.index("--checkpoint") + 1]
                o.mkdir(parents=True, exist_ok=True)
                v = 0.8 if Path(ck).parent.name == "shipped" else 0.85
                (o / "metrics.json").write_text(json.dumps({"add_s_0.1d": v, "ar": v / 2,
                                                            "time_per_object_s": 0.07}))
            return 0
        return run
    monkeypatch.setattr("mrpe_dr.synth.__main__.main", fake("synth"))
    monkeypatch.setattr("mrpe_dr.refs.__main__.main", fake("refs"))
    monkeypatch.setattr("mrpe_dr.train.main", fake("train"))
    monkeypatch.setattr("mrpe_dr.eval.main", fake("eval"))
    return calls


@pytest.fixture
def fake_shipped(monkeypatch):
    """A shipped model present: load_shipped returns a checkpoint dict with the demo config's
    network (obj 1..9) and a different head width, to see that the fine-tune config takes it."""
    cfg = load_config(TrainConfig, "configs/demo/train.yaml")
    mc = to_dict(cfg.model)
    mc["n_iters_test"] = 3
    ck = {"model": {"w": torch.zeros(2)}, "model_config": mc, "obj_ids": list(range(1, 10)),
          "n_freqs": 5, "feature": "pe", "config": {}, "step": 1000, "train_time_s": 6000.0,
          "refs": None, "refs_dir": None, "_path": "mrpe_dr/weights/procedural9.pt",
          "shipped": {"sha256": "ab" * 32, "train_minutes": 100.0, "cpu": "Test CPU",
                      "git_commit": "0123456789abcdef"}}
    loads = []
    monkeypatch.setattr(weights, "has_shipped", lambda name="procedural9": True)
    monkeypatch.setattr(weights, "load_shipped", lambda *a, **k: loads.append(1) or dict(ck))
    return loads


def _main(tmp_path, *extra):
    return demo.main(["--data", str(tmp_path / "d"), "--out", str(tmp_path / "o"), *extra])


def test_with_a_shipped_model_it_evaluates_finetunes_and_prints_both(stages, fake_shipped,
                                                                      tmp_path, capsys):
    assert _main(tmp_path, "--train-minutes", "5") == 0
    out = tmp_path / "o"
    names = [n for n, _ in stages]
    assert names == ["synth", "refs", "eval", "eval", "train", "eval", "eval"]
    shipped = out / "shipped" / "shipped.pt"
    evals = [(argv[argv.index("--checkpoint") + 1], argv[argv.index("--out") + 1],
              _arg(argv, "scene_ids")) for n, argv in stages if n == "eval"]
    tuned = out / "finetune" / "last.pt"
    assert evals == [(str(shipped), str(out / "eval_shipped_lm"), "[1]"),
                     (str(shipped), str(out / "eval_shipped_lmo"), "[2]"),
                     (str(tuned), str(out / "eval_finetuned_lm"), "[1]"),
                     (str(tuned), str(out / "eval_finetuned_lmo"), "[2]")]
    # the shipped model written as a checkpoint (float32, the demo's references) for init_from
    ck = torch.load(shipped, weights_only=False)
    assert ck["refs_dir"] == str(out / "refs") and ck["obj_ids"] == list(range(1, 10))
    tr = dict(stages)["train"]
    assert _arg(tr, "init_from") == str(shipped) and _arg(tr, "out") == str(out / "finetune")
    assert _arg(tr, "optim.time_budget_min") == "5.0" and _arg(tr, "data.refs") == str(out / "refs")
    cfg = load_config(TrainConfig, tr[1], tr[2:])  # the written config loads, with that network
    assert tr[1] == str(out / "finetune.yaml") and cfg.model.n_iters_test == 3
    assert cfg.optim.batch_size == 16  # the rest is the demo's training config
    text = capsys.readouterr().out
    assert "| shipped model, LM-like | - | - | 80.0 |" in text
    assert "| fine-tuned, LM-like | - | - | 85.0 |" in text and "fine-tuned, LM-O-like" in text
    assert "ADD(-S) 0.1d LM-like: shipped 80.0, fine-tuned 85.0 (+5.0)" in text
    assert "Test CPU" in text and "no shipped model" not in text
    # rerun: the checkpoint is not written again (same shipped file)
    mtime = shipped.stat().st_mtime_ns
    assert _main(tmp_path, "--train-minutes", "5") == 0
    assert shipped.stat().st_mtime_ns == mtime


def test_from_scratch_ignores_the_shipped_model(stages, fake_shipped, tmp_path, capsys):
    assert _main(tmp_path, "--from-scratch", "--train-steps", "7") == 0
    assert not fake_shipped  # not even loaded
    tr = dict(stages)["train"]
    assert _arg(tr, "init_from") is None and _arg(tr, "out") == str(tmp_path / "o" / "train")
    assert tr[1] == "configs/demo/train.yaml" and "optim.steps=7" in tr
    outs = [argv[argv.index("--out") + 1] for n, argv in stages if n == "eval"]
    assert [Path(o).name for o in outs] == ["eval_lm", "eval_lmo", "eval_lm_pnp", "eval_lmo_pnp"]
    text = capsys.readouterr().out
    assert "| MRPE, LM-like |" in text and "shipped" not in text


def test_without_a_shipped_model_it_says_so_and_trains_from_scratch(stages, tmp_path, capsys,
                                                                    monkeypatch):
    monkeypatch.setattr(weights, "WEIGHTS_DIR", tmp_path / "no_weights")
    assert _main(tmp_path) == 0
    text = capsys.readouterr().out
    lines = [ln for ln in text.splitlines() if "no shipped model" in ln]
    assert len(lines) == 1 and "training from random init" in lines[0]
    assert str(tmp_path / "no_weights" / "procedural9.pt") in lines[0]
    tr = dict(stages)["train"]
    assert _arg(tr, "init_from") is None and _arg(tr, "out") == str(tmp_path / "o" / "train")
    assert "| MRPE, LM-O-like |" in text


def test_a_refused_shipped_model_ends_the_demo_before_any_stage(stages, tmp_path, monkeypatch):
    def refuse(*a, **k):
        raise weights.ShippedModelError("shipped model X: sha256 mismatch")
    monkeypatch.setattr(weights, "has_shipped", lambda name="procedural9": True)
    monkeypatch.setattr(weights, "load_shipped", refuse)
    with pytest.raises(SystemExit) as e:
        _main(tmp_path)
    assert "sha256 mismatch" in str(e.value.code) and "--from-scratch" in str(e.value.code)
    assert not stages


def test_finetune_argv_is_train_argv_into_finetune_from_the_checkpoint():
    a = demo.finetune_argv("ft.yaml", "data/demo", "runs/demo", "runs/demo/shipped/shipped.pt")
    assert a == ["--config", "ft.yaml", "out=runs/demo/finetune", "data.dataset=data/demo",
                 "data.refs=runs/demo/refs", "init_from=runs/demo/shipped/shipped.pt"]
    assert "optim.steps=9" in demo.finetune_argv("ft.yaml", "d", "o", "c.pt", steps=9)


def test_bench_recipes_with_their_own_configs_train_from_scratch(stages, fake_shipped, tmp_path):
    """bench-lm, bench-one, ... run the demo with their own configs: they measure training."""
    assert _main(tmp_path, "--synth-config", "configs/bench/synth.yaml", "--train-config",
                 "configs/bench/train.yaml") == 0
    assert not fake_shipped
    tr = dict(stages)["train"]
    assert tr[1] == "configs/bench/train.yaml" and _arg(tr, "init_from") is None
