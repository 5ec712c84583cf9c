"""Object models: BOP model PLY files (read / write, mm on disk, metres in memory),
:func:`load_model`, ``models_info.json`` (:func:`compute_model_info`, load / save, in BOP mm
form) and a whole ``models/`` folder written at once (:func:`write_models_dir`)."""

from __future__ import annotations

import math
import os
import shutil
import tempfile
from pathlib import Path
from typing import Mapping

import numpy as np

from ...fsio import atomic_replace_dir, atomic_write_bytes
from .checks import check_mesh  # faces to render, a non-zero extent
from .errors import BopError, _arr_out, _fail, checked_number, checked_vector, required_field
from .files import (MM_PER_M, _int_keys, _json_value, _read_bytes, save_json,
                    load_json)
from .paths import model_path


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
    if fmt == "ascii":
        return _read_ply_ascii(data, offset, elements, path)
    return _read_ply_binary(data, offset, "<" if fmt == "binary_little_endian" else ">",
                            elements, path)


def _read_ply_ascii(data: bytes, offset: int, elements, path) -> dict:
    """:func:`_read_ply_elements` of an ASCII body."""
    out = {}
    toks = data[offset:].split()
    pos = 0
    for el in elements:
        n, props = el["count"], el["props"]
        if n == 0:
            out[el["name"]] = {p[0]: np.zeros((0,) if p[2] is None else (0, 3)) for p in props}
            continue
        out[el["name"]], pos = _ascii_element(toks, pos, el, path)
    return out


def _ascii_element(toks: list, pos: int, el: dict, path):
    """The columns of ASCII element ``el`` (n > 0 records) starting at token ``pos``, and the
    position after it."""
    n, props = el["count"], el["props"]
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
    return cols, pos + n * width


def _read_ply_binary(data: bytes, offset: int, endian: str, elements, path) -> dict:
    """:func:`_read_ply_elements` of a binary body (``endian`` '<' or '>')."""
    out = {}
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
    atomic_write_bytes(path, header + vert.tobytes() + face_bytes)


def load_model(root, obj_id: int) -> dict:
    """:func:`read_ply` of ``models/obj_{obj_id:06d}.ply``; a missing file is a BopError naming the
    obj_id."""
    p = model_path(root, obj_id)
    if not os.path.isfile(p):
        raise BopError(f"field 'obj_id' = {obj_id}: no model file (expected {p})", p, "obj_id")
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
            axis, off = _axis_offset(s, None, f"compute_model_info: symmetries_continuous[{i}]",
                                     default_offset=[0.0, 0.0, 0.0])
            out.append({"axis": axis.tolist(), "offset": (off * MM_PER_M).tolist()})
        info["symmetries_continuous"] = out
    return info


def _axis_offset(s, path, where: str, default_offset=None):
    """``(axis (3,), offset (3,))`` of one continuous symmetry ``{axis, offset}``: the axis must be
    a non-zero 3-vector; the offset is required unless ``default_offset`` is given."""
    axis = checked_vector(required_field(s, "axis", path, where), 3, path, where, "axis")
    if np.linalg.norm(axis) == 0:
        raise _fail(path, where, "axis", "a non-zero vector", axis.tolist())
    raw = s.get("offset", default_offset) if default_offset is not None else required_field(s, "offset", path, where)
    return axis, checked_vector(raw, 3, path, where, "offset")


_INFO_FIELDS = ("diameter", "min_x", "min_y", "min_z", "size_x", "size_y", "size_z")


def _validate_model_info(info, path, where) -> dict:
    if not isinstance(info, dict):
        raise BopError(f"{where}: expected a JSON object, got {type(info).__name__}", path)
    out = dict(info)
    for f in _INFO_FIELDS:
        out[f] = checked_number(required_field(info, f, path, where), path, where, f,
                      nonneg=f == "diameter" or f.startswith("size"))
    if out["diameter"] <= 0:  # every metric threshold is a fraction of it
        raise _fail(path, where, "diameter", "a positive number (mm)", out["diameter"])
    if "symmetries_discrete" in info:
        syms = info["symmetries_discrete"]
        if not isinstance(syms, list):
            raise _fail(path, where, "symmetries_discrete", "a list of 16-number lists", syms)
        out["symmetries_discrete"] = [
            checked_vector(s, 16, path, f"{where}: symmetries_discrete[{i}]", "symmetries_discrete",
                 "flattened row-major 4x4").tolist() for i, s in enumerate(syms)]
    if "symmetries_continuous" in info:
        syms = info["symmetries_continuous"]
        if not isinstance(syms, list):
            raise _fail(path, where, "symmetries_continuous", "a list of {axis, offset}", syms)
        cont = []
        for i, s in enumerate(syms):
            axis, off = _axis_offset(s, path, f"{where}: symmetries_continuous[{i}]")
            cont.append({"axis": axis.tolist(), "offset": off.tolist()})
        out["symmetries_continuous"] = cont
    return out


