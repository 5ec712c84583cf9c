"""Fixtures of the eval tests: the tiny BOP dataset, its references and an untrained checkpoint
(builders in ``eval_testlib``)."""

import mrpe_dr  # noqa: F401

import pytest

from eval_testlib import build_tiny_dataset, build_tiny_refs, make_checkpoint


@pytest.fixture(scope="session")
def tiny_ds(tmp_path_factory):
    root = tmp_path_factory.mktemp("tiny_bop")
    return build_tiny_dataset(root)


@pytest.fixture(scope="session")
def tiny_refs(tiny_ds, tmp_path_factory):
    return build_tiny_refs(tiny_ds["root"], tmp_path_factory.mktemp("refs"))


@pytest.fixture(scope="session")
def tiny_ckpt(tiny_ds, tiny_refs, tmp_path_factory):
    p = tmp_path_factory.mktemp("ckpt") / "ckpt.pt"
    return make_checkpoint(p, [1, 2], tiny_refs, tiny_ds["root"])
