"""BOP dataset and results I/O (the one place where millimetres meet metres).

Formats follow bop_toolkit's ``docs/bop_datasets_format.md`` and ``bop_toolkit_lib/inout.py``
(BOP-scenewise layout); the code is our own. Conventions fixed here:

Units
    Inside the package everything is in **metres**; on disk BOP stores **millimetres**. Every
    loader converts mm -> m (``cam_t_m2c``, ``cam_t_w2c``, model vertices, depth, result ``t``),
    every writer m -> mm. The one deliberate exception is the object-model metadata
    (``models_info.json``: ``diameter``, ``min_*``, ``size_*``, the translations of
    ``symmetries_discrete``, the ``offset`` of ``symmetries_continuous``): it is returned by
    :func:`load_models_info` / :func:`compute_model_info` and consumed by
    :func:`get_symmetry_transformations` in **BOP mm form, unchanged**, because the metric code
    reproduces bop_toolkit in mm. Use ``info["diameter"] / 1000`` for metres.

Poses
    ``x_cam = R x_obj + t``; ``R`` is a (3, 3) float64 array (stored row-major on disk), ``t`` a
    (3,) float64 array in metres (bop_toolkit uses (3, 1); we use flat vectors, except in
    :func:`get_symmetry_transformations`, which keeps bop_toolkit's (3, 1) mm form exactly).

Images
    RGB images are ``uint8 (H, W, 3)`` in RGB order in memory (cv2 reads/writes BGR on disk; we
    convert). Masks are ``bool (H, W)``, written as 8-bit PNG 0/255 and read as ``png > 0``.
    Depth PNGs are uint16 with ``depth_mm = png * depth_scale`` (``depth_scale`` from
    ``scene_camera.json``); :func:`load_depth` returns camera z in metres (float32, 0 = no depth).

JSON files
    Keys of ``scene_*.json`` and ``models_info.json`` are decimal strings on disk and ``int`` in
    memory. Writers use bop_toolkit's layout (one sorted top-level entry per line). Fields that we
    do not interpret (e.g. ``view_level``, ``elev``, ``mode``) are passed through unchanged.

Results CSV (BOP19)
    Header ``scene_id,im_id,obj_id,score,R,t,time``; ``R`` 9 row-major values and ``t`` 3 values
    in mm, both space-separated; ``time`` in seconds (-1 if unknown), the same for all rows of one
    image (the caller's duty).

Errors
    Bad input (missing file, malformed JSON, a field of the wrong type or shape, an obj_id without
    a model, a malformed CSV row) raises :class:`BopError` (a ``ValueError``) whose message names
    the file, the entry and the field and says what was expected.

Writes are atomic: data go to a temporary file in the target folder, which is fsynced and then
``os.replace``-d onto the target (missing parent folders are created).
"""

from __future__ import annotations

import json
import math
import os
from typing import Iterable, Mapping

import cv2
import numpy as np

from ..fsio import atomic_write_bytes

__all__ = [
    "BopError",
    # ply / models
    "read_ply", "write_ply", "compute_model_info", "load_models_info", "save_models_info",
    "get_symmetry_transformations", "load_model",
    # per-scene json
    "load_scene_camera", "save_scene_camera", "load_scene_gt", "save_scene_gt",
    "load_scene_gt_info", "save_scene_gt_info",
    # dataset-level json
    "load_camera_json", "save_camera_json", "load_test_targets", "save_test_targets",
    # images
    "load_mask", "save_mask", "load_depth", "save_depth", "load_image", "save_image",
    # results / detections
    "RESULTS_HEADER", "load_results_csv", "save_results_csv", "ResultsWriter",
    "load_detections", "save_detections",
    # paths
    "models_dir", "models_info_path", "model_path", "camera_path", "test_targets_path",
    "split_dir", "scene_dir", "scene_camera_path", "scene_gt_path", "scene_gt_info_path",
    "rgb_path", "depth_path", "mask_path", "mask_visib_path",
    # index
    "list_scenes", "load_split_index",
]

MM_PER_M = 1000.0
RESULTS_HEADER = "scene_id,im_id,obj_id,score,R,t,time"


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

def _atomic_write_bytes(path, data: bytes) -> None:
    atomic_write_bytes(path, data)


def _read_bytes(path, what: str = "file") -> bytes:
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise BopError(f"{what} not found (expected an existing file)", path)
    with open(path, "rb") as f:
        return f.read()


def _load_json(path, top: type):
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


def _save_json(path, content) -> None:
    try:
        data = _dump_json_bytes(content)
    except (TypeError, ValueError) as e:
        raise BopError(f"content is not JSON-serialisable: {e}", path) from None
    _atomic_write_bytes(path, data)


def _int_keys(d: dict, path, what: str) -> dict:
    out = {}
    for k, v in d.items():
        if not (isinstance(k, str) and k.lstrip("-").isdigit()):
            raise BopError(f"key {k!r}: expected a decimal integer key ({what})", path)
        out[int(k)] = v
    return out


def _is_number(x) -> bool:
    return (isinstance(x, (int, float, np.integer, np.floating))
            and not isinstance(x, (bool, np.bool_)))


def _fail(path, where: str, field: str, expected: str, got) -> BopError:
    text = repr(got)
    if len(text) > 80:
        text = text[:77] + "..."
    loc = f"{where}: " if where else ""
    return BopError(f"{loc}field '{field}': expected {expected}, got {text}", path, field)


def _get(entry: Mapping, field: str, path, where: str):
    if not isinstance(entry, Mapping):
        raise BopError(f"{where}: expected a JSON object, got {type(entry).__name__}", path)
    if field not in entry:
        raise BopError(f"{where}: missing required field '{field}'", path, field)
    return entry[field]


def _num(value, path, where, field, integer=False, nonneg=False) -> float | int:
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


def _vec(value, n: int, path, where, field, what: str = "") -> np.ndarray:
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


# ----------------------------------------------------------------------------------------------
# PLY
# ----------------------------------------------------------------------------------------------

_PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}