def load_models_info(path) -> dict[int, dict]:
    """``models_info.json`` -> {obj_id: info} in BOP mm form (see the module docstring), with the
    required fields ``diameter, min_x, min_y, min_z, size_x, size_y, size_z`` validated, and
    ``symmetries_discrete`` (lists of 16 numbers) / ``symmetries_continuous`` ({axis, offset})
    when present."""
    raw = _int_keys(load_json(path, dict), path, "obj_id")
    return {k: _validate_model_info(v, path, f"obj_id {k}") for k, v in sorted(raw.items())}


def save_models_info(path, infos: Mapping[int, Mapping]) -> None:
    """Write ``models_info.json`` from {obj_id: info in BOP mm form} (validated first)."""
    out = {}
    for k, v in infos.items():
        oid = checked_number(k, path, "", "obj_id", integer=True)
        out[oid] = _json_value(_validate_model_info(_json_value(dict(v)), path, f"obj_id {oid}"))
    save_json(path, out)


# ----------------------------------------------------------------------------------------------
# a whole models/ folder
# ----------------------------------------------------------------------------------------------

def _sym_to_metres(disc, cont, where: str):
    """BOP-form symmetries (mm) -> the metre form :func:`compute_model_info` takes."""
    d_out = []
    for i, T in enumerate(disc or []):
        m = np.asarray(T, np.float64)
        if m.size != 16:
            raise ValueError(f"{where}: field 'symmetries_discrete[{i}]': expected a 4x4 matrix "
                             f"or 16 numbers, got shape {m.shape}")
        m = m.reshape(4, 4).copy()
        if not np.allclose(m[3], [0, 0, 0, 1]) or not np.allclose(m[:3, :3] @ m[:3, :3].T,
                                                                   np.eye(3), atol=1e-4):
            raise ValueError(f"{where}: field 'symmetries_discrete[{i}]': not a rigid transform "
                             f"(rotation part must be orthonormal, last row 0 0 0 1)")
        m[:3, 3] /= 1000.0
        d_out.append(m)
    c_out = []
    for i, c in enumerate(cont or []):
        if not isinstance(c, Mapping) or "axis" not in c:
            raise ValueError(f"{where}: field 'symmetries_continuous[{i}]': expected "
                             f"{{'axis': [3], 'offset': [3] mm}}, got {c!r}")
        axis = np.asarray(c["axis"], np.float64).reshape(-1)
        off = np.asarray(c.get("offset", (0.0, 0.0, 0.0)), np.float64).reshape(-1)
        if axis.size != 3 or off.size != 3 or np.linalg.norm(axis) == 0:
            raise ValueError(f"{where}: field 'symmetries_continuous[{i}]': axis must be a "
                             f"non-zero 3-vector and offset a 3-vector (mm)")
        c_out.append({"axis": axis.tolist(), "offset": (off / 1000.0).tolist()})
    return d_out, c_out


def write_models_dir(entries, out_dir, where: str) -> Path:
    """A BOP ``models/`` folder from meshes in memory (the writer of ``synth``'s procedural objects
    and imported meshes): ``entries`` is a list of ``(obj_id, vertices_m, faces, normals, colours,
    disc_mm, cont_mm)``; writes ``out_dir/models`` atomically and returns that path."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    final = out_dir / "models"
    tmp = Path(tempfile.mkdtemp(prefix=".models.tmp-", dir=out_dir))
    try:
        infos = {}
        for oid, verts, faces, normals, colours, disc, cont in entries:
            d_m, c_m = _sym_to_metres(disc, cont, f"{where}: obj_id {oid}")
            write_ply(tmp / f"obj_{oid:06d}.ply", verts, faces, normals=normals, colors=colours)
            infos[oid] = compute_model_info(verts, d_m, c_m)
        save_models_info(tmp / "models_info.json", infos)
        atomic_replace_dir(tmp, final)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return final
