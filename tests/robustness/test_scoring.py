"""Results-mode scoring that used to be silently wrong (issue 16, items 1, 5, 6): the ground truth
with BOP-like rotation noise scores AR = 1, matrices that are not rotations are counted and named,
an unreadable / empty / semicolon CSV is an error, a GT of an object without a model is counted."""

from __future__ import annotations

import json

import mrpe_dr  # noqa: F401

import numpy as np
import pytest

from conftest import one_line_error
from eval_testlib import N_TARGETS, gt_rows
from mrpe_dr.data import bop

AR_KEYS = ("ar", "ar_vsd", "ar_mssd", "ar_mspd", "add_s_0.1d")


def _noisy(R, rng, level=1e-2):
    """R plus noise such that max |R R^T - I| ~ level (the official LM-O GT: ~1e-2 max)."""
    for _ in range(100):
        E = rng.normal(size=(3, 3))
        E *= level / np.abs(R @ E.T + E @ R.T).max()
        Rn = R + E
        err = np.abs(Rn @ Rn.T - np.eye(3)).max()
        if 0.7 * level < err < 1.5 * level:
            return Rn
    raise AssertionError("could not perturb")


def test_gt_with_bop_like_rotation_noise_scores_ar_1(tiny_ds, tmp_path, run_eval):
    root = tiny_ds["root"]
    rng = np.random.default_rng(0)
    rows = gt_rows(root)
    for r in rows:
        r["R"] = _noisy(r["R"], rng)
    errs = [np.abs(r["R"] @ r["R"].T - np.eye(3)).max() for r in rows]
    assert min(errs) > 5e-3  # every row beyond the old 1e-3 cut
    # extra rows for the same targets with matrices that are not rotations at all: rejected,
    # counted, named (they would be misses if they were the only estimate)
    bad = {"2R": 2 * rows[0]["R"], "zeros": np.zeros((3, 3)),
           "reflection": rows[1]["R"] @ np.diag([1.0, 1.0, -1.0])}
    extra = [dict(rows[k], R=R, score=0.1) for k, R in enumerate(bad.values())]
    csv = tmp_path / "gt_noisy.csv"
    bop.save_results_csv(csv, rows + extra)
    out = tmp_path / "out"
    rc, err = run_eval("--dataset", root, "--results", csv, "--out", out, "n_overlays=0",
                       "progress=false")
    assert rc == 0, err
    m = json.loads((out / "metrics.json").read_text())
    for k in AR_KEYS:
        assert m[k] == pytest.approx(1.0), (k, m[k])
    assert m["num_estimates"] == N_TARGETS
    assert m["skipped"] == {"invalid_rotation": 3}
    rep = (out / "report.md").read_text()
    assert "invalid_rotation: 3" in rep and "det" in rep and "R R^T" in rep
    assert any("scored as they are" in n for n in m["notes"])


def test_scene_gt_rotation_that_is_not_a_rotation_is_an_error(tiny_ds, ds_copy, tmp_path,
                                                               run_eval):
    p = bop.scene_gt_path(ds_copy, "test", 1)
    gts = bop.load_scene_gt(p)
    for bad in (2 * gts[1][1]["cam_R_m2c"], np.zeros((3, 3))):
        raw = json.loads(open(p).read())
        raw["1"][1]["cam_R_m2c"] = bad.reshape(-1).tolist()
        with open(p, "w") as f:
            json.dump(raw, f)
        csv = tmp_path / "gt.csv"
        bop.save_results_csv(csv, gt_rows(tiny_ds["root"]))
        rc, err = run_eval("--dataset", ds_copy, "--results", csv, "--out", tmp_path / "o",
                           "n_overlays=0", "progress=false")
        assert rc == 2
        msg = one_line_error(err)
        assert "scene_gt.json" in msg and "im_id 1 gt 1" in msg and "cam_R_m2c" in msg


