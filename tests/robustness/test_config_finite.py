"""NaN / inf never pass the config loader (issue 16, item 4): every float key of every command is
refused with a message naming the key, in the yaml file and on the command line."""

from __future__ import annotations

import dataclasses
import typing
from pathlib import Path

import mrpe_dr  # noqa: F401

import pytest

from conftest import one_line_error
from mrpe_dr.config import ConfigError, load_config


def _classes():
    from mrpe_dr.eval import EvalConfig
    from mrpe_dr.refs.render_refs import RefsConfig
    from mrpe_dr.synth.generate import SynthConfig
    from mrpe_dr.train import TrainConfig

    return [EvalConfig, TrainConfig, SynthConfig, RefsConfig]


def _float_keys(cls, prefix=""):
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        tp = hints[f.name]
        if dataclasses.is_dataclass(tp):
            yield from _float_keys(tp, prefix + f.name + ".")
        elif tp is float or float in typing.get_args(tp):
            args = typing.get_args(tp)
            if typing.get_origin(tp) is tuple and args and args[-1] is not Ellipsis:
                yield prefix + f.name, "[{}" + ", 1.0" * (len(args) - 1) + "]"  # fixed arity
            elif typing.get_origin(tp) in (list, tuple):
                yield prefix + f.name, "[1.0, {}]"
            else:
                yield prefix + f.name, "{}"


CASES = [(c, k, t) for c in _classes() for k, t in _float_keys(c)]


def test_there_are_float_keys():
    keys = {k for _, k, _ in CASES}
    assert {"loss.lambda_feat", "vsd_delta", "crop_scale", "max_sym_disc_step"} <= keys


@pytest.mark.parametrize("cls,key,tmpl", CASES, ids=[f"{c.__name__}:{k}" for c, k, _ in CASES])
def test_nan_and_inf_are_refused_on_the_command_line(cls, key, tmpl):
    for text in ("nan", ".nan", "inf", "-.inf"):
        with pytest.raises(ConfigError, match=rf"key '{key}(\[\d\])?': expected a finite number"):
            load_config(cls, None, [f"{key}={tmpl.format(text)}"])


def test_nan_in_a_yaml_file_names_the_file(tmp_path):
    from mrpe_dr.train import TrainConfig

    p = tmp_path / "t.yaml"
    p.write_text("loss:\n  lambda_feat: .nan\n")
    with pytest.raises(ConfigError, match=r"t\.yaml: key 'loss.lambda_feat': expected a finite"):
        load_config(TrainConfig, p)


def test_eval_cli_refuses_nan(tiny_ds, tmp_path, run_eval):
    for ov in ("vsd_delta=nan", "crop_scale=nan", "max_sym_disc_step=inf"):
        rc, err = run_eval("--dataset", tiny_ds["root"], "--results", tmp_path / "x.csv",
                           "--out", tmp_path / "o", ov)
        assert rc == 2
        assert ov.split("=")[0] in one_line_error(err)


def test_train_cli_refuses_nan(tmp_path, capsys):
    from mrpe_dr import train

    cfg = Path(__file__).resolve().parents[2] / "configs" / "train.yaml"
    rc = train.main(["--config", str(cfg), f"out={tmp_path / 'o'}", "loss.lambda_feat=nan"])
    assert rc == 2
    assert "loss.lambda_feat" in one_line_error(capsys.readouterr().err)