def _parse_ply_header(data: bytes, path):
    end = data.find(b"end_header")
    if not data.startswith(b"ply") or end < 0:
        raise BopError("not a PLY file (expected 'ply' ... 'end_header')", path)
    nl = data.find(b"\n", end)
    if nl < 0:
        raise BopError("truncated PLY header", path)
    header = data[:end].decode("ascii", errors="replace").replace("\r", "").split("\n")
    fmt, elements, texture_file = None, [], None
    for line in header[1:]:
        toks = line.split()
        if not toks:
            continue
        if toks[0] == "format":
            if len(toks) < 2 or toks[1] not in ("ascii", "binary_little_endian",
                                                  "binary_big_endian"):
                raise BopError(f"PLY header: unsupported format line {line!r}", path, "format")
            fmt = toks[1]
        elif toks[0] == "comment":
            if len(toks) >= 3 and toks[1] == "TextureFile":
                texture_file = toks[2]
        elif toks[0] == "element":
            if len(toks) != 3 or not toks[2].isdigit():
                raise BopError(f"PLY header: malformed element line {line!r}", path, "element")
            elements.append({"name": toks[1], "count": int(toks[2]), "props": []})
        elif toks[0] == "property":
            if not elements:
                raise BopError(f"PLY header: property before any element: {line!r}", path)
            if toks[1] == "list":
                if len(toks) != 5 or toks[2] not in _PLY_TYPES or toks[3] not in _PLY_TYPES:
                    raise BopError(f"PLY header: malformed list property {line!r}", path)
                elements[-1]["props"].append((toks[4], _PLY_TYPES[toks[2]], _PLY_TYPES[toks[3]]))
            else:
                if len(toks) != 3 or toks[1] not in _PLY_TYPES:
                    raise BopError(f"PLY header: malformed property {line!r}", path)
                elements[-1]["props"].append((toks[2], _PLY_TYPES[toks[1]], None))
        elif toks[0] in ("obj_info",):
            continue
    if fmt is None:
        raise BopError("PLY header: missing 'format' line", path, "format")
    return fmt, elements, texture_file, nl + 1


def _read_ply_elements(data: bytes, offset: int, fmt: str, elements, path) -> dict:
    """Returns {element name: {property name: array}}; list properties -> (count, k) arrays
    (the list length must be the same for every record)."""
    out = {}
    if fmt == "ascii":
        toks = data[offset:].split()
        pos = 0
        for el in elements:
            n, props = el["count"], el["props"]
            if n == 0:
                out[el["name"]] = {p[0]: np.zeros((0,) if p[2] is None else (0, 3)) for p in props}
                continue
            # record width: scalars count 1, lists 1 + k with k read from the first record
            width, ks, q = 0, [], pos
            for name, t, it in props:
                if it is None:
                    ks.append(None)
                    width += 1
                    q += 1
                else:
                    try:
                        k = int(toks[q])
                    except (IndexError, ValueError):
                        raise BopError(f"element '{el['name']}': truncated or malformed ASCII "
                                       f"data", path, name) from None
                    ks.append(k)
                    width += 1 + k
                    q += 1 + k
            block = toks[pos:pos + n * width]
            if len(block) != n * width:
                raise BopError(f"element '{el['name']}': expected {n} records, data truncated",
                               path, el["name"])
            try:
                table = np.array(block, dtype=np.float64).reshape(n, width)
            except ValueError:
                raise BopError(f"element '{el['name']}': non-numeric ASCII data", path,
                               el["name"]) from None
            pos += n * width
            cols, c = {}, 0
            for (name, t, it), k in zip(props, ks):
                if it is None:
                    cols[name] = table[:, c].astype(t)
                    c += 1
                else:
                    if not np.all(table[:, c] == k):
                        raise BopError(f"element '{el['name']}': list property '{name}' must have "
                                       f"the same length ({k}) in every record (only triangle "
                                       f"meshes are supported)", path, name)
                    cols[name] = table[:, c + 1:c + 1 + k].astype(it)
                    c += 1 + k
            out[el["name"]] = cols
        return out

    endian = "<" if fmt == "binary_little_endian" else ">"
    pos = offset
    for el in elements:
        n, props = el["count"], el["props"]
        fields = []
        for name, t, it in props:
            if it is None:
                fields.append((name, endian + t))
            else:
                cdt = np.dtype(endian + t)
                # the list length of the first record, assumed constant (verified below)
                at = pos + (np.dtype(fields).itemsize if fields else 0)
                if n > 0 and at + cdt.itemsize > len(data):
                    raise BopError(f"element '{el['name']}': data truncated", path, name)
                k = int(np.frombuffer(data, cdt, 1, at)[0]) if n > 0 else 3
                fields.append((name + "__n", endian + t))
                fields.append((name, endian + it, (k,)))
        dt = np.dtype(fields)
        need = dt.itemsize * n
        if pos + need > len(data):
            raise BopError(f"element '{el['name']}': expected {n} records of {dt.itemsize} bytes, "
                           f"data truncated", path, el["name"])
        rec = np.frombuffer(data, dt, n, pos)
        pos += need
        cols = {}
        for name, t, it in props:
            if it is None:
                cols[name] = rec[name].astype(t)
            else:
                k = dt[name].shape[0]
                if not np.all(rec[name + "__n"] == k):
                    raise BopError(f"element '{el['name']}': list property '{name}' must have the "
                                   f"same length ({k}) in every record (only triangle meshes are "
                                   f"supported)", path, name)
                cols[name] = np.array(rec[name]).astype(it)
        out[el["name"]] = cols
    return out


def read_ply(path) -> dict:
    """Read a BOP model PLY (ascii or binary, mm on disk).

    Returns ``dict(pts (N,3) float64 metres, faces (F,3) int64, normals (N,3) float64 | None,
    colors (N,3) uint8 | None, texcoords (N,2) float64 | None, texture_file str | None)``.
    Vertex properties: ``x y z``, ``nx ny nz``, ``red green blue``, ``texture_u texture_v``
    (``s t`` accepted too); faces from the list property ``vertex_indices`` (or
    ``vertex_index``), triangles only.
    """
    data = _read_bytes(path, "PLY file")
    fmt, elements, texture_file, offset = _parse_ply_header(data, path)
    names = [e["name"] for e in elements]
    if "vertex" not in names:
        raise BopError("PLY has no 'vertex' element", path, "vertex")
    els = _read_ply_elements(data, offset, fmt, elements, path)
    v = els["vertex"]
    for c in "xyz":
        if c not in v:
            raise BopError(f"PLY vertex element lacks property '{c}'", path, c)
    pts = np.stack([v["x"], v["y"], v["z"]], 1).astype(np.float64) / MM_PER_M
    if not np.all(np.isfinite(pts)):
        raise BopError("PLY vertex coordinates must be finite", path, "x y z")
    normals = None
    if all(c in v for c in ("nx", "ny", "nz")):
        normals = np.stack([v["nx"], v["ny"], v["nz"]], 1).astype(np.float64)
    colors = None
    if all(c in v for c in ("red", "green", "blue")):
        col = np.stack([v["red"], v["green"], v["blue"]], 1)
        if np.issubdtype(col.dtype, np.floating):  # float colours are in [0, 1]
            col = np.round(np.clip(col, 0.0, 1.0) * 255.0)
        colors = np.clip(col, 0, 255).astype(np.uint8)
    texcoords = None
    for u, w in (("texture_u", "texture_v"), ("s", "t"), ("u", "v")):
        if u in v and w in v:
            texcoords = np.stack([v[u], v[w]], 1).astype(np.float64)
            break
    faces = np.zeros((0, 3), np.int64)
    if "face" in els:
        f = els["face"]
        key = "vertex_indices" if "vertex_indices" in f else (
            "vertex_index" if "vertex_index" in f else None)
        if key is None:
            raise BopError("PLY face element lacks the list property 'vertex_indices'", path,
                           "vertex_indices")
        faces = np.asarray(f[key]).astype(np.int64)
        if faces.ndim != 2:
            faces = faces.reshape(0, 3)
        if faces.shape[1] != 3:
            raise BopError(f"PLY faces must be triangles, got {faces.shape[1]} corners", path,
                           "vertex_indices")
        if faces.size and (faces.min() < 0 or faces.max() >= len(pts)):
            raise BopError(f"PLY face indices must lie in [0, {len(pts)}), got "
                           f"[{faces.min()}, {faces.max()}]", path, "vertex_indices")
    return {"pts": pts, "faces": faces, "normals": normals, "colors": colors,
            "texcoords": texcoords, "texture_file": texture_file}


