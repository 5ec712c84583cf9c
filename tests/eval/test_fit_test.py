"""bench/fit_test.py: a run stopped midway resumes to the same numbers as a run straight
through; a resume with other arguments is refused, naming the argument."""

import importlib.util
import json
from pathlib import Path

import pytest
import torch

REPO = Path(__file__).resolve().parents[2]
_spec = importlib.util.spec_from_file_location("fit_test", REPO / "bench" / "fit_test.py")
ft = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(ft)


def _argv(root, out, name, per_object=3):
    return ["--name", name, "--dataset", root, "--out", str(out), "--per-object", str(per_object),
            "--steps", "4", "--eval-every", "2", "--batch", "4", "--threads", "1"]


def _log(out, name):
    rows = [json.loads(x) for x in (out / name / "log.jsonl").read_text().splitlines()]
    for r in rows:
        r.pop("train_s")
    return rows


def test_resume_equals_straight_run(tiny_ds, tmp_path, monkeypatch):
    root, out = tiny_ds["root"], tmp_path / "fit"
    assert ft.main(_argv(root, out, "straight")) == 0

    calls = {"n": 0}
    batch = ft.FixedSet.batch

    def interrupted(self, rows, step):
        calls["n"] += 1
        if calls["n"] == 3:  # after the step-2 evaluation wrote its state
            raise KeyboardInterrupt
        return batch(self, rows, step)

    monkeypatch.setattr(ft.FixedSet, "batch", interrupted)
    with pytest.raises(KeyboardInterrupt):
        ft.main(_argv(root, out, "resumed"))
    assert [r["step"] for r in _log(out, "resumed")] == [2]
    monkeypatch.setattr(ft.FixedSet, "batch", batch)
    assert ft.main(_argv(root, out, "resumed")) == 0

    assert _log(out, "resumed") == _log(out, "straight")
    a = torch.load(out / "straight" / "state.pt", weights_only=False)
    b = torch.load(out / "resumed" / "state.pt", weights_only=False)
    assert a["step"] == b["step"] == 4
    for k, v in a["net"].items():
        assert torch.equal(v, b["net"][k]), k
    res = json.loads((out / "resumed" / "result.json").read_text())
    assert res["step"] == 4 and res["l1"] == _log(out, "straight")[-1]["l1"]

    # a finished run started again only rewrites its result
    assert ft.main(_argv(root, out, "resumed")) == 0
    assert json.loads((out / "resumed" / "result.json").read_text())["l1"] == res["l1"]


def test_resume_with_other_arguments_is_refused(tiny_ds, tmp_path, monkeypatch):
    root, out = tiny_ds["root"], tmp_path / "fit"
    assert ft.main(_argv(root, out, "run")) == 0
    with pytest.raises(SystemExit, match="--per-object 3, not 2"):
        ft.main(_argv(root, out, "run", per_object=2))
