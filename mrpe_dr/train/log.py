"""The training log ``<out>/log.jsonl`` (one JSON line per logged step) and its picture
``loss.png``; a resumed run first cuts the log back to the step it resumes from."""

from __future__ import annotations

import json
import os
from pathlib import Path

from ..fsio import atomic_write_text

__all__ = ["append_jsonl", "last_logged_step", "truncate_log", "plot_log", "progress_bar",
           "advance_bar"]


def progress_bar(steps: int, step: int, budget_s: float, train_s: float, desc: str):
    """A tqdm bar over ``steps`` from ``step``, or, with a time budget (``budget_s > 0``), over
    the budget's seconds from ``train_s``; move it on with :func:`advance_bar`."""
    from tqdm import tqdm

    if budget_s > 0:
        return tqdm(total=round(budget_s), initial=min(round(train_s), round(budget_s)),
                    desc=f"{desc} (s)", dynamic_ncols=True)
    return tqdm(total=steps, initial=step, desc=desc, dynamic_ncols=True)


def advance_bar(bar, budget_s: float, train_s: float) -> None:
    """One step on a :func:`progress_bar`: +1, or up to ``train_s`` seconds under a budget."""
    bar.update(round(train_s) - bar.n if budget_s > 0 else 1)


def append_jsonl(path: Path, row: dict) -> None:
    """Append ``row`` as one JSON line to ``path`` (flushed and fsynced: a killed run keeps it)."""
    with open(path, "a") as f:
        f.write(json.dumps(row) + "\n")
        f.flush()
        os.fsync(f.fileno())


def last_logged_step(path: Path) -> int:
    """The step of the last line of ``log.jsonl`` (-1: no file or no readable line)."""
    if not path.exists():
        return -1
    for line in reversed(path.read_text().splitlines()):
        try:
            return int(json.loads(line)["step"])
        except (ValueError, KeyError, TypeError):
            continue
    return -1


def truncate_log(path: Path, step: int) -> None:
    """Drop log lines past the checkpoint we resume from (they will be redone)."""
    if not path.exists():
        return
    keep = []
    for line in path.read_text().splitlines():
        try:
            if json.loads(line)["step"] <= step:
                keep.append(line)
        except (ValueError, KeyError):
            continue
    atomic_write_text(path, "".join(l + "\n" for l in keep))


def plot_log(out: Path) -> None:
    """``<out>/loss.png``: the loss curves of ``<out>/log.jsonl`` (nothing before two lines)."""
    from ..viz import plot_curves, save_png

    path = out / "log.jsonl"
    if not path.exists():
        return
    rows = [json.loads(l) for l in path.read_text().splitlines() if l.strip()]
    if len(rows) < 2:
        return
    keys = ["total", "feat", "pose_candidates", "pose_refined"]
    series = {k: ([r["step"] for r in rows], [r[k] for r in rows]) for k in keys if k in rows[0]}
    save_png(out / "loss.png", plot_curves(series, title=f"training loss ({out})"))
