"""Config loading: yaml + dotted overrides, validation errors that name the key and the source."""

from dataclasses import dataclass, field
from typing import Literal, Optional

import pytest
import yaml

from mrpe_dr.config import ConfigError, check_choices, describe, load_config, save_resolved, to_dict
from mrpe_dr.model import MRPEConfig
from mrpe_dr.model.extractor import ExtractorConfig
from mrpe_dr.model.heads import PoseHeadConfig


@dataclass
class Optim:
    lr: float = 2e-4
    """learning rate"""
    steps: int = field(default=100, metadata={"min": 1})
    """number of steps"""


@dataclass
class Demo:
    name: str = "run"
    """run name"""
    device: Literal["cpu", "cuda"] = "cpu"
    """torch device"""
    flip: bool = False
    """random flips"""
    ids: tuple[int, ...] = (1, 2)
    """object ids"""
    out: Optional[str] = None
    """output folder"""
    optim: Optim = field(default_factory=Optim)
    """optimizer section"""


def write(tmp_path, data):
    p = tmp_path / "c.yaml"
    p.write_text(yaml.safe_dump(data))
    return p


def test_defaults_file_and_overrides(tmp_path):
    p = write(tmp_path, {"name": "a", "optim": {"lr": 1e-3}})
    cfg = load_config(Demo, p, ["optim.steps=7", "flip=true", "ids=[3,4,5]", "device=cuda"])
    assert cfg.name == "a" and cfg.optim.lr == 1e-3 and cfg.optim.steps == 7
    assert cfg.flip is True and cfg.ids == (3, 4, 5) and cfg.device == "cuda"
    assert load_config(Demo).optim.steps == 100


@pytest.mark.parametrize("data, needle", [
    ({"nam": "x"}, "unknown key 'nam'"),
    ({"optim": {"lrr": 1}}, "unknown key 'optim.lrr'"),
    ({"optim": {"steps": "many"}}, "key 'optim.steps': expected int"),
    ({"optim": {"steps": 0}}, "key 'optim.steps': must be >= 1"),
    ({"device": "tpu"}, "key 'device': expected one of"),
    ({"flip": 3}, "key 'flip': expected bool"),
    ({"optim": 5}, "key 'optim': expected a mapping"),
])
def test_file_errors_name_key_and_file(tmp_path, data, needle):
    p = write(tmp_path, data)
    with pytest.raises(ConfigError) as e:
        load_config(Demo, p)
    assert needle in str(e.value) and str(p) in str(e.value)


@pytest.mark.parametrize("ov, needle", [
    ("optim.stepz=3", "unknown key 'optim.stepz'"),
    ("optim.steps=abc", "key 'optim.steps': expected int"),
    ("noequals", "not of the form key=value"),
    ("name.sub=1", "unknown key 'name.sub'"),
])
def test_override_errors_name_key(tmp_path, ov, needle):
    with pytest.raises(ConfigError) as e:
        load_config(Demo, write(tmp_path, {}), [ov])
    assert needle in str(e.value) and "command line" in str(e.value)


def test_missing_and_bad_yaml(tmp_path):
    with pytest.raises(ConfigError, match="does not exist"):
        load_config(Demo, tmp_path / "nope.yaml")
    bad = tmp_path / "bad.yaml"
    bad.write_text("a: [1, 2\n")
    with pytest.raises(ConfigError, match="not valid yaml"):
        load_config(Demo, bad)


def test_resolved_round_trip(tmp_path):
    cfg = load_config(Demo, None, ["optim.lr=0.5", "out=x"])
    path = save_resolved(cfg, tmp_path / "o")
    again = load_config(Demo, path)
    assert to_dict(again) == to_dict(cfg)
    assert "learning rate" in describe(Demo)


@dataclass
class Choices:
    mode: Literal["a", "b"] = "a"
    """a Literal"""
    maybe: Optional[Literal["x"]] = None
    """an optional Literal"""
    scale: float = field(default=0.1, metadata={"choices": (0.1, 1.0)})
    """numbers: metadata choices"""


def test_check_choices_refuses_a_value_outside_the_literal_or_the_metadata_choices():
    check_choices(Choices())
    check_choices(Choices(mode="b", maybe="x", scale=1.0))
    for bad, key in ((Choices(mode="c"), "mode"), (Choices(maybe="y"), "maybe"),
                     (Choices(scale=0.5), "scale")):
        with pytest.raises(ValueError, match=f"key '{key}': expected one of"):
            check_choices(bad)


def test_describe_lists_a_literals_values():
    assert "mode: {'a', 'b'} = 'a'" in describe(Choices)


@pytest.mark.parametrize("build", [
    lambda: MRPEConfig(precision="fp16"),
    lambda: PoseHeadConfig(fc_activation="gelu"),
    lambda: ExtractorConfig(per_object="tial"),
])
def test_model_configs_built_in_code_refuse_an_unknown_choice(build):
    with pytest.raises(ValueError, match="expected one of"):
        build().validate()