def write_ply(path, pts_m, faces=None, normals=None, colors=None, texcoords=None,
              texture_file: str | None = None) -> None:
    """Write a binary little-endian PLY in mm with bop_toolkit's property names and types:
    ``float x y z``, ``float nx ny nz``, ``uchar red green blue``, ``float texture_u texture_v``,
    face ``list uchar int vertex_indices``; ``comment TextureFile <name>`` if given.
    Readable by bop_toolkit's ``load_ply`` and by trimesh."""
    pts = _arr_out(pts_m, (len(np.asarray(pts_m)), 3), path, "vertex", "pts")
    n = len(pts)
    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    arrays = {"x": pts[:, 0] * MM_PER_M, "y": pts[:, 1] * MM_PER_M, "z": pts[:, 2] * MM_PER_M}
    head = ["ply", "format binary_little_endian 1.0"]
    if texture_file is not None:
        head.append(f"comment TextureFile {texture_file}")
    props = ["property float x", "property float y", "property float z"]
    if normals is not None:
        nrm = _arr_out(normals, (n, 3), path, "vertex", "normals")
        fields += [("nx", "<f4"), ("ny", "<f4"), ("nz", "<f4")]
        arrays.update(nx=nrm[:, 0], ny=nrm[:, 1], nz=nrm[:, 2])
        props += ["property float nx", "property float ny", "property float nz"]
    if colors is not None:
        col = np.asarray(colors)
        if col.shape != (n, 3) and not (col.ndim == 2 and col.shape == (n, 4)):
            raise BopError(f"vertex: field 'colors': expected shape ({n}, 3), got {col.shape}",
                           path, "colors")
        col = col[:, :3]
        if np.issubdtype(col.dtype, np.floating):
            if col.size and col.max() <= 1.0:
                col = col * 255.0
            col = np.round(col)
        if col.size and (col.min() < 0 or col.max() > 255):
            raise BopError("vertex: field 'colors': expected values in [0, 255]", path, "colors")
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
        arrays.update(red=col[:, 0], green=col[:, 1], blue=col[:, 2])
        props += ["property uchar red", "property uchar green", "property uchar blue"]
    if texcoords is not None:
        uv = _arr_out(texcoords, (n, 2), path, "vertex", "texcoords")
        fields += [("texture_u", "<f4"), ("texture_v", "<f4")]
        arrays.update(texture_u=uv[:, 0], texture_v=uv[:, 1])
        props += ["property float texture_u", "property float texture_v"]
    vert = np.empty(n, dtype=np.dtype(fields))
    for name, _ in fields:
        vert[name] = arrays[name]
    head += [f"element vertex {n}"] + props
    face_bytes = b""
    if faces is not None:
        fa = np.asarray(faces)
        if (fa.ndim != 2 or fa.shape[1] != 3
                or not (fa.size == 0 or np.issubdtype(fa.dtype, np.integer))):
            raise BopError(f"face: field 'faces': expected an integer array of shape (F, 3), got "
                           f"{fa.dtype} {fa.shape}", path, "faces")
        if fa.size and (fa.min() < 0 or fa.max() >= n):
            raise BopError(f"face: field 'faces': indices must lie in [0, {n})", path, "faces")
        frec = np.empty(len(fa), dtype=np.dtype([("n", "u1"), ("i", "<i4", (3,))]))
        frec["n"] = 3
        frec["i"] = fa
        face_bytes = frec.tobytes()
        head += [f"element face {len(fa)}", "property list uchar int vertex_indices"]
    head.append("end_header")
    header = ("\n".join(head) + "\n").encode("ascii")
    _atomic_write_bytes(path, header + vert.tobytes() + face_bytes)


def load_model(root, obj_id: int) -> dict:
    """:func:`read_ply` of ``models/obj_{obj_id:06d}.ply``; a missing file is a BopError naming the
    obj_id."""
    p = model_path(root, obj_id)
    if not os.path.isfile(p):
        raise BopError(f"field 'obj_id' = {obj_id}: no model file (expected {p})", p, "obj_id")
    from .validate import check_mesh  # faces to render, a non-zero extent

    return check_mesh(read_ply(p), p)


# ----------------------------------------------------------------------------------------------
# models_info.json and symmetries (BOP mm form)
# ----------------------------------------------------------------------------------------------

