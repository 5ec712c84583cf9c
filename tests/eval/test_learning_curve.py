"""bench/learning_curve.py: every checkpoint evaluated once per scene, rows that match the
evaluations' own metrics, reuse on rerun, clear errors."""

import importlib.util
import json
import math
from pathlib import Path

import pytest
import torch

REPO = Path(__file__).resolve().parents[2]
_spec = importlib.util.spec_from_file_location("learning_curve", REPO / "bench" / "learning_curve.py")
lc = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(lc)


def _later_checkpoint(src: Path, dst: Path, step: int) -> Path:
    ck = torch.load(src, weights_only=False)
    ck["step"] = step
    ck["train_time_s"] = 60.0 * (step + 1)
    g = torch.Generator().manual_seed(step)
    for k, v in ck["model"].items():
        if v.is_floating_point() and v.ndim > 1:
            v.add_(0.05 * torch.randn(v.shape, generator=g))
    torch.save(ck, dst)
    return dst


def test_curve_of_two_checkpoints(tiny_ds, tiny_ckpt, tmp_path, capsys):
    snaps = tmp_path / "snapshots"
    snaps.mkdir()
    a = _later_checkpoint(tiny_ckpt, snaps / "step_000000.pt", 0)
    b = _later_checkpoint(tiny_ckpt, snaps / "step_000005.pt", 5)
    out = tmp_path / "curve"
    argv = [str(snaps), "--out", str(out), "--dataset", tiny_ds["root"], "--scenes", "1", "2",
            "--feature-items", "4"]
    assert lc.main(argv) == 0
    rows = json.loads((out / "curve.json").read_text())
    assert [r["step"] for r in rows] == [0, 5]
    for r in rows:
        d = out / f"step_{r['step']:06d}"
        for s in (1, 2):
            m = json.loads((d / f"eval_s{s}" / "metrics.json").read_text())
            assert m["checkpoint"].endswith(f"step_{r['step']:06d}.pt")
            assert r[f"add_0.1d_s{s}"] == 100 * m["add_s_0.1d"]
            assert r[f"auc_s{s}"] == 100 * m["add_s_auc"]
            assert 0 <= r[f"auc_s{s}"] <= 100
        f = json.loads((d / "features" / "features.json").read_text())
        assert f["step"] == r["step"] and f["all"]["n"] == 4
        assert r["coord_err_pct_d"] == f["all"]["coord_err_rel"]
        assert r["gated_pct_d"] == f["all"]["coord_err_rel_gated"]
        assert r["coarse_pct_d"] == f["all"]["coord_err_rel_by_k"][0]
        assert r["pe_l1_f0"] == f["all"]["pe_l1"][0]
        assert f["symmetric_objects"] == [2]  # the tiny dataset's object 2 turns about z
        assert r["coarse_asym_pct_d"] == f["per_object"]["1"]["coord_err_rel_by_k"][0]
    # scene 1 has 3 images with 5 targets, scene 2 one image with 3: the scenes were split
    n1 = json.loads((out / "step_000000" / "eval_s1" / "metrics.json").read_text())["num_targets"]
    n2 = json.loads((out / "step_000000" / "eval_s2" / "metrics.json").read_text())["num_targets"]
    assert (n1, n2) == (5, 3)
    # the two checkpoints gave different poses
    res = [(out / f"step_{s:06d}" / "eval_s1" / "results.csv").read_text() for s in (0, 5)]
    assert res[0] != res[1]
    assert [r["train_min"] for r in rows] == [1.0, 6.0]
    ex = json.loads((out / "extrapolation.json").read_text())
    assert [e["key"] for e in ex] == ["gated_pct_d", "add_0.1d_s1", "add_0.1d_s2"]
    assert all(e["n_points"] == 2 and e["a"] is None for e in ex)  # two points: no fit
    assert (out / "curve.png").stat().st_size > 1000
    assert "| 5 |" in (out / "curve.md").read_text()

    # a rerun with one more (duplicate-step) checkpoint reuses every evaluation
    stamp = (out / "step_000005" / "eval_s2" / "metrics.json").stat().st_mtime_ns
    capsys.readouterr()
    dup = tmp_path / "last.pt"
    dup.write_bytes(b.read_bytes())
    assert lc.main(argv + [str(dup)]) == 0
    text = capsys.readouterr().out
    assert "=== step" not in text and "skipping" in text
    assert (out / "step_000005" / "eval_s2" / "metrics.json").stat().st_mtime_ns == stamp
    assert a.exists()


def test_format_table_by_hand():
    rows = [{"step": 500, "train_min": 4.25, "add_0.1d_s1": 12.5, "auc_s1": 40.0, "ar_s1": None,
             "coord_err_pct_d": 33.333, "gated_pct_d": 25.06, "coarse_pct_d": 24.0,
             "coarse_asym_pct_d": None, "pe_l1_f0": 0.48123, "px_within_0.1d": 2.0,
             "iou_visib": 70.0}]
    t = lc.format_table(rows, [1]).splitlines()
    assert t[0] == ("| step | train min | scene 1 ADD(-S) 0.1d | scene 1 AUC | scene 1 AR | coord err (% d) | "
                    "gated (% d) | coarse 2^0 (% d) | coarse, asymmetric (% d) | 2^0 PE L1 | "
                    "px within 0.1 d (%) | IoU modal (%) |")
    assert t[2] == "| 500 | 4.2 | 12.5 | 40.0 | - | 33.3 | 25.1 | 24.0 | - | 0.481 | 2.0 | 70.0 |"


