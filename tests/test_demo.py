"""`just demo` (issue 29): Ctrl-C says it was interrupted and that rerunning resumes (exit 130);
the training has a budget in minutes, and ``--train-steps`` still trains that many steps."""

import pytest

from mrpe_dr import demo
from mrpe_dr.config import load_config
from mrpe_dr.train import TrainConfig


def _ctrl_c(argv):
    raise KeyboardInterrupt


@pytest.mark.parametrize("fn", [_ctrl_c, lambda argv: 130, lambda argv: -2],
                         ids=["KeyboardInterrupt", "exit-130", "SIGINT-child"])
def test_an_interrupted_stage_says_rerun_resumes_and_exits_130(fn, capsys):
    with pytest.raises(SystemExit) as e:
        demo._stage("train", fn, ["--config", "x.yaml"])
    assert e.value.code == 130
    err = capsys.readouterr().err
    assert "stage 'train' was interrupted" in err and "rerun `just demo`" in err
    assert "resume" in err and "fix the error" not in err


def test_a_failed_stage_still_says_fix_the_error(capsys):
    with pytest.raises(SystemExit) as e:
        demo._stage("render-refs", lambda argv: 2, [])
    assert "stage 'render-refs' failed (exit code 2); fix the error above" in str(e.value.code)
    assert demo._stage("synth", lambda argv: 0, []) >= 0


def _train_cfg(*args) -> TrainConfig:
    argv = demo.train_argv("configs/demo/train.yaml", "data/demo", "runs/demo", *args)
    assert argv[:2] == ["--config", "configs/demo/train.yaml"]
    return load_config(TrainConfig, argv[1], argv[2:])


def test_demo_training_has_a_budget_in_minutes_and_train_steps_still_works():
    cfg = _train_cfg()
    assert cfg.optim.time_budget_min == 15 and cfg.optim.steps == 1600  # steps: an upper bound
    assert cfg.out == "runs/demo/train" and cfg.data.refs == "runs/demo/refs"
    cfg = _train_cfg(200)  # --train-steps 200: exactly 200 steps, the cosine over them
    assert cfg.optim.steps == 200 and cfg.optim.time_budget_min == 0
    cfg = _train_cfg(0, 5.0)  # --train-minutes 5
    assert cfg.optim.time_budget_min == 5 and cfg.optim.steps == 1600


def test_demo_main_passes_the_budget_and_stops_at_ctrl_c_in_training(monkeypatch, tmp_path, capsys):
    seen = {}

    def fake(name, rc=0):
        def run(argv):
            seen[name] = argv
            return rc
        return run
    monkeypatch.setattr("mrpe_dr.synth.__main__.main", fake("synth"))
    monkeypatch.setattr("mrpe_dr.refs.__main__.main", fake("refs"))
    monkeypatch.setattr("mrpe_dr.train.main", fake("train", rc=130))
    monkeypatch.setattr("mrpe_dr.eval.main", fake("eval"))
    with pytest.raises(SystemExit) as e:
        demo.main(["--data", str(tmp_path / "d"), "--out", str(tmp_path / "o"),
                   "--train-steps", "7"])
    assert e.value.code == 130
    assert "optim.steps=7" in seen["train"] and "optim.time_budget_min=0" in seen["train"]
    assert "eval" not in seen  # nothing after the interrupted stage
    assert "stage 'train' was interrupted" in capsys.readouterr().err
    with pytest.raises(SystemExit):  # one of the two, not both
        demo.main(["--train-steps", "7", "--train-minutes", "3"])


def test_demo_passes_key_value_overrides_to_training_last_and_refuses_a_bare_word(monkeypatch, tmp_path, capsys):
    cfg = _train_cfg(0, 0.0, ("model.extractor.per_object=tail", "optim.lr=5e-4"))
    assert cfg.model.extractor.per_object == "tail" and cfg.optim.lr == 5e-4
    cfg = _train_cfg(0, 0.0, ("optim.time_budget_min=7",))  # after the budget: the override wins
    assert cfg.optim.time_budget_min == 7
    seen = {}
    monkeypatch.setattr("mrpe_dr.synth.__main__.main", lambda argv: 0)
    monkeypatch.setattr("mrpe_dr.refs.__main__.main", lambda argv: 0)
    monkeypatch.setattr("mrpe_dr.train.main", lambda argv: seen.setdefault("train", argv) and 130)
    with pytest.raises(SystemExit):
        demo.main(["--data", str(tmp_path / "d"), "--out", str(tmp_path / "o"), "--from-scratch",
                   "model.extractor.per_object=tail"])
    assert seen["train"][-1] == "model.extractor.per_object=tail"
    with pytest.raises(SystemExit) as e:
        demo.main(["--from-scratch", "tail"])
    assert e.value.code == 2 and "expected key=value" in capsys.readouterr().err
