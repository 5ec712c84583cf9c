"""bench/fit_test.py: the fixed set is the first instances per object, the run logs the training
set's per-object, per-frequency L1, the table lists it; a run stopped midway resumes to the same
numbers as a run straight through, and a resume with other arguments is refused."""

import importlib.util
import json
from pathlib import Path

import pytest
import torch

REPO = Path(__file__).resolve().parents[2]
_spec = importlib.util.spec_from_file_location("fit_test", REPO / "bench" / "fit_test.py")
ft = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(ft)


def test_choose_items_takes_the_first_per_object():
    class DS:
        items = [{"obj_id": o} for o in (1, 2, 1, 1, 2, 3, 1)]
    assert ft.choose_items(DS, [1, 2, 3], 2) == [0, 1, 2, 4, 5]


def test_scale_widths():
    w = ft.scale_widths(2.0)
    assert w["widths"] == (64, 128, 192, 256) and w["decoder_widths"][-1] == 96


def test_fit_run_and_table(tiny_ds, tmp_path, capsys):
    args = ["--dataset", str(tiny_ds["root"]), "--per-object", "2", "--steps", "4", "--batch", "2",
            "--eval-every", "2", "--width", "0.25", "--out", str(tmp_path)]
    assert ft.main(["--name", "shared"] + args) == 0
    assert ft.main(["--name", "tail", "--mode", "tail", "--aug"] + args) == 0
    res = json.loads((tmp_path / "shared" / "result.json").read_text())
    assert res["step"] == 4 and set(res["counts"].values()) <= {1, 2}
    for o, v in res["per_object"].items():
        assert len(v["pe_l1"]) == 5 and all(0 <= x <= 1.5 for x in v["pe_l1"])
        # predicting 0 has the L1 of the target itself: ~0.64 per PE channel
        assert 0.3 < sum(v["pe_l1_zero"]) / 5 < 1.0
    assert len((tmp_path / "shared" / "log.jsonl").read_text().splitlines()) == 2
    capsys.readouterr()
    assert ft.main(["--table", "--out", str(tmp_path)]) == 0
    text = capsys.readouterr().out
    assert "| shared |" in text and "| tail |" in text and "tail | 0.25 | yes" in text


def _argv(root, out, name, per_object=2):
    return ["--name", name, "--dataset", str(root), "--out", str(out), "--per-object", str(per_object),
            "--steps", "6", "--eval-every", "3", "--batch", "2", "--width", "0.25", "--threads", "1"]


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
        if calls["n"] == 4:  # after the step-3 evaluation wrote its state (one reshuffle made)
            raise KeyboardInterrupt
        return batch(self, rows, step)

    monkeypatch.setattr(ft.FixedSet, "batch", interrupted)
    with pytest.raises(KeyboardInterrupt):
        ft.main(_argv(root, out, "resumed"))
    assert [r["step"] for r in _log(out, "resumed")] == [3]
    monkeypatch.setattr(ft.FixedSet, "batch", batch)
    assert ft.main(_argv(root, out, "resumed")) == 0

    assert _log(out, "resumed") == _log(out, "straight")
    a = torch.load(out / "straight" / "state.pt", weights_only=False)
    b = torch.load(out / "resumed" / "state.pt", weights_only=False)
    assert a["step"] == b["step"] == 6
    for k, v in a["net"].items():
        assert torch.equal(v, b["net"][k]), k
    res = json.loads((out / "resumed" / "result.json").read_text())
    assert res["step"] == 6 and res["l1"] == _log(out, "straight")[-1]["l1"]

    # a finished run started again only rewrites its result
    assert ft.main(_argv(root, out, "resumed")) == 0
    assert json.loads((out / "resumed" / "result.json").read_text())["l1"] == res["l1"]


def test_resume_with_other_arguments_is_refused(tiny_ds, tmp_path):
    root, out = tiny_ds["root"], tmp_path / "fit"
    assert ft.main(_argv(root, out, "run")) == 0
    with pytest.raises(SystemExit, match="--per-object 2, not 3"):
        ft.main(_argv(root, out, "run", per_object=3))


def test_occlusion_paste_changes_the_training(tiny_ds, tmp_path, capsys):
    """--occlusion pastes another crop over the queries: the same run without it logs other
    losses; the table names it."""
    root, out = tiny_ds["root"], tmp_path / "fit"
    assert ft.main(_argv(root, out, "plain")) == 0
    assert ft.main(_argv(root, out, "occl") + ["--occlusion"]) == 0
    plain, occl = _log(out, "plain"), _log(out, "occl")
    assert [r["step"] for r in occl] == [3, 6]
    assert [r["L_G_batch"] for r in occl] != [r["L_G_batch"] for r in plain]
    capsys.readouterr()
    assert ft.main(["--table", "--out", str(out)]) == 0
    assert "| no + occlusion |" in capsys.readouterr().out


def test_state_saved_before_occlusion_existed_resumes(tiny_ds, tmp_path):
    """A state written before --occlusion existed has no such argument: it ran without it."""
    root, out = tiny_ds["root"], tmp_path / "fit"
    assert ft.main(_argv(root, out, "old")) == 0
    path = out / "old" / "state.pt"
    st = torch.load(path, weights_only=False)
    del st["args"]["occlusion"]
    torch.save(st, path)
    assert ft.main(_argv(root, out, "old")) == 0
    with pytest.raises(SystemExit, match="--occlusion False, not True"):
        ft.main(_argv(root, out, "old") + ["--occlusion"])


def test_score_test_on_held_out_crops(tiny_ds, tmp_path, capsys):
    """--score-test scores the run's saved network on the test split: every test crop with
    visib >= 0.1, per object the fit's and eval-features' L1, the step it was saved at."""
    from mrpe_dr.eval.data import sampled_crops

    root, out = tiny_ds["root"], tmp_path / "fit"
    with pytest.raises(SystemExit, match="run --name run first"):
        ft.main(["--name", "run", "--out", str(out), "--score-test"])
    assert ft.main(_argv(root, out, "run")) == 0
    assert ft.main(["--name", "run", "--out", str(out), "--score-test", "--score-items", "0"]) == 0
    res = json.loads((out / "run" / "score_test.json").read_text())
    ds, idx = sampled_crops(root, "test", [1, 2], 128, 0.1)
    n = {str(o): sum(1 for i in idx if ds.items[i]["obj_id"] == o) for o in (1, 2)}
    assert res["step"] == 6 and res["items"] == len(idx)
    assert {o: v["n"] for o, v in res["per_object"].items()} == n
    for v in res["per_object"].values():
        assert len(v["pe_l1_inst"]) == 5 and all(0 <= x <= 1.5 for x in v["pe_l1_inst"] + v["pe_l1"])
    assert "test crops" in capsys.readouterr().out