def _diameter(pts: np.ndarray) -> float:
    """Exact max pairwise distance: the farthest pair of a finite set are hull vertices."""
    pts = np.asarray(pts, np.float64)
    if len(pts) < 2:
        return 0.0
    cand = pts
    if len(pts) > 64:
        try:
            from scipy.spatial import ConvexHull, QhullError
            try:
                cand = pts[ConvexHull(pts).vertices]
            except (QhullError, ValueError):
                # degenerate (flat/collinear) set: the joggled hull still contains every extreme
                # point; distances are measured on the original coordinates
                try:
                    cand = pts[ConvexHull(pts, qhull_options="QJ").vertices]
                except (QhullError, ValueError):
                    cand = pts
        except ImportError:  # scipy missing: exact brute force below
            cand = pts
    best = 0.0
    step = max(1, 2_000_000 // max(1, len(cand)))
    for i in range(0, len(cand), step):
        d = cand[i:i + step, None, :] - cand[None, :, :]
        best = max(best, float(np.einsum("ijk,ijk->ij", d, d).max()))
    return math.sqrt(best)


def compute_model_info(pts_m, symmetries_discrete=None, symmetries_continuous=None) -> dict:
    """models_info.json entry (BOP mm form) for vertices ``pts_m`` (N,3) in metres.

    ``diameter`` is the exact max pairwise vertex distance (over convex-hull vertices), ``min_*``
    and ``size_*`` the axis-aligned box. Symmetries are given in package units: each discrete one
    a 4x4 (or 16-vector, row-major) transform with its translation in **metres**, each continuous
    one ``{"axis": [3], "offset": [3] metres}``; they are written in mm (``symmetries_discrete`` as
    flattened row-major 4x4, ``symmetries_continuous`` as ``{axis, offset}``)."""
    pts = np.asarray(pts_m, np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) == 0 or not np.all(np.isfinite(pts)):
        raise BopError(f"compute_model_info: field 'pts_m': expected a finite (N, 3) array with "
                       f"N >= 1, got shape {pts.shape}", None, "pts_m")
    pmm = pts * MM_PER_M
    lo, hi = pmm.min(0), pmm.max(0)
    info = {"diameter": _diameter(pmm),
            "min_x": float(lo[0]), "min_y": float(lo[1]), "min_z": float(lo[2]),
            "size_x": float(hi[0] - lo[0]), "size_y": float(hi[1] - lo[1]),
            "size_z": float(hi[2] - lo[2])}
    if symmetries_discrete:
        out = []
        for i, s in enumerate(symmetries_discrete):
            m = _arr_out(s, (4, 4), None, f"compute_model_info: symmetries_discrete[{i}]",
                         "symmetries_discrete").copy()
            m[:3, 3] *= MM_PER_M
            out.append(m.reshape(-1).tolist())
        info["symmetries_discrete"] = out
    if symmetries_continuous:
        out = []
        for i, s in enumerate(symmetries_continuous):
            where = f"compute_model_info: symmetries_continuous[{i}]"
            axis = _vec(_get(s, "axis", None, where), 3, None, where, "axis")
            if np.linalg.norm(axis) == 0:
                raise _fail(None, where, "axis", "a non-zero vector", axis.tolist())
            off = _vec(s.get("offset", [0.0, 0.0, 0.0]), 3, None, where, "offset") * MM_PER_M
            out.append({"axis": axis.tolist(), "offset": off.tolist()})
        info["symmetries_continuous"] = out
    return info


_INFO_FIELDS = ("diameter", "min_x", "min_y", "min_z", "size_x", "size_y", "size_z")


def _validate_model_info(info, path, where) -> dict:
    if not isinstance(info, dict):
        raise BopError(f"{where}: expected a JSON object, got {type(info).__name__}", path)
    out = dict(info)
    for f in _INFO_FIELDS:
        out[f] = _num(_get(info, f, path, where), path, where, f,
                      nonneg=f == "diameter" or f.startswith("size"))
    if out["diameter"] <= 0:  # every metric threshold is a fraction of it
        raise _fail(path, where, "diameter", "a positive number (mm)", out["diameter"])
    if "symmetries_discrete" in info:
        syms = info["symmetries_discrete"]
        if not isinstance(syms, list):
            raise _fail(path, where, "symmetries_discrete", "a list of 16-number lists", syms)
        out["symmetries_discrete"] = [
            _vec(s, 16, path, f"{where}: symmetries_discrete[{i}]", "symmetries_discrete",
                 "flattened row-major 4x4").tolist() for i, s in enumerate(syms)]
    if "symmetries_continuous" in info:
        syms = info["symmetries_continuous"]
        if not isinstance(syms, list):
            raise _fail(path, where, "symmetries_continuous", "a list of {axis, offset}", syms)
        cont = []
        for i, s in enumerate(syms):
            w = f"{where}: symmetries_continuous[{i}]"
            axis = _vec(_get(s, "axis", path, w), 3, path, w, "axis")
            if np.linalg.norm(axis) == 0:
                raise _fail(path, w, "axis", "a non-zero vector", axis.tolist())
            off = _vec(_get(s, "offset", path, w), 3, path, w, "offset")
            cont.append({"axis": axis.tolist(), "offset": off.tolist()})
        out["symmetries_continuous"] = cont
    return out


def load_models_info(path) -> dict[int, dict]:
    """``models_info.json`` -> {obj_id: info} in BOP mm form (see the module docstring), with the
    required fields ``diameter, min_x, min_y, min_z, size_x, size_y, size_z`` validated, and
    ``symmetries_discrete`` (lists of 16 numbers) / ``symmetries_continuous`` ({axis, offset})
    when present."""
    raw = _int_keys(_load_json(path, dict), path, "obj_id")
    return {k: _validate_model_info(v, path, f"obj_id {k}") for k, v in sorted(raw.items())}


def save_models_info(path, infos: Mapping[int, Mapping]) -> None:
    """Write ``models_info.json`` from {obj_id: info in BOP mm form} (validated first)."""
    out = {}
    for k, v in infos.items():
        oid = _num(k, path, "", "obj_id", integer=True)
        out[oid] = _json_value(_validate_model_info(_json_value(dict(v)), path, f"obj_id {oid}"))
    _save_json(path, out)


def _rotation_about_axis(angle: float, axis) -> np.ndarray:
    """Rodrigues rotation (as bop_toolkit.transform.rotation_matrix, axis normalised)."""
    d = np.asarray(axis, np.float64)
    d = d / np.linalg.norm(d)
    c, s = math.cos(angle), math.sin(angle)
    R = np.diag([c, c, c]) + np.outer(d, d) * (1.0 - c)
    ds = d * s
    R += np.array([[0.0, -ds[2], ds[1]], [ds[2], 0.0, -ds[0]], [-ds[1], ds[0], 0.0]])
    return R


def get_symmetry_transformations(model_info: Mapping,
                                 max_sym_disc_step: float = 0.01) -> list[dict]:
    """Symmetry transformations of an object, exactly as bop_toolkit's
    ``misc.get_symmetry_transformations`` (BOP **mm** units, ``t`` of shape (3, 1)).

    The identity first, then the discrete symmetries (``symmetries_discrete``). Each continuous
    symmetry is discretised as in bop_toolkit: ``discrete_steps_count = ceil(pi /
    max_sym_disc_step)`` (``max_sym_disc_step`` is the largest step, as a fraction of the
    diameter, travelled by the vertex farthest from the axis, at most diameter/2 away:
    pi * diam / (step * diam)), ``discrete_step = 2 pi / discrete_steps_count``, rotations
    ``R_i`` by ``i * discrete_step`` (i = 0 .. count-1) about ``axis`` through ``offset`` with
    ``t_i = -R_i offset + offset``. The result is every discrete one (identity included) composed
    with every discretised continuous one: ``R = R_c R_d``, ``t = R_c t_d + t_c`` (so
    ``(1 + n_disc) * count`` transforms when a continuous symmetry exists, else ``1 + n_disc``).
    With the default 0.01 that is ceil(pi / 0.01) = 315 rotations per continuous symmetry.
    """
    if not (_is_number(max_sym_disc_step) and max_sym_disc_step > 0):
        raise BopError(f"get_symmetry_transformations: field 'max_sym_disc_step': expected a "
                       f"positive number, got {max_sym_disc_step!r}", None, "max_sym_disc_step")
    trans_disc = [{"R": np.eye(3), "t": np.zeros((3, 1))}]
    for i, sym in enumerate(model_info.get("symmetries_discrete", []) or []):
        m = np.asarray(sym, np.float64)
        if m.size != 16:
            raise BopError(f"get_symmetry_transformations: symmetries_discrete[{i}]: field "
                           f"'symmetries_discrete': expected 16 numbers, got {m.size}", None,
                           "symmetries_discrete")
        m = m.reshape(4, 4)
        trans_disc.append({"R": m[:3, :3].copy(), "t": m[:3, 3].reshape(3, 1).copy()})
    trans_cont = []
    for sym in model_info.get("symmetries_continuous", []) or []:
        axis = np.asarray(sym["axis"], np.float64)
        offset = np.asarray(sym["offset"], np.float64).reshape(3, 1)
        count = int(np.ceil(np.pi / max_sym_disc_step))
        step = 2.0 * np.pi / count
        for i in range(count):
            R = _rotation_about_axis(i * step, axis)
            trans_cont.append({"R": R, "t": -R.dot(offset) + offset})
    trans = []
    for td in trans_disc:
        if trans_cont:
            for tc in trans_cont:
                trans.append({"R": tc["R"].dot(td["R"]), "t": tc["R"].dot(td["t"]) + tc["t"]})
        else:
            trans.append(td)
    return trans


# ----------------------------------------------------------------------------------------------
# scene_camera.json / scene_gt.json / scene_gt_info.json
# ----------------------------------------------------------------------------------------------

def load_scene_camera(path) -> dict[int, dict]:
    """``scene_camera.json`` -> {im_id: dict(cam_K (3,3), depth_scale float, [cam_R_w2c (3,3),
    cam_t_w2c (3,) metres], other fields unchanged)}."""
    raw = _int_keys(_load_json(path, dict), path, "im_id")
    out = {}
    for im_id in sorted(raw):
        e, where = raw[im_id], f"im_id {im_id}"
        if not isinstance(e, dict):
            raise BopError(f"{where}: expected a JSON object, got {type(e).__name__}", path)
        d = dict(e)
        d["cam_K"] = _vec(_get(e, "cam_K", path, where), 9, path, where, "cam_K",
                          "3x3 row-major").reshape(3, 3)
        d["depth_scale"] = _num(_get(e, "depth_scale", path, where), path, where, "depth_scale",
                                nonneg=True)
        if "cam_R_w2c" in e:
            d["cam_R_w2c"] = _vec(e["cam_R_w2c"], 9, path, where, "cam_R_w2c",
                                  "3x3 row-major").reshape(3, 3)
        if "cam_t_w2c" in e:
            d["cam_t_w2c"] = _vec(e["cam_t_w2c"], 3, path, where, "cam_t_w2c", "mm") / MM_PER_M
        out[im_id] = d
    return out


def save_scene_camera(path, data: Mapping[int, Mapping]) -> None:
    """Write ``scene_camera.json`` from {im_id: dict(cam_K (3,3), depth_scale, [cam_R_w2c,
    cam_t_w2c metres], ...)}."""
    out = {}
    for im_id, e in data.items():
        im_id = _num(im_id, path, "", "im_id", integer=True)
        where = f"im_id {im_id}"
        d = {k: _json_value(v) for k, v in e.items()}
        d["cam_K"] = _arr_out(_get(e, "cam_K", path, where), (3, 3), path, where,
                              "cam_K").reshape(-1).tolist()
        d["depth_scale"] = _num(_get(e, "depth_scale", path, where), path, where, "depth_scale",
                                nonneg=True)
        if "cam_R_w2c" in e:
            d["cam_R_w2c"] = _arr_out(e["cam_R_w2c"], (3, 3), path, where,
                                      "cam_R_w2c").reshape(-1).tolist()
        if "cam_t_w2c" in e:
            d["cam_t_w2c"] = (_arr_out(e["cam_t_w2c"], (3,), path, where, "cam_t_w2c")
                              * MM_PER_M).tolist()
        out[im_id] = d
    _save_json(path, out)


def _gt_list(raw, path, im_id):
    if not isinstance(raw, list):
        raise BopError(f"im_id {im_id}: expected a list of annotations, got "
                       f"{type(raw).__name__}", path)
    return raw


def load_scene_gt(path) -> dict[int, list[dict]]:
    """``scene_gt.json`` -> {im_id: [dict(obj_id int, cam_R_m2c (3,3), cam_t_m2c (3,) metres,
    other fields unchanged)]} (list order = gt index)."""
    raw = _int_keys(_load_json(path, dict), path, "im_id")
    out = {}
    for im_id in sorted(raw):
        lst = []
        for gi, e in enumerate(_gt_list(raw[im_id], path, im_id)):
            where = f"im_id {im_id} gt {gi}"
            if not isinstance(e, dict):
                raise BopError(f"{where}: expected a JSON object, got {type(e).__name__}", path)
            d = dict(e)
            d["obj_id"] = _num(_get(e, "obj_id", path, where), path, where, "obj_id",
                               integer=True)
            d["cam_R_m2c"] = _vec(_get(e, "cam_R_m2c", path, where), 9, path, where, "cam_R_m2c",
                                  "3x3 row-major").reshape(3, 3)
            from .validate import check_rotation  # a scaled or zero matrix is not a pose
            check_rotation(d["cam_R_m2c"], path, where, "cam_R_m2c")
            d["cam_t_m2c"] = _vec(_get(e, "cam_t_m2c", path, where), 3, path, where, "cam_t_m2c",
                                  "mm") / MM_PER_M
            lst.append(d)
        out[im_id] = lst
    return out


def save_scene_gt(path, data: Mapping[int, Iterable[Mapping]]) -> None:
    """Write ``scene_gt.json`` from {im_id: [dict(obj_id, cam_R_m2c (3,3), cam_t_m2c (3,) m)]}."""
    out = {}
    for im_id, gts in data.items():
        im_id = _num(im_id, path, "", "im_id", integer=True)
        lst = []
        for gi, e in enumerate(gts):
            where = f"im_id {im_id} gt {gi}"
            d = {k: _json_value(v) for k, v in e.items()}
            d["obj_id"] = _num(_get(e, "obj_id", path, where), path, where, "obj_id", integer=True)
            d["cam_R_m2c"] = _arr_out(_get(e, "cam_R_m2c", path, where), (3, 3), path, where,
                                      "cam_R_m2c").reshape(-1).tolist()
            d["cam_t_m2c"] = (_arr_out(_get(e, "cam_t_m2c", path, where), (3,), path, where,
                                       "cam_t_m2c") * MM_PER_M).tolist()
            lst.append(d)
        out[im_id] = lst
    _save_json(path, out)


_GT_INFO_INT = ("px_count_all", "px_count_valid", "px_count_visib")


def _gt_info_entry(e, path, where) -> dict:
    if not isinstance(e, dict):
        raise BopError(f"{where}: expected a JSON object, got {type(e).__name__}", path)
    d = dict(e)
    for f in ("bbox_obj", "bbox_visib"):
        v = _vec(_get(e, f, path, where), 4, path, where, f, "x, y, width, height")
        if not np.all(v == np.round(v)):
            raise _fail(path, where, f, "4 integers (x, y, width, height)", e[f])
        d[f] = [int(x) for x in v]
    for f in _GT_INFO_INT:
        d[f] = _num(_get(e, f, path, where), path, where, f, integer=True, nonneg=True)
    vf = _num(_get(e, "visib_fract", path, where), path, where, "visib_fract", nonneg=True)
    if vf > 1.0 + 1e-6:
        raise _fail(path, where, "visib_fract", "a number in [0, 1]", vf)
    d["visib_fract"] = vf
    return d


def load_scene_gt_info(path) -> dict[int, list[dict]]:
    """``scene_gt_info.json`` -> {im_id: [dict(bbox_obj [4 int], bbox_visib [4 int],
    px_count_all, px_count_valid, px_count_visib (int), visib_fract float)]}; boxes are
    (x, y, width, height) in pixels ([-1, -1, -1, -1] when empty, as in BOP)."""
    raw = _int_keys(_load_json(path, dict), path, "im_id")
    return {im_id: [_gt_info_entry(e, path, f"im_id {im_id} gt {gi}")
                    for gi, e in enumerate(_gt_list(raw[im_id], path, im_id))]
            for im_id in sorted(raw)}


def save_scene_gt_info(path, data: Mapping[int, Iterable[Mapping]]) -> None:
    """Write ``scene_gt_info.json`` (same fields as :func:`load_scene_gt_info`)."""
    out = {}
    for im_id, lst in data.items():
        im_id = _num(im_id, path, "", "im_id", integer=True)
        out[im_id] = [_gt_info_entry({k: _json_value(v) for k, v in e.items()}, path,
                                     f"im_id {im_id} gt {gi}") for gi, e in enumerate(lst)]
    _save_json(path, out)


# ----------------------------------------------------------------------------------------------
# camera.json, test targets
# ----------------------------------------------------------------------------------------------

def save_camera_json(path, K, width: int, height: int, depth_scale: float) -> None:
    """Dataset-level ``camera.json``: ``cx, cy, depth_scale, fx, fy, height, width``."""
    K = _arr_out(K, (3, 3), path, "camera", "K")
    _save_json(path, {"cx": float(K[0, 2]), "cy": float(K[1, 2]),
                      "depth_scale": _num(depth_scale, path, "camera", "depth_scale", nonneg=True),
                      "fx": float(K[0, 0]), "fy": float(K[1, 1]),
                      "height": _num(height, path, "camera", "height", integer=True, nonneg=True),
                      "width": _num(width, path, "camera", "width", integer=True, nonneg=True)})


def load_camera_json(path) -> dict:
    """``camera.json`` -> dict(K (3,3), width, height, depth_scale (None if absent))."""
    c = _load_json(path, dict)
    w = "camera"
    fx, fy, cx, cy = (_num(_get(c, k, path, w), path, w, k) for k in ("fx", "fy", "cx", "cy"))
    ds = c.get("depth_scale")
    return {"K": np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]]),
            "width": _num(_get(c, "width", path, w), path, w, "width", integer=True),
            "height": _num(_get(c, "height", path, w), path, w, "height", integer=True),
            "depth_scale": None if ds is None else _num(ds, path, w, "depth_scale", nonneg=True)}


