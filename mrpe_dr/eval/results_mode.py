"""Results mode: read any method's BOP19 results CSV, keep the rows that can be scored (targets
with a rotation), copy them to ``out/results.csv`` and take the timings from its time column."""

from __future__ import annotations

import codecs
import os
from collections import Counter

import numpy as np

from .. import runs
from ..config import save_resolved
from ..data import bop
from .config import EvalConfig
from ..data.validate import NOISE_TOL, orthonormality_error, rotation_problem


def _check_results_file(path) -> None:
    """Refuse what is not a BOP19 results CSV at all: a missing, empty or binary file."""
    expected = (f"expected a BOP19 results CSV (header {bop.RESULTS_HEADER!r}, then one line "
                f"per estimate)")
    if not os.path.isfile(path):
        raise bop.BopError(f"results CSV not found ({expected})", path)
    with open(path, "rb") as f:
        head = f.read(1 << 16)
    if not head.strip():
        raise bop.BopError(f"the file is empty; {expected}", path)
    try:
        codecs.getincrementaldecoder("utf-8")().decode(head, final=False)  # a cut char is fine
        binary = b"\0" in head
    except UnicodeDecodeError:
        binary = True
    if binary:
        raise bop.BopError(f"not a text file (binary data); {expected}", path)


def score_results_file(cfg: EvalConfig, split: dict, out, skipped: Counter,
                       skipped_detail: list, notes: list):
    """The rows of ``cfg.results`` to score and the timing summary of its time column; skipped
    rows are counted in ``skipped`` and described in ``skipped_detail``."""
    timing = {"time_per_image_s": None, "time_per_object_s": None, "timings": {},
              "timings_per_image_ms": {}, "timings_per_object_id": {}}
    _check_results_file(cfg.results)
    save_resolved(cfg, out)
    rows, errors = bop.load_results_csv(cfg.results)
    if errors and not rows:
        raise bop.BopError(f"no valid row in {len(errors)} line(s): expected a BOP19 results CSV "
                           f"(header {bop.RESULTS_HEADER!r}, then one line per estimate with 7 "
                           f"comma-separated fields); first problem: "
                           f"{errors[0].split(': ', 1)[-1]}", cfg.results)
    if not rows:
        notes.append(f"{cfg.results} has the header but no row: the method estimated nothing")
    if errors:
        skipped["malformed_row"] += len(errors)
        skipped_detail += errors
    tgt_keys = {(t["scene_id"], t["im_id"], t["obj_id"]) for t in split["targets"]}
    kept = []
    noisy, worst = 0, 0.0
    for r in rows:
        if (r["scene_id"], r["im_id"], r["obj_id"]) not in tgt_keys:
            skipped["row_not_a_target"] += 1
            continue
        why = rotation_problem(r["R"])
        if why is not None:
            skipped["invalid_rotation"] += 1
            skipped_detail.append(f"{cfg.results}: scene {r['scene_id']} im {r['im_id']} "
                                  f"obj {r['obj_id']}: field 'R': {why}")
            continue
        err = orthonormality_error(r["R"])
        if err > NOISE_TOL:
            noisy += 1
            worst = max(worst, err)
        kept.append(r)
    if noisy:
        notes.append(f"{noisy} row(s) have rotations orthonormal only to {worst:.2g} (max |R R^T "
                     f"- I| > {NOISE_TOL}); they are scored as they are, as bop_toolkit does (the "
                     f"official BOP ground truth is orthonormal to ~1e-2)")
    if skipped["invalid_rotation"]:
        notes.append(f"{skipped['invalid_rotation']} row(s) have an R that is not a rotation "
                     f"matrix (see Skipped) and count as misses")
    if skipped["row_not_a_target"]:
        notes.append(f"{skipped['row_not_a_target']} row(s) are not targets of the evaluated "
                     f"images/objects and are ignored (as BOP does)")
    rows = kept
    dst = out / "results.csv"
    if not (dst.exists() and os.path.samefile(dst, cfg.results)):
        bop.save_results_csv(dst, rows)
    runs.write_identity(out, {"command": "eval", "mode": "results",
                              "results": os.path.abspath(cfg.results)})
    im_time = {}
    im_n = Counter()
    for r in rows:
        im_time.setdefault((r["scene_id"], r["im_id"]), r["time"])
        im_n[(r["scene_id"], r["im_id"])] += 1
    tv = {k: v for k, v in im_time.items() if v >= 0}
    timing["num_images"] = len(split["images"])
    if tv:
        timing["time_per_image_s"] = float(np.mean(list(tv.values())))
        timing["time_per_object_s"] = float(sum(tv.values()) / sum(im_n[k] for k in tv))
    return rows, timing
