"""Fixtures of the robustness tests (issue 16): the tiny BOP dataset, references and untrained
checkpoint of the eval tests (``tests/eval/eval_testlib.py``), copies of the dataset to break,
and runners of the commands that return ``(exit status, stderr)``."""

import shutil
import sys
from pathlib import Path

import mrpe_dr  # noqa: F401

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "eval"))
from eval_testlib import build_tiny_dataset, build_tiny_refs, make_checkpoint  # noqa: E402


@pytest.fixture(scope="session")
def tiny_ds(tmp_path_factory):
    root = tmp_path_factory.mktemp("robust_bop")
    return build_tiny_dataset(root)


@pytest.fixture(scope="session")
def tiny_refs(tiny_ds, tmp_path_factory):
    return build_tiny_refs(tiny_ds["root"], tmp_path_factory.mktemp("robust_refs"))


@pytest.fixture(scope="session")
def tiny_ckpt(tiny_ds, tiny_refs, tmp_path_factory):
    p = tmp_path_factory.mktemp("robust_ckpt") / "ckpt.pt"
    return make_checkpoint(p, [1, 2], tiny_refs, tiny_ds["root"])


@pytest.fixture
def ds_copy(tiny_ds, tmp_path):
    """A private copy of the tiny dataset (root path), to break."""
    dst = tmp_path / "ds"
    shutil.copytree(tiny_ds["root"], dst)
    return dst


@pytest.fixture
def run_eval(capsys):
    """``run_eval(*args) -> (rc, stderr)`` of ``python -m mrpe_dr.eval`` in-process."""
    from mrpe_dr import eval as ev

    def run(*args):
        rc = ev.main([str(a) for a in args])
        return rc, capsys.readouterr().err
    return run


def one_line_error(err: str) -> str:
    """The message of a clean failure: one ``error: ...`` line, no traceback."""
    assert "Traceback" not in err, err
    lines = [l for l in err.splitlines() if l.startswith("error: ")]
    assert len(lines) == 1, err
    return lines[0]
