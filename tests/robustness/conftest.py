"""Fixtures of the robustness tests (issue 16): copies of the tiny BOP dataset (``tiny_ds``,
``tests/conftest.py``) to break, and runners of the commands that return ``(exit status,
stderr)``."""

import shutil

import pytest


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
