"""Runs never mix (issue 16, item 2): a resumed eval whose checkpoint changed, a second writer on
the same folder, an eval into a training folder, a training resumed with other settings."""

from __future__ import annotations

import json
import os
import shutil

import mrpe_dr  # noqa: F401

import pytest

from conftest import one_line_error
from eval_testlib import N_TARGETS, make_checkpoint
from mrpe_dr.data import bop

TINY = ["data.num_workers=0", "model.extractor.n_freqs=3",
        "model.extractor.widths=[8,8,8,8]", "model.extractor.decoder_widths=[8,8,8,8,8,8]",
        "model.extractor.embed_dim=8", "model.head.conv_widths=[8,8,8]",
        "model.head.fc_dims=[16,16]", "model.head.groups=4", "progress=false",
        "optim.batch_size=2", "log_every=1", "ckpt_every=1"]
FAST = ["vsd=false", "n_overlays=0", "progress=false", "n_iters=1", "warmup=false"]


def _model_eval(run_eval, root, ckpt, out, *extra):
    return run_eval("--dataset", root, "--checkpoint", ckpt, "--out", out, *FAST, *extra)


def test_resume_after_the_checkpoint_changed_is_refused(tiny_ds, tiny_ckpt, tiny_refs, tmp_path,
                                                        run_eval):
    root = tiny_ds["root"]
    ckpt = tmp_path / "last.pt"
    shutil.copy(tiny_ckpt, ckpt)
    out = tmp_path / "eval"
    rc, err = _model_eval(run_eval, root, ckpt, out)
    assert rc == 0, err
    # killed halfway: two images recorded
    prog = (out / "progress.jsonl").read_text().splitlines()
    (out / "progress.jsonl").write_text("\n".join(prog[:2]) + "\n")
    # a resumed `just train` replaced the checkpoint in place
    make_checkpoint(ckpt, [1, 2], tiny_refs, root, seed=7)
    before = (out / "results.csv").read_bytes()
    rc, err = _model_eval(run_eval, root, ckpt, out)
    assert rc == 2
    msg = one_line_error(err)
    assert "checkpoint_sha256" in msg and "resume=false" in msg and "another out" in msg
    assert (out / "results.csv").read_bytes() == before  # nothing appended
    # starting fresh as the message says gives one row per target, all from the new weights
    rc, err = _model_eval(run_eval, root, ckpt, out, "resume=false")
    assert rc == 0, err
    rows, errors = bop.load_results_csv(out / "results.csv")
    assert errors == [] and len(rows) == N_TARGETS


def test_resume_after_the_dataset_annotations_changed_is_refused(tiny_ds, tiny_ckpt, ds_copy,
                                                                 tmp_path, run_eval):
    out = tmp_path / "eval"
    rc, err = _model_eval(run_eval, ds_copy, tiny_ckpt, out, "max_images=1")
    assert rc == 0, err
    p = bop.scene_gt_info_path(ds_copy, "test", 1)
    p_text = open(p).read()
    with open(p, "w") as f:
        f.write(p_text.replace('"visib_fract": 1.0', '"visib_fract": 0.99', 1) + " ")
    rc, err = _model_eval(run_eval, ds_copy, tiny_ckpt, out, "max_images=1")
    assert rc == 2 and "dataset_digest" in one_line_error(err)


def test_a_second_eval_on_the_same_out_is_refused(tiny_ds, tiny_ckpt, tmp_path, run_eval):
    out = tmp_path / "eval"
    out.mkdir()
    (out / ".run.lock").write_text(str(os.getppid()))  # a live process holds the folder
    rc, err = _model_eval(run_eval, tiny_ds["root"], tiny_ckpt, out)
    assert rc == 2
    msg = one_line_error(err)
    assert f"in use by eval process {os.getppid()}" in msg and ".run.lock" in msg
    assert not (out / "results.csv").exists()
    # a lock left by a dead process is taken over
    (out / ".run.lock").write_text("999999999")
    rc, err = _model_eval(run_eval, tiny_ds["root"], tiny_ckpt, out, "max_images=1")
    assert rc == 0, err
    assert not (out / ".run.lock").exists()


