"""Fixtures of the training tests: the tiny BOP dataset of the eval tests and its references."""

import sys
from pathlib import Path

import mrpe_dr  # noqa: F401

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "eval"))
from eval_testlib import build_tiny_dataset, build_tiny_refs  # noqa: E402


@pytest.fixture(scope="session")
def train_ds(tmp_path_factory):
    root = tmp_path_factory.mktemp("train_bop")
    return build_tiny_dataset(root)


@pytest.fixture(scope="session")
def train_refs(train_ds, tmp_path_factory):
    return build_tiny_refs(train_ds["root"], tmp_path_factory.mktemp("train_refs"))