def _target(e, path, where) -> dict:
    d = {}
    for f in ("scene_id", "im_id"):
        d[f] = _num(_get(e, f, path, where), path, where, f, integer=True, nonneg=True)
    if "obj_id" in e or "inst_count" in e:  # BOP19 targets; BOP24 ones have only scene/im
        d["obj_id"] = _num(_get(e, "obj_id", path, where), path, where, "obj_id", integer=True)
        d["inst_count"] = _num(_get(e, "inst_count", path, where), path, where, "inst_count",
                               integer=True, nonneg=True)
    return d


def load_test_targets(path) -> list[dict]:
    """``test_targets_bop19.json`` -> [dict(scene_id, im_id, obj_id, inst_count)] (ints). BOP24
    target files (only ``scene_id, im_id``) are accepted too."""
    return [_target(e, path, f"target {i}") for i, e in enumerate(_load_json(path, list))]


def save_test_targets(path, targets: Iterable[Mapping]) -> None:
    """Write a test-targets json (list of dicts, one per line)."""
    _save_json(path, [_target(_json_value(dict(e)), path, f"target {i}")
                      for i, e in enumerate(targets)])


# ----------------------------------------------------------------------------------------------
# images: masks, depth, rgb
# ----------------------------------------------------------------------------------------------

def _imread(path, flags):
    data = _read_bytes(path, "image file")
    if not data:
        raise BopError("empty image file (0 bytes; expected a PNG/JPEG file)", path)
    try:
        im = cv2.imdecode(np.frombuffer(data, np.uint8), flags)
    except cv2.error:
        im = None
    if im is None:
        raise BopError("could not decode image (expected a PNG/JPEG file)", path)
    return im


