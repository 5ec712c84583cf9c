"""Fixtures shared by the test packages, built once per session: the tiny BOP dataset of
``tests/eval/eval_testlib.py`` (two objects; a test and a train_pbr split), its references and
an untrained checkpoint. Tests that break a dataset work on a copy (``ds_copy`` in
``tests/robustness``)."""

import sys
from pathlib import Path

import mrpe_dr  # noqa: F401

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent / "eval"))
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
