"""Sizes are checked (issue 16, item 3): depth, RGB and mask files at another size than the
camera's are errors naming the file, in eval and in training."""

from __future__ import annotations

from pathlib import Path

import mrpe_dr  # noqa: F401

import cv2
import numpy as np
import pytest

from conftest import one_line_error
from eval_testlib import gt_rows
from mrpe_dr.data import bop


def _halve(path):
    im = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    cv2.imwrite(str(path), im[::2, ::2].copy())


def test_half_size_depth_is_an_error_naming_the_file(ds_copy, tmp_path, run_eval):
    p = bop.depth_path(ds_copy, "test", 1, 1)
    _halve(p)
    csv = tmp_path / "gt.csv"
    bop.save_results_csv(csv, gt_rows(ds_copy))
    rc, err = run_eval("--dataset", ds_copy, "--results", csv, "--out", tmp_path / "o",
                       "n_overlays=0", "progress=false")
    assert rc == 2
    msg = one_line_error(err)
    assert p in msg and "80x60" in msg and "expected 160x120" in msg and "camera.json" in msg
    # without camera.json the first image of the split sets the size
    Path(bop.camera_path(ds_copy)).unlink()
    rc, err = run_eval("--dataset", ds_copy, "--results", csv, "--out", tmp_path / "o",
                       "n_overlays=0", "progress=false")
    assert rc == 2
    msg = one_line_error(err)
    assert p in msg and "first image of the split" in msg
    # vsd=false does not read depth
    rc, err = run_eval("--dataset", ds_copy, "--results", csv, "--out", tmp_path / "o2",
                       "n_overlays=0", "progress=false", "vsd=false")
    assert rc == 0, err


def test_wrong_size_rgb_is_an_error_in_eval(ds_copy, tmp_path, run_eval):
    p = bop.rgb_path(ds_copy, "test", 2, 0)
    _halve(p)
    csv = tmp_path / "gt.csv"
    bop.save_results_csv(csv, gt_rows(ds_copy))
    rc, err = run_eval("--dataset", ds_copy, "--results", csv, "--out", tmp_path / "o",
                       "n_overlays=0", "progress=false", "vsd=false")
    assert rc == 2 and p in one_line_error(err)


def test_wrong_size_mask_is_an_error_in_training(ds_copy):
    from mrpe_dr.data.dataset import QueryCropDataset

    p = bop.mask_visib_path(ds_copy, "train_pbr", 0, 3, 1)
    m = bop.load_mask(p)
    bop.save_mask(p, np.pad(m, ((0, 8), (0, 8))))
    with pytest.raises(bop.BopError) as e:
        QueryCropDataset(ds_copy, "train_pbr", [1, 2])
    assert p in str(e.value) and "168x128" in str(e.value) and "expected 160x120" in str(e.value)


def test_train_cli_names_the_bad_mask(ds_copy, tmp_path, capsys):
    from mrpe_dr import train

    p = bop.mask_visib_path(ds_copy, "train_pbr", 0, 0, 0)
    _halve(p)
    cfg = Path(__file__).resolve().parents[2] / "configs" / "train.yaml"
    rc = train.main(["--config", str(cfg), f"out={tmp_path / 'run'}", f"data.dataset={ds_copy}",
                     "progress=false"])
    assert rc == 2
    assert p in one_line_error(capsys.readouterr().err)