def _imwrite(path, im) -> None:
    ext = os.path.splitext(os.fspath(path))[1].lower()
    if ext not in (".png", ".jpg", ".jpeg"):
        raise BopError(f"unsupported image extension {ext!r} (expected .png, .jpg or .jpeg)", path)
    params = [cv2.IMWRITE_JPEG_QUALITY, 95] if ext != ".png" else [cv2.IMWRITE_PNG_COMPRESSION, 3]
    ok, buf = cv2.imencode(ext, im, params)
    if not ok:
        raise BopError("could not encode image", path)
    _atomic_write_bytes(path, buf.tobytes())


def load_mask(path) -> np.ndarray:
    """Mask PNG -> bool (H, W) (``png > 0``)."""
    m = _imread(path, cv2.IMREAD_UNCHANGED)
    if m.ndim == 3:
        m = m[..., 0] if m.shape[2] in (1, 3, 4) else m
    if m.ndim != 2:
        raise BopError(f"mask: expected a single-channel image, got shape {m.shape}", path)
    return m > 0


def save_mask(path, mask) -> None:
    """bool / 0-1 (H, W) mask -> 8-bit PNG with 0 / 255."""
    m = np.asarray(mask)
    if m.ndim != 2:
        raise BopError(f"field 'mask': expected an (H, W) array, got shape {m.shape}", path, "mask")
    _imwrite(path, np.where(m > 0, 255, 0).astype(np.uint8))


