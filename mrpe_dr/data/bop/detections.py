"""BOP/COCO 2D detections json (``image_id`` / ``category_id``, or ``im_id`` / ``obj_id``)."""

from __future__ import annotations

from typing import Iterable, Mapping

from .errors import BopError, _arr_out, _fail, checked_number, checked_vector, required_field
from .files import save_json, load_json


# ----------------------------------------------------------------------------------------------
# detections
# ----------------------------------------------------------------------------------------------

def _alias(e, names, path, where):
    for n in names:
        if n in e:
            return n, e[n]
    raise BopError(f"{where}: missing required field '{names[0]}' (or '{names[1]}')", path,
                   names[0])


def load_detections(path) -> list[dict]:
    """BOP/COCO detections json (a list of ``{scene_id, image_id, category_id, score,
    bbox: [x, y, w, h]}``; ``im_id`` / ``obj_id`` accepted as aliases) -> [dict(scene_id, im_id,
    obj_id, score, bbox [4 floats], time (if present))], in file order."""
    out = []
    for i, e in enumerate(load_json(path, list)):
        where = f"detection {i}"
        if not isinstance(e, dict):
            raise BopError(f"{where}: expected a JSON object, got {type(e).__name__}", path)
        d = {"scene_id": checked_number(required_field(e, "scene_id", path, where), path, where, "scene_id",
                              integer=True, nonneg=True)}
        f, v = _alias(e, ("image_id", "im_id"), path, where)
        d["im_id"] = checked_number(v, path, where, f, integer=True, nonneg=True)
        f, v = _alias(e, ("category_id", "obj_id"), path, where)
        d["obj_id"] = checked_number(v, path, where, f, integer=True)
        d["score"] = checked_number(required_field(e, "score", path, where), path, where, "score")
        bb = checked_vector(required_field(e, "bbox", path, where), 4, path, where, "bbox", "x, y, width, height")
        if bb[2] < 0 or bb[3] < 0:
            raise _fail(path, where, "bbox", "non-negative width and height", e["bbox"])
        d["bbox"] = bb.tolist()
        if "time" in e:
            d["time"] = checked_number(e["time"], path, where, "time")
        out.append(d)
    return out


def save_detections(path, dets: Iterable[Mapping]) -> None:
    """Write detections in the BOP/COCO form read by :func:`load_detections`."""
    out = []
    for i, e in enumerate(dets):
        where = f"detection {i}"
        d = {"scene_id": checked_number(required_field(e, "scene_id", path, where), path, where, "scene_id",
                              integer=True),
             "image_id": checked_number(required_field(e, "im_id", path, where), path, where, "im_id", integer=True),
             "category_id": checked_number(required_field(e, "obj_id", path, where), path, where, "obj_id",
                                 integer=True),
             "score": checked_number(required_field(e, "score", path, where), path, where, "score"),
             "bbox": _arr_out(required_field(e, "bbox", path, where), (4,), path, where, "bbox").tolist()}
        if "time" in e:
            d["time"] = checked_number(e["time"], path, where, "time")
        out.append(d)
    save_json(path, out)
