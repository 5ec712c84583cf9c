"""Run bookkeeping shared by the commands that write an output folder (synth, refs, train, eval):
one writer per folder, the identity of a run, and which command a folder belongs to.

Lock
    :class:`RunLock` creates ``<folder>/<name>`` (``O_EXCL``, holding the pid) for the lifetime
    of a run; a second process on the same folder is refused with a message naming the holder's
    pid. A lock left by a dead process (its pid is gone) is taken over. synth uses
    ``.synth.lock``, refs ``.refs.lock``, train and eval ``.run.lock``.

Identity
    ``<folder>/run.json`` records what a run's outputs depend on: the command, the content hash
    of its input files (a checkpoint, the dataset's annotation files, a detections file, the
    references' index), the dataset and split, and the config keys that change the results.
    Resuming into a folder whose identity differs is refused (:func:`check_identity`), with the
    first differing keys and how to start fresh; so rows from two checkpoints, datasets or
    configs never end up in one results file.

Ownership
    :func:`claim_folder` refuses an output folder that holds another command's run (an eval into
    a training folder would replace its ``config.yaml``): a ``run.json`` of another command, or
    the marker files of one (``last.pt`` of train, ``progress.jsonl`` of eval,
    ``dataset_info.json`` of synth, ``refs.json`` of refs).

Writes are atomic (:mod:`mrpe_dr.fsio`).
"""

from __future__ import annotations

import hashlib
import json
import os
import platform
from pathlib import Path
from typing import Iterable

from .fsio import atomic_write_text, pid_alive

__all__ = ["RunError", "RunLock", "file_sha256", "files_digest", "dataset_digest",
           "read_identity", "write_identity", "check_identity", "claim_folder", "IDENTITY_FILE",
           "check_writable_dir", "check_device", "check_variant", "cli_call", "cpu_name"]

IDENTITY_FILE = "run.json"
MARKERS = {"train": ("last.pt", "log.jsonl"), "eval": ("progress.jsonl", "metrics.json"),
           "synth": ("dataset_info.json",), "refs": ("refs.json",)}


class RunError(ValueError):
    """An output folder cannot be used for this run (the message says why and what to do)."""


def cpu_name() -> str:
    """The CPU model for the record beside every timing: ``/proc/cpuinfo``'s model name (else
    ``platform.processor()``)."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine() or "unknown"


# ----------------------------------------------------------------------------------------------
# content hashes
# ----------------------------------------------------------------------------------------------

def file_sha256(path) -> str:
    """sha256 of a file's content (hex)."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def files_digest(paths: Iterable, base=None) -> str:
    """sha256 over the (relative) names and contents of ``paths``; a missing file counts as
    missing (so creating it changes the digest)."""
    h = hashlib.sha256()
    for p in paths:
        p = Path(p)
        name = os.path.relpath(p, base) if base is not None else str(p)
        h.update(name.encode() + b"\0")
        h.update((file_sha256(p) if p.is_file() else "missing").encode() + b"\n")
    return h.hexdigest()


def dataset_digest(root, split: str, scene_ids: Iterable[int] | None = None) -> str:
    """Digest of what a dataset's annotations say about a split: ``models/models_info.json``,
    ``camera.json``, ``test_targets_bop19.json`` and each scene's ``scene_camera.json``,
    ``scene_gt.json`` and ``scene_gt_info.json`` (the images are not hashed: they are many, and
    a dataset that is regenerated changes its annotations)."""
    from .data import bop

    root = Path(root)
    paths = [bop.models_info_path(root), bop.camera_path(root), bop.test_targets_path(root)]
    if scene_ids is None:
        try:
            scene_ids = bop.list_scenes(root, split)
        except bop.BopError:
            scene_ids = []
    for s in sorted(scene_ids):
        paths += [bop.scene_camera_path(root, split, s), bop.scene_gt_path(root, split, s),
                  bop.scene_gt_info_path(root, split, s)]
    return files_digest(paths, base=root)


