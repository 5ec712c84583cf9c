"""BOP19 results CSV: load (strict or skipping malformed rows), save, and the incremental
:class:`ResultsWriter` (append + fsync per write)."""

from __future__ import annotations

import os
from typing import Iterable, Mapping

import numpy as np

from ...fsio import atomic_write_bytes
from .errors import BopError, _arr_out, checked_number, required_field
from .files import MM_PER_M, _read_bytes

RESULTS_HEADER = "scene_id,im_id,obj_id,score,R,t,time"


# ----------------------------------------------------------------------------------------------
# results CSV
# ----------------------------------------------------------------------------------------------

def _parse_result_line(line: str):
    """-> (row, None) or (None, (field, message))."""
    elems = line.split(",")
    if len(elems) != 7:
        return None, ("row", f"expected 7 comma-separated fields "
                             f"({RESULTS_HEADER}), got {len(elems)}")
    row = {}
    for name, txt in zip(("scene_id", "im_id", "obj_id"), elems[:3]):
        try:
            row[name] = int(txt.strip())
        except ValueError:
            return None, (name, f"expected an integer, got {txt.strip()!r}")
    for name, txt, n in (("score", elems[3], 1), ("R", elems[4], 9), ("t", elems[5], 3),
                         ("time", elems[6], 1)):
        parts = txt.split()
        try:
            vals = np.array([float(p) for p in parts], np.float64)
        except ValueError:
            return None, (name, f"expected {n} space-separated number(s), got {txt.strip()!r}")
        if len(vals) != n:
            return None, (name, f"expected {n} space-separated number(s), got {len(vals)}")
        if not np.all(np.isfinite(vals)):
            return None, (name, f"expected finite numbers, got {txt.strip()!r}")
        row[name] = vals
    row["score"] = float(row["score"][0])
    row["time"] = float(row["time"][0])
    row["R"] = row["R"].reshape(3, 3)
    row["t"] = row["t"] / MM_PER_M
    return {k: row[k] for k in ("scene_id", "im_id", "obj_id", "score", "R", "t", "time")}, None


def load_results_csv(path, strict: bool = False) -> tuple[list[dict], list[str]]:
    """BOP19 results CSV -> (rows, errors). Each row: dict(scene_id, im_id, obj_id, score,
    R (3,3), t (3,) metres, time). A first line equal to the header is skipped; blank lines are
    ignored. A malformed row raises BopError with ``strict=True``; otherwise it is skipped and
    described in ``errors`` as ``"<file>:<line>: field '<f>': <what was expected>"``. A missing
    file always raises."""
    text = _read_bytes(path, "results CSV").decode("utf-8", errors="replace")
    rows, errors = [], []
    for lineno, line in enumerate(text.splitlines(), 1):
        line = line.strip()
        if not line:
            continue
        if lineno == 1 and line.replace(" ", "") == RESULTS_HEADER:
            continue
        row, err = _parse_result_line(line)
        if err is None:
            rows.append(row)
            continue
        field, msg = err
        if strict:
            raise BopError(f"line {lineno}: field '{field}': {msg}", path, field)
        errors.append(f"{os.fspath(path)}:{lineno}: field '{field}': {msg}")
    return rows, errors


def _fmt_num(x: float) -> str:
    return repr(float(x))


def _format_result_rows(rows: Iterable[Mapping], path) -> list[str]:
    lines = []
    for i, r in enumerate(rows):
        where = f"row {i}"
        ids = [checked_number(required_field(r, f, path, where), path, where, f, integer=True)
               for f in ("scene_id", "im_id", "obj_id")]
        score = checked_number(required_field(r, "score", path, where), path, where, "score")
        R = _arr_out(required_field(r, "R", path, where), (3, 3), path, where, "R").reshape(-1)
        t = _arr_out(required_field(r, "t", path, where), (3,), path, where, "t") * MM_PER_M
        tm = checked_number(r.get("time", -1.0), path, where, "time")
        lines.append(",".join([str(ids[0]), str(ids[1]), str(ids[2]), _fmt_num(score),
                               " ".join(_fmt_num(x) for x in R),
                               " ".join(_fmt_num(x) for x in t), _fmt_num(tm)]))
    return lines


def save_results_csv(path, rows: Iterable[Mapping]) -> None:
    """Write a BOP19 results CSV from rows dict(scene_id, im_id, obj_id, score, R (3,3),
    t (3,) metres, time seconds (default -1)); t is written in mm."""
    lines = [RESULTS_HEADER] + _format_result_rows(rows, path)
    atomic_write_bytes(path, ("\n".join(lines) + "\n").encode("utf-8"))


class ResultsWriter:
    """Incremental BOP19 results CSV writer: each :meth:`write` appends its rows, flushes and
    fsyncs, so a crash loses nothing already written. Opening an existing non-empty file appends
    to it (its first line must be the header; a torn last line is terminated so that it stays
    one malformed row, reported by :func:`load_results_csv`); ``append=False`` truncates."""

    def __init__(self, path, append: bool = True):
        self.path = os.fspath(path)
        os.makedirs(os.path.dirname(os.path.abspath(self.path)), exist_ok=True)
        prefix = b""
        if append and os.path.isfile(self.path) and os.path.getsize(self.path) > 0:
            with open(self.path, "rb") as f:
                first = f.readline().decode("utf-8", errors="replace").strip()
                f.seek(-1, os.SEEK_END)
                last = f.read(1)
            if first.replace(" ", "") != RESULTS_HEADER:
                raise BopError(f"cannot append: first line is {first[:60]!r}, expected the header "
                               f"{RESULTS_HEADER!r}", self.path, "header")
            if last != b"\n":
                prefix = b"\n"
            self._f = open(self.path, "ab")
        else:
            self._f = open(self.path, "wb")
            prefix = (RESULTS_HEADER + "\n").encode("utf-8")
        if prefix:
            self._sync(prefix)

    def _sync(self, data: bytes) -> None:
        self._f.write(data)
        self._f.flush()
        os.fsync(self._f.fileno())

    def write(self, rows: Iterable[Mapping]) -> None:
        """Validate and append rows (see :func:`save_results_csv`), then flush + fsync."""
        if self._f is None:
            raise BopError("write after close()", self.path)
        lines = _format_result_rows(rows, self.path)
        if lines:
            self._sync(("\n".join(lines) + "\n").encode("utf-8"))

    def close(self) -> None:
        if self._f is not None:
            self._f.close()
            self._f = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
        return False