@pytest.mark.parametrize("kind", ["empty", "blank", "binary", "semicolon", "not_utf8"])
def test_results_csv_that_is_not_a_csv_is_an_error(tiny_ds, tmp_path, run_eval, kind):
    root = tiny_ds["root"]
    csv = tmp_path / "res.csv"
    if kind == "empty":
        csv.write_bytes(b"")
    elif kind == "blank":
        csv.write_text("\n  \n")
    elif kind == "binary":
        csv.write_bytes(bytes(range(256)) * 4)
    elif kind == "not_utf8":
        csv.write_bytes(b"\xff\xfe" + "scene_id,im_id".encode("utf-16-le"))
    else:
        bop.save_results_csv(csv, gt_rows(root))
        csv.write_text(csv.read_text().replace(",", ";"))
    out = tmp_path / "out"
    rc, err = run_eval("--dataset", root, "--results", csv, "--out", out, "n_overlays=0",
                       "vsd=false", "progress=false")
    assert rc == 2
    msg = one_line_error(err)
    assert "res.csv" in msg and "expected" in msg and "BOP19 results CSV" in msg
    assert not (out / "metrics.json").exists()


def test_header_only_results_csv_scores_zero_with_a_note(tiny_ds, tmp_path, run_eval):
    csv = tmp_path / "res.csv"
    bop.save_results_csv(csv, [])
    out = tmp_path / "out"
    rc, err = run_eval("--dataset", tiny_ds["root"], "--results", csv, "--out", out,
                       "n_overlays=0", "vsd=false", "progress=false")
    assert rc == 0, err
    m = json.loads((out / "metrics.json").read_text())
    assert m["ar"] == 0.0 and any("no row" in n for n in m["notes"])


def _add_gt_instance(root, obj_id):
    """Append an instance of ``obj_id`` to scene 1 image 0 (scene_gt + scene_gt_info)."""
    p, pi = bop.scene_gt_path(root, "test", 1), bop.scene_gt_info_path(root, "test", 1)
    gts, infos = bop.load_scene_gt(p), bop.load_scene_gt_info(pi)
    gts[0].append({"obj_id": obj_id, "cam_R_m2c": np.eye(3), "cam_t_m2c": np.array([0, 0, 0.5])})
    infos[0].append(dict(infos[0][0]))
    bop.save_scene_gt(p, gts)
    bop.save_scene_gt_info(pi, infos)


def test_gt_of_an_object_without_a_model_is_counted(tiny_ds, ds_copy, tmp_path, run_eval):
    _add_gt_instance(ds_copy, 7)
    csv = tmp_path / "gt.csv"
    bop.save_results_csv(csv, gt_rows(tiny_ds["root"]))
    out = tmp_path / "out"
    rc, err = run_eval("--dataset", ds_copy, "--results", csv, "--out", out, "n_overlays=0",
                       "vsd=false", "progress=false")
    assert rc == 0, err
    m = json.loads((out / "metrics.json").read_text())
    assert m["skipped"] == {"gt_without_model": 1} and m["ar"] == pytest.approx(1.0)
    rep = (out / "report.md").read_text()
    assert "gt_without_model: 1" in rep and "im_id 0 gt 2: obj_id 7 has no model" in rep


def test_target_object_without_a_model_is_an_error(tiny_ds, ds_copy, tmp_path, run_eval):
    _add_gt_instance(ds_copy, 7)
    tp = bop.test_targets_path(ds_copy)
    bop.save_test_targets(tp, bop.load_test_targets(tp) + [
        {"scene_id": 1, "im_id": 0, "obj_id": 7, "inst_count": 1}])
    csv = tmp_path / "gt.csv"
    bop.save_results_csv(csv, gt_rows(tiny_ds["root"]))
    rc, err = run_eval("--dataset", ds_copy, "--results", csv, "--out", tmp_path / "o",
                       "n_overlays=0", "vsd=false", "progress=false")
    assert rc == 2
    msg = one_line_error(err)
    assert "models_info.json" in msg and "object 7" in msg
