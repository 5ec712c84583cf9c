"""Inputs that ended in a bare traceback (issue 16): each gives one line naming the file or key
and what was expected, or is handled and counted."""

from __future__ import annotations

import json
import os
from pathlib import Path

import mrpe_dr  # noqa: F401

import numpy as np
import pytest

from conftest import one_line_error
from eval_testlib import N_TARGETS, gt_rows
from mrpe_dr.data import bop

FAST = ["vsd=false", "n_overlays=0", "progress=false", "n_iters=1", "warmup=false"]


def _results_csv(tiny_ds, tmp_path):
    csv = tmp_path / "gt.csv"
    bop.save_results_csv(csv, gt_rows(tiny_ds["root"]))
    return csv


# ---------------------------------------------------------------------------------------------
# images
# ---------------------------------------------------------------------------------------------

@pytest.mark.parametrize("content", [b"", b"this is not a png at all" * 10])
def test_unreadable_rgb_is_skipped_and_counted_in_model_mode(ds_copy, tiny_ckpt, tmp_path,
                                                             run_eval, content):
    p = Path(bop.rgb_path(ds_copy, "test", 1, 1))
    p.write_bytes(content)
    out = tmp_path / "out"
    for _ in range(2):  # and on every rerun (resume)
        rc, err = run_eval("--dataset", ds_copy, "--checkpoint", tiny_ckpt, "--out", out,
                           "vsd=false", "n_overlays=4", "progress=false", "n_iters=1")
        assert rc == 0, err
        m = json.loads((out / "metrics.json").read_text())
        assert m["skipped"]["image_unreadable"] == 1
        assert any(str(p) in n for n in m["notes"])
        assert m["num_estimates"] == N_TARGETS - 2  # image (1, 1) holds 2 targets


def test_unreadable_rgb_in_results_mode_is_noted_and_metrics_written(ds_copy, tiny_ds, tmp_path,
                                                                     run_eval):
    p = Path(bop.rgb_path(ds_copy, "test", 1, 0))
    p.write_bytes(b"")
    Path(bop.camera_path(ds_copy)).unlink()  # the image width then comes from an image
    out = tmp_path / "out"
    rc, err = run_eval("--dataset", ds_copy, "--results", _results_csv(tiny_ds, tmp_path),
                       "--out", out, "vsd=false", "n_overlays=8", "progress=false")
    assert rc == 0, err
    m = json.loads((out / "metrics.json").read_text())
    assert m["ar"] == pytest.approx(1.0)
    assert any("image not read" in n and str(p) in n for n in m["notes"])


# ---------------------------------------------------------------------------------------------
# models
# ---------------------------------------------------------------------------------------------

def test_diameter_zero_is_an_error(ds_copy, tiny_ds, tmp_path, run_eval):
    p = bop.models_info_path(ds_copy)
    raw = json.loads(open(p).read())
    raw["2"]["diameter"] = 0
    with open(p, "w") as f:
        json.dump(raw, f)
    rc, err = run_eval("--dataset", ds_copy, "--results", _results_csv(tiny_ds, tmp_path),
                       "--out", tmp_path / "o", "vsd=false", "n_overlays=0")
    assert rc == 2
    msg = one_line_error(err)
    assert "models_info.json" in msg and "obj_id 2" in msg and "diameter" in msg and "positive" in msg


@pytest.mark.parametrize("kind", ["no_faces", "one_point"])
def test_degenerate_mesh_is_an_error(ds_copy, tiny_ds, tmp_path, run_eval, kind):
    p = bop.model_path(ds_copy, 1)
    m = bop.read_ply(p)
    if kind == "no_faces":
        bop.write_ply(p, m["pts"], np.zeros((0, 3), np.int64))
    else:
        bop.write_ply(p, np.repeat(m["pts"][:1], len(m["pts"]), 0), m["faces"])
    rc, err = run_eval("--dataset", ds_copy, "--results", _results_csv(tiny_ds, tmp_path),
                       "--out", tmp_path / "o", "vsd=false", "n_overlays=0")
    assert rc == 2
    msg = one_line_error(err)
    assert "obj_000001.ply" in msg and ("face" in msg or "identical" in msg)


# ---------------------------------------------------------------------------------------------
# detections
# ---------------------------------------------------------------------------------------------

def test_empty_detections_list_gives_no_estimates(tiny_ds, tiny_ckpt, tmp_path, run_eval):
    dets = tmp_path / "dets.json"
    dets.write_text("[]")
    out = tmp_path / "out"
    rc, err = run_eval("--dataset", tiny_ds["root"], "--checkpoint", tiny_ckpt, "--out", out,
                       "--detections", dets, *FAST)
    assert rc == 0, err
    m = json.loads((out / "metrics.json").read_text())
    assert m["num_estimates"] == 0 and m["ar"] == 0.0
    assert any("no detection" in n for n in m["notes"])


def test_detection_far_outside_the_image_is_skipped_and_counted(tiny_ds, tiny_ckpt, tmp_path,
                                                                run_eval):
    rows = []
    for t in bop.load_test_targets(bop.test_targets_path(tiny_ds["root"])):
        rows.append({"scene_id": t["scene_id"], "im_id": t["im_id"], "obj_id": t["obj_id"],
                     "score": 0.9, "bbox": [1e9, 1e9, 30, 30]})
        rows.append({"scene_id": t["scene_id"], "im_id": t["im_id"], "obj_id": t["obj_id"],
                     "score": 0.8, "bbox": [10, 10, 1e9, 1e9]})
    dets = tmp_path / "dets.json"
    bop.save_detections(dets, rows)
    out = tmp_path / "out"
    rc, err = run_eval("--dataset", tiny_ds["root"], "--checkpoint", tiny_ckpt, "--out", out,
                       "--detections", dets, "det_per_target=0", *FAST)
    assert rc == 0, err
    m = json.loads((out / "metrics.json").read_text())
    assert m["skipped"]["bbox_outside_image"] == len(rows) and m["num_estimates"] == 0