def load_depth(path, depth_scale: float) -> np.ndarray:
    """BOP depth PNG (uint16, ``depth_mm = png * depth_scale``) -> float32 (H, W) metres (camera
    z; 0 where there is no measurement)."""
    if not (_is_number(depth_scale) and depth_scale > 0):
        raise BopError(f"field 'depth_scale': expected a positive number, got {depth_scale!r}",
                       path, "depth_scale")
    d = _imread(path, cv2.IMREAD_UNCHANGED)
    if d.ndim != 2 or d.dtype not in (np.uint16, np.uint8):
        raise BopError(f"depth: expected a single-channel 16-bit PNG, got {d.dtype} {d.shape}",
                       path)
    return (d.astype(np.float64) * (float(depth_scale) / MM_PER_M)).astype(np.float32)


def save_depth(path, depth_m, depth_scale: float) -> None:
    """float (H, W) metres -> uint16 PNG with ``png = round(depth_mm / depth_scale)``; values must
    be finite, >= 0 and fit in 16 bits."""
    if not os.fspath(path).lower().endswith(".png"):
        raise BopError("depth images must be PNG", path)
    if not (_is_number(depth_scale) and depth_scale > 0):
        raise BopError(f"field 'depth_scale': expected a positive number, got {depth_scale!r}",
                       path, "depth_scale")
    d = np.asarray(depth_m, np.float64)
    if d.ndim != 2:
        raise BopError(f"field 'depth': expected an (H, W) array, got shape {d.shape}", path,
                       "depth")
    if not np.all(np.isfinite(d)) or (d.size and d.min() < 0):
        raise BopError("field 'depth': expected finite, non-negative values (0 = no depth)",
                       path, "depth")
    q = np.round(d * MM_PER_M / float(depth_scale))
    if q.size and q.max() > 65535:
        raise BopError(f"field 'depth': max {d.max():.3f} m overflows uint16 with depth_scale "
                       f"{depth_scale} (max {65535 * depth_scale / MM_PER_M:.3f} m)", path, "depth")
    _imwrite(path, q.astype(np.uint16))


def load_image(path) -> np.ndarray:
    """Colour image (png/jpg) -> uint8 (H, W, 3) RGB (grey images are replicated to 3 channels)."""
    im = _imread(path, cv2.IMREAD_COLOR)
    return cv2.cvtColor(im, cv2.COLOR_BGR2RGB)


def save_image(path, rgb) -> None:
    """uint8 (H, W, 3) RGB (or (H, W) grey) -> png/jpg by extension (jpg quality 95)."""
    im = np.asarray(rgb)
    if im.dtype != np.uint8 or not (im.ndim == 2 or (im.ndim == 3 and im.shape[2] == 3)):
        raise BopError(f"field 'rgb': expected uint8 (H, W, 3), got {im.dtype} {im.shape}", path,
                       "rgb")
    _imwrite(path, cv2.cvtColor(im, cv2.COLOR_RGB2BGR) if im.ndim == 3 else im)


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
        ids = [_num(_get(r, f, path, where), path, where, f, integer=True)
               for f in ("scene_id", "im_id", "obj_id")]
        score = _num(_get(r, "score", path, where), path, where, "score")
        R = _arr_out(_get(r, "R", path, where), (3, 3), path, where, "R").reshape(-1)
        t = _arr_out(_get(r, "t", path, where), (3,), path, where, "t") * MM_PER_M
        tm = _num(r.get("time", -1.0), path, where, "time")
        lines.append(",".join([str(ids[0]), str(ids[1]), str(ids[2]), _fmt_num(score),
                               " ".join(_fmt_num(x) for x in R),
                               " ".join(_fmt_num(x) for x in t), _fmt_num(tm)]))
    return lines


def save_results_csv(path, rows: Iterable[Mapping]) -> None:
    """Write a BOP19 results CSV from rows dict(scene_id, im_id, obj_id, score, R (3,3),
    t (3,) metres, time seconds (default -1)); t is written in mm."""
    lines = [RESULTS_HEADER] + _format_result_rows(rows, path)
    _atomic_write_bytes(path, ("\n".join(lines) + "\n").encode("utf-8"))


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
    for i, e in enumerate(_load_json(path, list)):
        where = f"detection {i}"
        if not isinstance(e, dict):
            raise BopError(f"{where}: expected a JSON object, got {type(e).__name__}", path)
        d = {"scene_id": _num(_get(e, "scene_id", path, where), path, where, "scene_id",
                              integer=True, nonneg=True)}
        f, v = _alias(e, ("image_id", "im_id"), path, where)
        d["im_id"] = _num(v, path, where, f, integer=True, nonneg=True)
        f, v = _alias(e, ("category_id", "obj_id"), path, where)
        d["obj_id"] = _num(v, path, where, f, integer=True)
        d["score"] = _num(_get(e, "score", path, where), path, where, "score")
        bb = _vec(_get(e, "bbox", path, where), 4, path, where, "bbox", "x, y, width, height")
        if bb[2] < 0 or bb[3] < 0:
            raise _fail(path, where, "bbox", "non-negative width and height", e["bbox"])
        d["bbox"] = bb.tolist()
        if "time" in e:
            d["time"] = _num(e["time"], path, where, "time")
        out.append(d)
    return out


def save_detections(path, dets: Iterable[Mapping]) -> None:
    """Write detections in the BOP/COCO form read by :func:`load_detections`."""
    out = []
    for i, e in enumerate(dets):
        where = f"detection {i}"
        d = {"scene_id": _num(_get(e, "scene_id", path, where), path, where, "scene_id",
                              integer=True),
             "image_id": _num(_get(e, "im_id", path, where), path, where, "im_id", integer=True),
             "category_id": _num(_get(e, "obj_id", path, where), path, where, "obj_id",
                                 integer=True),
             "score": _num(_get(e, "score", path, where), path, where, "score"),
             "bbox": _arr_out(_get(e, "bbox", path, where), (4,), path, where, "bbox").tolist()}
        if "time" in e:
            d["time"] = _num(e["time"], path, where, "time")
        out.append(d)
    _save_json(path, out)


# ----------------------------------------------------------------------------------------------
# dataset layout
# ----------------------------------------------------------------------------------------------

def models_dir(root, model_type: str | None = None) -> str:
    """``<root>/models`` (or ``<root>/models_<model_type>``, e.g. ``eval``)."""
    return os.path.join(os.fspath(root), "models" if not model_type else f"models_{model_type}")


