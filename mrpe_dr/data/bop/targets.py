"""Test targets (``test_targets_bop19.json``; BOP24 target files are read too)."""

from __future__ import annotations

from typing import Iterable, Mapping

from .errors import checked_number, required_field
from .files import _json_value, save_json, load_json


def _target(e, path, where) -> dict:
    d = {}
    for f in ("scene_id", "im_id"):
        d[f] = checked_number(required_field(e, f, path, where), path, where, f, integer=True, nonneg=True)
    if "obj_id" in e or "inst_count" in e:  # BOP19 targets; BOP24 ones have only scene/im
        d["obj_id"] = checked_number(required_field(e, "obj_id", path, where), path, where, "obj_id", integer=True)
        d["inst_count"] = checked_number(required_field(e, "inst_count", path, where), path, where, "inst_count",
                               integer=True, nonneg=True)
    return d


def load_test_targets(path) -> list[dict]:
    """``test_targets_bop19.json`` -> [dict(scene_id, im_id, obj_id, inst_count)] (ints). BOP24
    target files (only ``scene_id, im_id``) are accepted too."""
    return [_target(e, path, f"target {i}") for i, e in enumerate(load_json(path, list))]


def save_test_targets(path, targets: Iterable[Mapping]) -> None:
    """Write a test-targets json (list of dicts, one per line)."""
    save_json(path, [_target(_json_value(dict(e)), path, f"target {i}")
                      for i, e in enumerate(targets)])
