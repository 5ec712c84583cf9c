"""bench/fit_test.py: the fixed set is the first instances per object, the run logs the training
set's per-object, per-frequency L1, the table lists it."""

import importlib.util
import json
from pathlib import Path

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


def test_fit_run_and_table(train_ds, tmp_path, capsys):
    args = ["--dataset", str(train_ds["root"]), "--per-object", "2", "--steps", "4", "--batch", "2",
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
