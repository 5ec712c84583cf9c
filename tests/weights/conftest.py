"""Fixtures of the shipped-model tests: the tiny BOP dataset, references and untrained checkpoint
of the eval tests (``tests/eval/eval_testlib.py``)."""

import sys
from pathlib import Path

import mrpe_dr  # noqa: F401

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "eval"))
from eval_testlib import build_tiny_dataset, build_tiny_refs, make_checkpoint  # noqa: E402


@pytest.fixture(scope="session")
def tiny_ds(tmp_path_factory):
    return build_tiny_dataset(tmp_path_factory.mktemp("tiny_bop"))


@pytest.fixture(scope="session")
def tiny_refs(tiny_ds, tmp_path_factory):
    return build_tiny_refs(tiny_ds["root"], tmp_path_factory.mktemp("refs"))


@pytest.fixture(scope="session")
def tiny_ckpt(tiny_ds, tiny_refs, tmp_path_factory):
    p = tmp_path_factory.mktemp("ckpt") / "ckpt.pt"
    return make_checkpoint(p, [1, 2], tiny_refs, tiny_ds["root"])