def test_missing_checkpoint_is_a_clear_error(tmp_path, capsys):
    assert lc.main([str(tmp_path / "nope.pt"), "--out", str(tmp_path / "o")]) == 2
    assert "nope.pt: no such checkpoint file or folder" in capsys.readouterr().err
    (tmp_path / "empty").mkdir()
    assert lc.main([str(tmp_path / "empty"), "--out", str(tmp_path / "o")]) == 2
    assert "no *.pt checkpoint" in capsys.readouterr().err


@pytest.mark.parametrize("a,b", [(40.0, -0.5), (3.0, 0.25), (1e3, -2.0)])
def test_power_law_fit_recovers_exact_laws(a, b):
    x = [1.0, 2.5, 7.0, 30.0, 200.0]
    fa, fb = lc.power_law_fit(x, [a * v ** b for v in x])
    assert fa == pytest.approx(a, rel=1e-9) and fb == pytest.approx(b, abs=1e-12)


def test_power_law_fit_rejects_bad_input():
    with pytest.raises(ValueError, match=">= 2"):
        lc.power_law_fit([1.0], [1.0])
    with pytest.raises(ValueError, match="> 0"):
        lc.power_law_fit([0.0, 1.0], [1.0, 2.0])
    with pytest.raises(ValueError, match="all x are equal"):
        lc.power_law_fit([2.0, 2.0], [1.0, 2.0])


def test_extrapolate_by_hand():
    # gated coord err = 60 * t^-0.5: 15 % d at t = 16 min. ADD s1 = 100 - 60 * t^-0.5: 85 % at
    # t = (60 / 15)^2 = 16 min. ADD s2 flat at 30 %: never 40 %.
    ts = [1.0, 4.0, 9.0]
    rows = [{"step": i, "train_min": t, "gated_pct_d": 60 * t ** -0.5,
             "add_0.1d_s1": 100 - 60 * t ** -0.5, "add_0.1d_s2": 30.0} for i, t in enumerate(ts)]
    rows.append({"step": 9, "train_min": None, "gated_pct_d": 1.0})  # no time: left out
    ce, s1, s2 = lc.extrapolate(rows)
    assert ce["n_points"] == 3 and ce["b"] == pytest.approx(-0.5)
    assert ce["predicted_min"] == pytest.approx(16.0) and ce["reached_at_min"] is None
    assert (ce["last_min"], ce["last_value"]) == (9.0, pytest.approx(20.0))
    assert s1["predicted_min"] == pytest.approx(16.0)
    assert s2["b"] == pytest.approx(0.0, abs=1e-12) and s2["predicted_min"] == math.inf
    # a target met by a point is reported at the first such point
    rows[2]["gated_pct_d"] = 14.0
    assert lc.extrapolate(rows)[0]["reached_at_min"] == 9.0
    # fit_from_min drops the early points: two left, no fit
    ce = lc.extrapolate(rows, fit_from_min=2.0)[0]
    assert ce["n_points"] == 2 and ce["a"] is None and ce["predicted_min"] is None
    md = lc.format_extrapolation(lc.extrapolate(rows[:3]))
    assert "| gated coord err (% d) <= 15 | 3 | 9: 14.0 |" in md and "| never |" in md


def test_curve_rows_of_new_and_old_feature_reports(tmp_path):
    """The asymmetric objects' coarse error is their mean; a report written before the new keys
    gives None for them, not an error."""
    per = {str(o): {"coord_err_rel_by_k": [c, 40.0]} for o, c in [(1, 10.0), (2, 20.0), (3, 90.0)]}
    new = {"symmetric_objects": [3], "per_object": per,
           "all": {"coord_err_rel": 41.0, "coord_err_rel_gated": 35.0,
                   "coord_err_rel_by_k": [40.0, 41.0], "pe_l1": [0.5, 0.6]}}
    old = {"per_object": per, "all": {"coord_err_rel": 41.0}}
    for step, rep in [(1, new), (2, old)]:
        d = tmp_path / f"step_{step:06d}" / "features"
        d.mkdir(parents=True)
        (d / "features.json").write_text(json.dumps(rep))
    a, b = lc.curve_rows(tmp_path, [1])
    assert a["coarse_asym_pct_d"] == 15.0  # objects 1 and 2, not the symmetric 3
    assert (a["gated_pct_d"], a["coarse_pct_d"], a["pe_l1_f0"]) == (35.0, 40.0, 0.5)
    assert b["coord_err_pct_d"] == 41.0
    assert all(b[k] is None for k in ("gated_pct_d", "coarse_pct_d", "coarse_asym_pct_d", "pe_l1_f0"))
    assert "| 2 | - |" in lc.format_table([a, b], [1])