# ---------------------------------------------------------------------------------------------
# config: device, variant, out
# ---------------------------------------------------------------------------------------------

@pytest.mark.parametrize("ov,key", [("device=banana", "device"), ("variant=banana", "variant"),
                                    ("variant=cuda_ad_rgb", "variant")])
def test_bad_device_or_variant_is_a_clear_error(tiny_ds, tiny_ckpt, tmp_path, run_eval, ov, key):
    import torch

    if ov == "variant=cuda_ad_rgb" and torch.cuda.is_available():
        pytest.skip("cuda is available here")
    rc, err = run_eval("--dataset", tiny_ds["root"], "--checkpoint", tiny_ckpt, "--out",
                       tmp_path / "o", *FAST, ov)
    assert rc == 2
    msg = one_line_error(err)
    assert f"'{key}'" in msg and "expected" in msg


def test_train_bad_variant_is_a_clear_error(tiny_ds, tiny_refs, tmp_path, capsys):
    from mrpe_dr import train

    cfg = Path(__file__).resolve().parents[2] / "configs" / "train.yaml"
    rc = train.main(["--config", str(cfg), f"out={tmp_path / 'run'}",
                     f"data.dataset={tiny_ds['root']}", f"data.refs={tiny_refs}",
                     "variant=banana", "progress=false"])
    assert rc == 2
    assert "'variant'" in one_line_error(capsys.readouterr().err)


def test_out_that_is_a_file_or_not_writable_is_a_clear_error(tiny_ds, tmp_path, run_eval,
                                                             monkeypatch):
    csv = _results_csv(tiny_ds, tmp_path)
    f = tmp_path / "afile"
    f.write_text("x")
    rc, err = run_eval("--dataset", tiny_ds["root"], "--results", csv, "--out", f, *FAST)
    assert rc == 2 and "existing file" in one_line_error(err)
    ro = tmp_path / "ro"
    ro.mkdir()
    real = os.access
    monkeypatch.setattr(os, "access", lambda p, m: False if Path(p) == ro else real(p, m))
    rc, err = run_eval("--dataset", tiny_ds["root"], "--results", csv, "--out", ro, *FAST)
    assert rc == 2 and "cannot write" in one_line_error(err)


def test_write_error_while_running_is_one_line(tiny_ds, tmp_path, run_eval, monkeypatch):
    import errno

    from mrpe_dr.eval import results_mode

    csv = _results_csv(tiny_ds, tmp_path)

    def readonly(*a, **k):
        raise OSError(errno.EROFS, "Read-only file system", str(tmp_path / "o" / "results.csv"))
    monkeypatch.setattr(results_mode.bop, "save_results_csv", readonly)
    rc, err = run_eval("--dataset", tiny_ds["root"], "--results", csv, "--out", tmp_path / "o",
                       *FAST)
    assert rc == 2
    assert "Read-only file system" in one_line_error(err)


# ---------------------------------------------------------------------------------------------
# training inputs, Ctrl-C
# ---------------------------------------------------------------------------------------------

def test_train_missing_references_is_a_clear_error(tiny_ds, tmp_path, capsys):
    from mrpe_dr import train

    cfg = Path(__file__).resolve().parents[2] / "configs" / "train.yaml"
    rc = train.main(["--config", str(cfg), f"out={tmp_path / 'run'}",
                     f"data.dataset={tiny_ds['root']}", f"data.refs={tmp_path / 'no_refs'}",
                     "progress=false"])
    assert rc == 2
    msg = one_line_error(capsys.readouterr().err)
    assert "no_refs" in msg and "render-refs" in msg


def test_ctrl_c_is_one_clean_line(tiny_ds, tiny_ckpt, tmp_path, monkeypatch, capsys):
    from mrpe_dr import eval as ev
    from mrpe_dr import train
    from mrpe_dr.refs import __main__ as refs_main

    def interrupt(*a, **k):
        raise KeyboardInterrupt
    monkeypatch.setattr("mrpe_dr.eval.cli.run", interrupt)
    assert ev.main(["--dataset", tiny_ds["root"], "--checkpoint", str(tiny_ckpt), "--out",
                    str(tmp_path / "o")]) == 130
    err = capsys.readouterr().err
    assert "Traceback" not in err and "interrupted" in err and "rerun" in err
    monkeypatch.setattr(train, "Trainer", interrupt)
    cfg = Path(__file__).resolve().parents[2] / "configs" / "train.yaml"
    assert train.main(["--config", str(cfg), f"out={tmp_path / 't'}"]) == 130
    err = capsys.readouterr().err
    assert "Traceback" not in err and "interrupted" in err and "rerun" in err
    monkeypatch.setattr("mrpe_dr.refs.render_refs.build_references", interrupt)
    cfgr = Path(__file__).resolve().parents[2] / "configs" / "refs.yaml"
    assert refs_main.main(["--config", str(cfgr), f"dataset={tiny_ds['root']}"]) == 130
    err = capsys.readouterr().err
    assert "Traceback" not in err and "interrupted" in err