def models_info_path(root, model_type: str | None = None) -> str:
    return os.path.join(models_dir(root, model_type), "models_info.json")


def model_path(root, obj_id: int, model_type: str | None = None) -> str:
    """``<root>/models/obj_{obj_id:06d}.ply``."""
    return os.path.join(models_dir(root, model_type), f"obj_{int(obj_id):06d}.ply")


def camera_path(root) -> str:
    return os.path.join(os.fspath(root), "camera.json")


def test_targets_path(root, name: str = "test_targets_bop19.json") -> str:
    return os.path.join(os.fspath(root), name)


def split_dir(root, split: str) -> str:
    return os.path.join(os.fspath(root), split)


def scene_dir(root, split: str, scene_id: int) -> str:
    """``<root>/<split>/<scene_id:06d>``."""
    return os.path.join(split_dir(root, split), f"{int(scene_id):06d}")


def scene_camera_path(root, split, scene_id) -> str:
    return os.path.join(scene_dir(root, split, scene_id), "scene_camera.json")


def scene_gt_path(root, split, scene_id) -> str:
    return os.path.join(scene_dir(root, split, scene_id), "scene_gt.json")


def scene_gt_info_path(root, split, scene_id) -> str:
    return os.path.join(scene_dir(root, split, scene_id), "scene_gt_info.json")


def rgb_path(root, split, scene_id, im_id, ext: str | None = None) -> str:
    """``rgb/{im_id:06d}.png``; with ``ext=None`` an existing ``.jpg`` is returned when there is
    no ``.png`` (for reading); pass ``ext`` (e.g. ``".jpg"``) to choose when writing."""
    base = os.path.join(scene_dir(root, split, scene_id), "rgb", f"{int(im_id):06d}")
    if ext is not None:
        return base + (ext if ext.startswith(".") else "." + ext)
    if not os.path.exists(base + ".png"):
        for e in (".jpg", ".jpeg"):
            if os.path.exists(base + e):
                return base + e
    return base + ".png"


def depth_path(root, split, scene_id, im_id) -> str:
    return os.path.join(scene_dir(root, split, scene_id), "depth", f"{int(im_id):06d}.png")


def mask_path(root, split, scene_id, im_id, gt_idx) -> str:
    """``mask/{im_id:06d}_{gt_idx:06d}.png`` (amodal silhouette)."""
    return os.path.join(scene_dir(root, split, scene_id), "mask",
                        f"{int(im_id):06d}_{int(gt_idx):06d}.png")


def mask_visib_path(root, split, scene_id, im_id, gt_idx) -> str:
    """``mask_visib/{im_id:06d}_{gt_idx:06d}.png`` (visible part)."""
    return os.path.join(scene_dir(root, split, scene_id), "mask_visib",
                        f"{int(im_id):06d}_{int(gt_idx):06d}.png")


def list_scenes(root, split: str) -> list[int]:
    """Sorted scene ids: the 6-digit sub-folders of ``<root>/<split>``."""
    d = split_dir(root, split)
    if not os.path.isdir(d):
        raise BopError("split folder not found (expected a folder of 6-digit scene folders)", d)
    return sorted(int(n) for n in os.listdir(d)
                  if len(n) == 6 and n.isdigit() and os.path.isdir(os.path.join(d, n)))


def load_split_index(root, split: str, scene_ids: Iterable[int] | None = None,
                     check_models: bool = True) -> list[dict]:
    """Flatten a split into one record per annotated instance, ordered by (scene, image, gt):
    dict(scene_id, im_id, gt_idx, obj_id, R (3,3), t (3,) m, K (3,3), depth_scale, bbox_obj,
    bbox_visib, px_count_all, px_count_valid, px_count_visib, visib_fract, rgb_path, depth_path,
    mask_path, mask_visib_path). Needs ``scene_camera.json``, ``scene_gt.json`` and
    ``scene_gt_info.json`` per scene (consistent image ids and gt counts). With ``check_models``
    every obj_id must have a model: an entry of ``models/models_info.json`` when that file exists,
    else the file ``models/obj_XXXXXX.ply``."""
    scenes = list_scenes(root, split) if scene_ids is None else [int(s) for s in scene_ids]
    known = None
    if check_models and os.path.isfile(models_info_path(root)):
        known = set(load_models_info(models_info_path(root)))
    have_ply: dict[int, bool] = {}
    out = []
    for sid in scenes:
        p_cam, p_gt, p_info = (scene_camera_path(root, split, sid), scene_gt_path(root, split, sid),
                               scene_gt_info_path(root, split, sid))
        cams, gts, infos = load_scene_camera(p_cam), load_scene_gt(p_gt), load_scene_gt_info(p_info)
        for im_id in sorted(gts):
            if im_id not in cams:
                raise BopError(f"im_id {im_id}: no camera entry (the image is in {p_gt})", p_cam,
                               "im_id")
            if im_id not in infos or len(infos[im_id]) != len(gts[im_id]):
                n = len(infos.get(im_id, []))
                raise BopError(f"im_id {im_id}: expected {len(gts[im_id])} entries as in {p_gt}, "
                               f"got {n}", p_info, "im_id")
            cam = cams[im_id]
            rgb = rgb_path(root, split, sid, im_id)
            for gi, (g, inf) in enumerate(zip(gts[im_id], infos[im_id])):
                oid = g["obj_id"]
                if check_models:
                    if known is not None:
                        if oid not in known:
                            raise BopError(f"im_id {im_id} gt {gi}: field 'obj_id' = {oid} has no "
                                           f"model ({models_info_path(root)} has obj ids "
                                           f"{sorted(known)})", p_gt, "obj_id")
                    else:
                        if oid not in have_ply:
                            have_ply[oid] = os.path.isfile(model_path(root, oid))
                        if not have_ply[oid]:
                            raise BopError(f"im_id {im_id} gt {gi}: field 'obj_id' = {oid} has no "
                                           f"model (expected {model_path(root, oid)})", p_gt,
                                           "obj_id")
                out.append({
                    "scene_id": sid, "im_id": im_id, "gt_idx": gi, "obj_id": oid,
                    "R": g["cam_R_m2c"], "t": g["cam_t_m2c"], "K": cam["cam_K"],
                    "depth_scale": cam["depth_scale"],
                    "bbox_obj": inf["bbox_obj"], "bbox_visib": inf["bbox_visib"],
                    "px_count_all": inf["px_count_all"], "px_count_valid": inf["px_count_valid"],
                    "px_count_visib": inf["px_count_visib"], "visib_fract": inf["visib_fract"],
                    "rgb_path": rgb, "depth_path": depth_path(root, split, sid, im_id),
                    "mask_path": mask_path(root, split, sid, im_id, gi),
                    "mask_visib_path": mask_visib_path(root, split, sid, im_id, gi),
                })
    return out
