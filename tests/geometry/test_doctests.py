"""The ``Example:`` lines in the docstrings of the geometry modules a user calls run as doctests."""

import doctest

import pytest

from mrpe_dr.geometry import camera, checks, encoding, rotations


@pytest.mark.parametrize("module", [camera, checks, encoding, rotations],
                         ids=lambda m: m.__name__.rsplit(".", 1)[-1])
def test_docstring_examples(module):
    res = doctest.testmod(module, optionflags=doctest.NORMALIZE_WHITESPACE)
    assert res.attempted > 0, f"{module.__name__} has no doctest example"
    assert res.failed == 0, f"{res.failed} of {res.attempted} examples of {module.__name__} failed"
