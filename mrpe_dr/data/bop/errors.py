"""BOP I/O errors: :class:`BopError` and the field checks that raise it with the file, the entry
and the field named (numbers, vectors, required fields, arrays given to writers)."""

from __future__ import annotations

import math
import os
from typing import Mapping

import numpy as np


class BopError(ValueError):
    """Bad BOP input or output; the message names the file, the entry and the field."""

    def __init__(self, message: str, path: str | os.PathLike | None = None,
                 field: str | None = None):
        self.path = None if path is None else os.fspath(path)
        self.field = field
        super().__init__(f"{self.path}: {message}" if self.path is not None else message)


# ----------------------------------------------------------------------------------------------
# low-level helpers
# ----------------------------------------------------------------------------------------------

def _is_number(x) -> bool:
    return (isinstance(x, (int, float, np.integer, np.floating))
            and not isinstance(x, (bool, np.bool_)))


def _fail(path, where: str, field: str, expected: str, got) -> BopError:
    text = repr(got)
    if len(text) > 80:
        text = text[:77] + "..."
    loc = f"{where}: " if where else ""
    return BopError(f"{loc}field '{field}': expected {expected}, got {text}", path, field)


def required_field(entry: Mapping, field: str, path, where: str):
    """``entry[field]``; a :class:`BopError` naming ``path``, ``where`` and the field when
    ``entry`` is not a mapping or lacks it."""
    if not isinstance(entry, Mapping):
        raise BopError(f"{where}: expected a JSON object, got {type(entry).__name__}", path)
    if field not in entry:
        raise BopError(f"{where}: missing required field '{field}'", path, field)
    return entry[field]


def checked_number(value, path, where, field, integer=False, nonneg=False) -> float | int:
    """``value`` as a finite float (``integer``: an int; ``nonneg``: >= 0), else a
    :class:`BopError` naming ``path``, ``where`` and ``field``."""
    if isinstance(value, (np.ndarray,)) and value.shape == ():
        value = value.item()
    if not _is_number(value) or not math.isfinite(float(value)):
        raise _fail(path, where, field, "an integer" if integer else "a finite number", value)
    if integer:
        if float(value) != int(value):
            raise _fail(path, where, field, "an integer", value)
        value = int(value)
    else:
        value = float(value)
    if nonneg and value < 0:
        raise _fail(path, where, field, "a non-negative number", value)
    return value


def checked_vector(value, n: int, path, where, field, what: str = "") -> np.ndarray:
    """A flat list of n finite numbers -> float64 (n,)."""
    expected = f"{n} numbers{(' (' + what + ')') if what else ''}"
    if isinstance(value, np.ndarray):
        value = value.tolist()
    if not isinstance(value, (list, tuple)):
        raise _fail(path, where, field, expected, value)
    if len(value) != n:
        raise BopError(f"{where}: field '{field}': expected {expected}, got {len(value)} values",
                       path, field)
    if not all(_is_number(x) for x in value):
        raise _fail(path, where, field, expected, value)
    arr = np.asarray(value, dtype=np.float64)
    if not np.all(np.isfinite(arr)):
        raise _fail(path, where, field, f"{expected}, all finite", value)
    return arr


def _arr_out(value, shape, path, where, field) -> np.ndarray:
    """Validate an in-memory array given to a writer."""
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise _fail(path, where, field, f"an array of shape {shape}", value) from None
    shape = tuple(shape)
    if arr.size != int(np.prod(shape)) or not (arr.shape == shape or arr.ndim == 1
                                               or np.squeeze(arr).shape == shape):
        raise BopError(f"{where}: field '{field}': expected an array of shape {tuple(shape)}, "
                       f"got shape {arr.shape}", path, field)
    if not np.all(np.isfinite(arr)):
        raise _fail(path, where, field, "finite values", value)
    return arr.reshape(shape)

