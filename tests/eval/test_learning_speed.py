"""bench/learning_speed.py: a budget-limited run, its JSON (the last line and the file) agrees
with the evaluations it made, asymmetric / symmetric split by models_info, clear errors."""

import importlib.util
import json
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
_spec = importlib.util.spec_from_file_location("learning_speed", REPO / "bench" / "learning_speed.py")
ls = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(ls)

TINY = ["data.num_workers=0", "model.extractor.n_freqs=3", "model.extractor.widths=[16,16,16,16]",
        "model.extractor.decoder_widths=[16,16,16,16,16,16]", "model.extractor.embed_dim=8",
        "model.head.conv_widths=[16,16,16]", "model.head.fc_dims=[64,64]", "model.head.groups=4",
        "progress=false", "optim.batch_size=2", "optim.warmup_steps=1"]


def test_group_recall_and_summary():
    per = {"1": {"add_s_0.1d": 0.5, "num_targets": 4}, "2": {"add_s_0.1d": 1.0, "num_targets": 1},
           "3": {"add_s_0.1d": 0.0, "num_targets": 0}}
    assert ls.group_recall(per, [1, 2]) == pytest.approx(3 / 5)
    assert ls.group_recall(per, [2]) == 1.0
    assert ls.group_recall(per, [3, 9]) is None
    m = {"num_targets": 5, "add_s_0.1d": 0.6, "per_object": per, "stages": {"medoid": 0.4}}
    s = ls.summarise(m, {"per_object": {"1": {"add_s_0.1d": 0.25, "num_targets": 4}}}, [1], [2])
    assert s == {"targets": 5, "refined": 0.6, "refined_asym": 0.5, "refined_sym": 1.0,
                 "medoid": 0.4, "medoid_asym": 0.25, "medoid_sym": None}
    infos = {1: {}, 2: {"symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 0]}]},
             3: {"symmetries_discrete": [[1] * 16]}}
    assert ls.asymmetric_ids(infos) == [1]


def test_budget_run_and_its_json(tiny_ds, tiny_refs, tmp_path, capsys):
    cfg = tmp_path / "train.yaml"
    cfg.write_text("seed: 0\n")
    out = tmp_path / "run"
    argv = ["--minutes", "0.05", "--name", "tiny", "--out", str(out), "--dataset", tiny_ds["root"],
            "--refs", str(tiny_refs), "--config", str(cfg), "--feature-items", "4", *TINY]
    assert ls.main(argv) == 0
    last = capsys.readouterr().out.strip().splitlines()[-1]
    res = json.loads(last)
    assert res == json.loads((out / "learning_speed.json").read_text())
    assert res["name"] == "tiny" and res["minutes"] == 0.05
    assert res["train_time_s"] >= 3.0 and res["steps"] >= 1
    assert res["samples"] == 2 * res["steps"]
    assert res["samples_per_s"] == pytest.approx(res["samples"] / res["train_time_s"], rel=0.02)
    assert res["instances"] == 4 and 0 <= res["iou_modal"] <= 100
    from mrpe_dr.checkpoint import load_checkpoint
    ck = load_checkpoint(out / "train" / "last.pt")
    assert ck["step"] == res["steps"] and ck["train_time_s"] == pytest.approx(res["train_time_s"], abs=0.1)
    for s in (1, 2):
        m = json.loads((out / f"eval_s{s}" / "metrics.json").read_text())
        p = res["poses"][f"scene{s}"]
        assert p["targets"] == m["num_targets"] and p["refined"] == m["add_s_0.1d"]
        assert p["medoid"] == m["stages"]["medoid"]
        for k in ("refined_asym", "refined_sym", "medoid_asym", "medoid_sym"):
            assert p[k] is None or 0.0 <= p[k] <= 1.0
    # the table of the runs under a folder: one row per run, the lever's overrides in it
    capsys.readouterr()
    assert ls.main(["--table", str(tmp_path)]) == 0
    table = capsys.readouterr().out.splitlines()
    assert len(table) == 3 and table[2].startswith("| tiny | `data.num_workers=0")
    assert f"| {res['steps']} |" in table[2]
    assert ls.main(["--table", str(tmp_path / "empty")]) == 2


def test_model_of_some_objects_is_evaluated_on_their_targets(tiny_ds, tiny_refs, tmp_path, capsys):
    """data.obj_ids=[1] on a dataset of objects 1 and 2: the poses are scored on object 1's
    targets only (the eval would refuse a dataset with objects the checkpoint does not know)."""
    cfg = tmp_path / "train.yaml"
    cfg.write_text("seed: 0\n")
    out = tmp_path / "one"
    argv = ["--minutes", "0.02", "--name", "one", "--out", str(out), "--dataset", tiny_ds["root"],
            "--refs", str(tiny_refs), "--config", str(cfg), "--feature-items", "4", *TINY,
            "data.obj_ids=[1]"]
    assert ls.main(argv) == 0
    res = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    for s in (1, 2):
        m = json.loads((out / f"eval_s{s}" / "metrics.json").read_text())
        assert sorted(m["per_object"]) == ["1"]
        assert res["poses"][f"scene{s}"]["targets"] == m["per_object"]["1"]["num_targets"] > 0
        assert res["poses"][f"scene{s}"]["refined_sym"] is None


def test_missing_data_is_a_clear_error(tmp_path, capsys):
    assert ls.main(["--dataset", str(tmp_path / "nope"), "--refs", str(tmp_path)]) == 2
    assert "needs a dataset" in capsys.readouterr().err