@pytest.mark.parametrize("mode", ["results", "model"])
def test_eval_into_a_training_folder_is_refused(tiny_ds, tiny_ckpt, tmp_path, run_eval, mode):
    train_out = tmp_path / "train"
    train_out.mkdir()
    shutil.copy(tiny_ckpt, train_out / "last.pt")
    (train_out / "config.yaml").write_text("seed: 0\n")
    (train_out / "log.jsonl").write_text("")
    csv = tmp_path / "gt.csv"
    csv.write_text(bop.RESULTS_HEADER + "\n")
    src = ("--results", csv) if mode == "results" else ("--checkpoint", train_out / "last.pt")
    rc, err = run_eval("--dataset", tiny_ds["root"], *src, "--out", train_out, *FAST)
    assert rc == 2
    assert "train run" in one_line_error(err)
    assert (train_out / "config.yaml").read_text() == "seed: 0\n"


def _train_cfg(ds, refs, out, *extra):
    from mrpe_dr.config import load_config
    from mrpe_dr.train import TrainConfig

    return load_config(TrainConfig, None, [f"out={out}", f"data.dataset={ds}",
                                           f"data.refs={refs}"] + TINY + list(extra))


def test_train_resume_with_other_settings_or_a_second_trainer_is_refused(tiny_ds, tiny_refs,
                                                                         tmp_path):
    from mrpe_dr.config import ConfigError
    from mrpe_dr.train import Trainer

    out = tmp_path / "train"
    Trainer(_train_cfg(tiny_ds["root"], tiny_refs, out, "optim.steps=1")).run()
    ident = json.loads((out / "run.json").read_text())
    assert ident["command"] == "train" and ident["dataset_digest"]
    # more steps: a legitimate resume
    tr = Trainer(_train_cfg(tiny_ds["root"], tiny_refs, out, "optim.steps=2"))
    tr.run()
    assert tr.step == 2
    # another loss weight: refused, the checkpoint is left alone
    before = (out / "last.pt").read_bytes()
    tr = Trainer(_train_cfg(tiny_ds["root"], tiny_refs, out, "optim.steps=3",
                            "loss.lambda_feat=2.0"))
    with pytest.raises(ConfigError, match=r"lambda_feat.*resume=false"):
        tr.run()
    assert (out / "last.pt").read_bytes() == before
    # a second trainer while the first one runs
    (out / ".run.lock").write_text(str(os.getppid()))
    tr = Trainer(_train_cfg(tiny_ds["root"], tiny_refs, out, "optim.steps=3"))
    with pytest.raises(ConfigError, match="in use by train process"):
        tr.run()
    (out / ".run.lock").unlink()
    # training into an eval folder
    ev = tmp_path / "ev"
    ev.mkdir()
    (ev / "metrics.json").write_text("{}")
    tr = Trainer(_train_cfg(tiny_ds["root"], tiny_refs, ev, "optim.steps=1"))
    with pytest.raises(ConfigError, match="eval run"):
        tr.run()


def test_train_run_from_before_a_new_option_resumes_at_its_default(tiny_ds, tiny_refs, tmp_path):
    """A run.json written before an option existed (the key is missing) resumes while the option
    is at its default (the old behaviour) and is refused when it is set otherwise."""
    from mrpe_dr.config import ConfigError
    from mrpe_dr.train import Trainer

    out = tmp_path / "train"
    Trainer(_train_cfg(tiny_ds["root"], tiny_refs, out, "optim.steps=1")).run()
    ident = json.loads((out / "run.json").read_text())
    del ident["config"]["loss"]["sym_canonical"]
    del ident["config"]["model"]["extractor"]["class_head"]
    (out / "run.json").write_text(json.dumps(ident))
    before = (out / "last.pt").read_bytes()
    tr = Trainer(_train_cfg(tiny_ds["root"], tiny_refs, out, "optim.steps=2",
                            "loss.sym_canonical=true"))
    with pytest.raises(ConfigError, match=r"sym_canonical is None there, True now"):
        tr.run()
    assert (out / "last.pt").read_bytes() == before
    tr = Trainer(_train_cfg(tiny_ds["root"], tiny_refs, out, "optim.steps=2"))
    tr.run()
    assert tr.step == 2
