"""Low-level file I/O of the BOP modules: atomic writes, reads that raise :class:`BopError`,
JSON in bop_toolkit's layout (decimal-string keys, numpy values made plain), and the unit of
the files (``MM_PER_M``: millimetres on disk, metres in memory)."""

from __future__ import annotations

import json
import os

import numpy as np

from ...fsio import atomic_write_bytes
from .errors import BopError

MM_PER_M = 1000.0


# ----------------------------------------------------------------------------------------------
# low-level helpers
# ----------------------------------------------------------------------------------------------

def _read_bytes(path, what: str = "file") -> bytes:
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise BopError(f"{what} not found (expected an existing file)", path)
    with open(path, "rb") as f:
        return f.read()


def load_json(path, top: type):
    """The JSON file at ``path``, whose top level must be a ``top`` (dict or list); a
    :class:`BopError` with the line and column of a syntax error."""
    raw = _read_bytes(path, "JSON file")
    try:
        content = json.loads(raw.decode("utf-8"))
    except UnicodeDecodeError as e:
        raise BopError(f"malformed JSON: not UTF-8 ({e})", path) from None
    except json.JSONDecodeError as e:
        raise BopError(f"malformed JSON at line {e.lineno} column {e.colno}: {e.msg}",
                       path) from None
    if not isinstance(content, top):
        raise BopError(f"expected a JSON {'object' if top is dict else 'list'} at top level, "
                       f"got {type(content).__name__}", path)
    return content


def _dump_json_bytes(content) -> bytes:
    """bop_toolkit.inout.save_json layout: one sorted top-level item per line."""
    lines = []
    if isinstance(content, dict):
        items = sorted(content.items(), key=lambda kv: kv[0])
        lines.append("{")
        for i, (k, v) in enumerate(items):
            sep = "," if i != len(items) - 1 else ""
            lines.append(f'  "{k}": {json.dumps(v, sort_keys=True, allow_nan=False)}{sep}')
        lines.append("}")
    elif isinstance(content, list):
        lines.append("[")
        for i, v in enumerate(content):
            sep = "," if i != len(content) - 1 else ""
            lines.append(f"  {json.dumps(v, sort_keys=True, allow_nan=False)}{sep}")
        lines.append("]")
    else:
        lines.append(json.dumps(content, sort_keys=True, allow_nan=False))
    return ("\n".join(lines) + "\n").encode("utf-8")


def save_json(path, content) -> None:
    """Atomic JSON write in bop_toolkit's ``inout.save_json`` layout (one sorted top-level entry
    per line); BopError naming ``path`` for content that is not JSON (NaN and inf included)."""
    try:
        data = _dump_json_bytes(content)
    except (TypeError, ValueError) as e:
        raise BopError(f"content is not JSON-serialisable: {e}", path) from None
    atomic_write_bytes(path, data)


def _int_keys(d: dict, path, what: str) -> dict:
    out = {}
    for k, v in d.items():
        if not (isinstance(k, str) and k.lstrip("-").isdigit()):
            raise BopError(f"key {k!r}: expected a decimal integer key ({what})", path)
        out[int(k)] = v
    return out


def _json_value(v):
    """numpy -> plain Python for pass-through fields."""
    if isinstance(v, np.ndarray):
        return v.tolist()
    if isinstance(v, np.generic):
        return v.item()
    if isinstance(v, dict):
        return {k: _json_value(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_json_value(x) for x in v]
    return v