# ----------------------------------------------------------------------------------------------
# folder checks
# ----------------------------------------------------------------------------------------------

def check_writable_dir(folder, key: str = "out", error=RunError) -> Path:
    """Create ``folder`` if needed; refuse an existing file or a folder we cannot write in."""
    p = Path(folder)
    if p.exists() and not p.is_dir():
        raise error(f"key '{key}': {p} is an existing file, expected a folder (or a path to "
                    f"create)")
    try:
        p.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise error(f"key '{key}': cannot create the folder {p}: {e.strerror or e}") from None
    if not os.access(p, os.W_OK | os.X_OK):
        raise error(f"key '{key}': cannot write in {p} (permission denied); choose another "
                    f"{key}=...")
    return p


class RunLock:
    """``<folder>/<name>`` holding our pid while the run lasts (module docstring).

    Args:
        folder: the output folder (created).
        name: the lock file's name.
        what: the command, for the message (``eval``, ``train``, ...).
        error: the exception class to raise (a ValueError subclass).
    """

    def __init__(self, folder, name: str = ".run.lock", what: str = "another run",
                 error=RunError):
        self.folder = Path(folder)
        self.path = self.folder / name
        self.what, self.error = what, error
        self.held = False

    def __enter__(self):
        for _ in range(3):
            try:
                fd = os.open(self.path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
            except FileExistsError:
                try:
                    pid = int(self.path.read_text().strip() or "0")
                except (OSError, ValueError):
                    pid = 0
                if pid != os.getpid() and pid_alive(pid):
                    raise self.error(f"{self.folder} is in use by {self.what} process {pid} "
                                     f"(lock file {self.path}); wait for it to finish or stop "
                                     f"it, or choose another output folder") from None
                self.path.unlink(missing_ok=True)  # left by a dead process
                continue
            except OSError as e:
                raise self.error(f"cannot write in {self.folder}: {e.strerror or e}") from None
            try:
                os.write(fd, str(os.getpid()).encode())
            finally:
                os.close(fd)
            self.held = True
            return self
        raise self.error(f"cannot take the lock {self.path}")

    def __exit__(self, *exc):
        if self.held:
            self.path.unlink(missing_ok=True)
            self.held = False
        return False


# ----------------------------------------------------------------------------------------------
# identity
# ----------------------------------------------------------------------------------------------

def read_identity(folder) -> dict | None:
    """The ``run.json`` of ``folder`` (None when absent); malformed JSON raises RunError."""
    p = Path(folder) / IDENTITY_FILE
    if not p.is_file():
        return None
    try:
        d = json.loads(p.read_text())
    except (ValueError, UnicodeDecodeError) as e:
        raise RunError(f"{p}: not valid JSON ({e}); remove it (or the folder) to start over")
    if not isinstance(d, dict):
        raise RunError(f"{p}: expected a JSON object; remove it (or the folder) to start over")
    return d


def write_identity(folder, ident: dict) -> Path:
    return atomic_write_text(Path(folder) / IDENTITY_FILE,
                             json.dumps(ident, indent=1, sort_keys=True) + "\n")


def _command_of(ident: dict) -> str | None:
    if "command" in ident:
        return ident["command"]
    return "eval" if "mode" in ident else None  # run.json of eval before it had 'command'


def claim_folder(folder, command: str, error=RunError) -> None:
    """Refuse ``folder`` when it holds another command's outputs (module docstring)."""
    folder = Path(folder)
    ident = read_identity(folder) if folder.is_dir() else None
    other = _command_of(ident) if ident is not None else None
    if other is None:
        for cmd, names in MARKERS.items():
            if cmd != command and any((folder / n).exists() for n in names):
                other = cmd
                break
    if other is not None and other != command:
        raise error(f"{folder} holds the outputs of a {other} run; {command} would overwrite "
                    f"them (config.yaml, ...): choose another output folder")


def check_identity(folder, ident: dict, fresh_hint: str, error=RunError,
                   added_defaults: dict | None = None) -> bool:
    """Compare ``ident`` with the ``run.json`` of ``folder``: True when it matches (resume),
    False when there is none; a mismatch raises ``error`` naming the keys that differ and
    ``fresh_hint`` (how to start fresh).

    ``added_defaults``: nested like ``ident``, the value each key has by default. A key that the
    old ``run.json`` lacks matches when its new value is that default: an option added to the
    code after the run started, left at its default (which keeps the old behaviour), does not
    change the run."""
    old = read_identity(folder)
    if old is None:
        return False
    new, old = _flatten(json.loads(json.dumps(ident))), _flatten(old)
    dflt = _flatten(json.loads(json.dumps(added_defaults))) if added_defaults else {}
    diff = [k for k in sorted(set(new) | set(old)) if old.get(k) != new.get(k)
            and not (k not in old and k in dflt and new.get(k) == dflt[k])]
    if diff:
        k = diff[0]
        more = f" (and {len(diff) - 1} more: {', '.join(diff[1:4])})" if len(diff) > 1 else ""
        raise error(f"{folder} holds a run with other inputs or settings: {k} is "
                    f"{_short(old.get(k))} there, {_short(new.get(k))} now{more}; {fresh_hint}")
    return True


def _flatten(d: dict, prefix: str = "") -> dict:
    """Nested mappings -> one level with dotted keys (so a message names the leaf key)."""
    out = {}
    for k, v in d.items():
        if isinstance(v, dict) and v:
            out.update(_flatten(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def _short(v) -> str:
    t = repr(v)
    return t if len(t) <= 80 else t[:77] + "..."


# ----------------------------------------------------------------------------------------------
# devices, and the command-line wrapper
# ----------------------------------------------------------------------------------------------

def check_device(device: str, error=RunError, key: str = "device") -> None:
    """Refuse a torch device that is not ``cpu``, ``cuda`` or ``cuda:N``, or a CUDA device that
    this torch cannot use."""
    import re

    if not re.fullmatch(r"cpu|cuda(:\d+)?", str(device)):
        raise error(f"key '{key}': expected cpu, cuda or cuda:N, got {device!r}")
    if str(device).startswith("cuda"):
        import torch

        if not torch.cuda.is_available():
            raise error(f"key '{key}': expected a usable device, but {device} was requested and "
                        f"torch.cuda.is_available() is False; use {key}=cpu")
        idx = int(str(device).split(":")[1]) if ":" in str(device) else 0
        if idx >= torch.cuda.device_count():
            raise error(f"key '{key}': expected one of cuda:0..cuda:"
                        f"{torch.cuda.device_count() - 1}, got {device!r}")


def check_variant(variant: str, error=RunError, key: str = "variant") -> None:
    """Refuse a Mitsuba variant that cannot be used (:func:`mrpe_dr.render.variant_problem`)."""
    from .render import variant_problem

    why = variant_problem(variant)
    if why is not None:
        raise error(f"key '{key}': {why}")


def cli_call(fn, errors: tuple, prog: str) -> tuple[int, object]:
    """Run ``fn()`` for a command line: the expected errors (``errors``), a failed file write
    (``OSError``) and Ctrl-C become one line on stderr instead of a traceback. Returns
    ``(exit status, fn's result or None)``: 0, 2 (bad input / cannot write) or 130 (interrupted)."""
    import sys

    try:
        return 0, fn()
    except errors as e:
        print(f"error: {e}", file=sys.stderr)
    except OSError as e:  # a read-only or full disk, a folder removed under us
        print(f"error: {e}", file=sys.stderr)
    except KeyboardInterrupt:
        print(f"{prog}: interrupted; rerun the same command to resume (finished work is kept)",
              file=sys.stderr)
        return 130, None
    return 2, None
