"""Atomic file writes: a killed job leaves the previous file or the new one, never half of one.

Every write of this package goes through :func:`atomic_open`: data goes to ``<name>.tmp<pid>``
in the target's folder, is flushed and fsynced, then renamed over the target with
``os.replace`` (atomic on POSIX). On an error the temporary file is removed; a process killed
mid-write leaves only a ``*.tmp<pid>`` file, which readers ignore and which the long jobs
remove with :func:`remove_stale_tmp` once that pid is gone.

The helpers name what they write: bytes, text, JSON, ``.npz`` arrays, a copy of a file.
``torch.save`` and other writers that take a file object use :func:`atomic_open` directly::

    with atomic_open(path) as f:
        torch.save(state, f)
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import shutil
from pathlib import Path

__all__ = ["atomic_open", "atomic_write_bytes", "atomic_write_text", "atomic_write_json",
           "atomic_write_npz", "atomic_copy", "tmp_path_for", "stale_tmp_pid", "remove_stale_tmp",
           "pid_alive", "atomic_replace_dir"]

_TMP = ".tmp"


def tmp_path_for(path) -> Path:
    """The temporary sibling ``<name>.tmp<pid>`` that :func:`atomic_open` writes first."""
    p = Path(path)
    return p.with_name(f"{p.name}{_TMP}{os.getpid()}")


@contextlib.contextmanager
def atomic_open(path):
    """A binary file object whose content replaces ``path`` (creating its folder) when the
    ``with`` block ends without an error; on an error ``path`` is left as it was."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    tmp = tmp_path_for(p)
    try:
        with open(tmp, "wb") as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o644)
        os.replace(tmp, p)
    finally:
        if tmp.exists():
            tmp.unlink()


def atomic_write_bytes(path, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically (creating the folder); returns the path."""
    with atomic_open(path) as f:
        f.write(data)
    return Path(path)


def atomic_write_text(path, text: str) -> Path:
    """:func:`atomic_write_bytes` of UTF-8 text."""
    return atomic_write_bytes(path, text.encode("utf-8"))


def atomic_write_json(path, content, indent: int | None = 1, sort_keys: bool = False) -> Path:
    """``content`` as JSON text with a final newline (:func:`json.dumps` with ``indent`` and
    ``sort_keys``), written atomically."""
    return atomic_write_text(path, json.dumps(content, indent=indent, sort_keys=sort_keys) + "\n")


def atomic_write_npz(path, arrays: dict) -> Path:
    """The arrays of ``arrays`` (name -> array) as an uncompressed ``.npz``, written atomically
    (``numpy.load(path)[name]`` reads each back)."""
    import numpy as np

    buf = io.BytesIO()
    np.savez(buf, **arrays)
    return atomic_write_bytes(path, buf.getvalue())


def atomic_copy(src, dst) -> Path:
    """Copy the file ``src`` to ``dst`` atomically (content only, mode 0644); returns ``dst``."""
    with open(src, "rb") as fin, atomic_open(dst) as fout:
        shutil.copyfileobj(fin, fout)
    return Path(dst)


def atomic_replace_dir(tmp, final) -> Path:
    """Swap the finished folder ``tmp`` (a sibling of ``final``) in place of ``final``: the old
    folder is renamed aside first and deleted after, so readers see either the old or the new
    folder, never a mix; returns ``final``."""
    tmp, final = Path(tmp), Path(final)
    old = None
    if final.exists():
        old = final.with_name(f".{final.name}.old-{os.getpid()}-{tmp.name[-8:]}")
        os.replace(final, old)
    os.replace(tmp, final)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)
    return final


def stale_tmp_pid(name: str) -> int | None:
    """The pid of a temporary file name ``<name>.tmp<pid>`` (as :func:`tmp_path_for` makes
    it); None for any other name."""
    i = name.rfind(_TMP)
    digits = name[i + len(_TMP):] if i > 0 else ""
    return int(digits) if digits.isdigit() else None


def remove_stale_tmp(folder, recursive: bool = False) -> int:
    """Delete the ``*.tmp<pid>`` files in ``folder`` (and its sub-folders when ``recursive``)
    whose writing process is gone; a live writer's file is kept. Returns how many were deleted;
    a missing folder is not an error."""
    folder = Path(folder)
    if not folder.is_dir():
        return 0
    walk = os.walk(folder) if recursive else [(str(folder), None, os.listdir(folder))]
    n = 0
    for dirpath, _, files in walk:
        for name in files:
            pid = stale_tmp_pid(name)
            if pid is None or pid_alive(pid):
                continue
            try:
                os.unlink(os.path.join(dirpath, name))
                n += 1
            except OSError:  # a directory, or removed meanwhile
                pass
    return n


def pid_alive(pid: int) -> bool:
    """Whether a process ``pid`` exists (ours counts; a process of another user counts too)."""
    if pid <= 0:
        return False
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True
