"""A references folder on disk (written by :mod:`mrpe_dr.refs.render_refs`), and its readers:
:func:`load_refs_meta`, :func:`load_refs`, :func:`load_carved_meshes`.

Files, under the output folder ``out``:

* ``refs/obj_XXXXXX.npz``: ``R`` (M,3,3), ``t`` (M,3) metres, ``K`` (M,3,3) of the 64x64 crop,
  ``image`` (M,3,64,64) float32 in [0,1], ``coords`` (M,3,64,64) float32, ``mask_modal`` and
  ``mask_amodal`` (M,1,64,64) bool, ``source`` (M,3) int64 ``(scene_id, im_id, gt_idx)``,
  ``crop_box`` (M,4) the crop boxes in the full images, ``norm_center`` (3,) and ``norm_scale``
  () of the coordinate normalisation (metres), ``fingerprint`` (the hash of the inputs,
  :mod:`~mrpe_dr.refs.render_refs`);
* ``refs/obj_XXXXXX.png``: contact sheet, one row per reference: image, ``sin(2^0 pi p)`` and
  ``sin(2^(N-1) pi p)`` of the three coordinates shown as RGB, modal and amodal mask;
* ``refs/obj_XXXXXX_carved.ply`` (mesh-less only): the carved surface (BOP ply, mm) that
  replaces the model: the training code must render the object's coordinates (targets and
  ``F_m``) from it, and its ``norm_center/norm_scale`` define the normalised coordinates;
* ``refs.json``: ``N`` (PE frequencies), ``M``, ``dataset``, ``split``, ``mesh_less``, the resolved
  config and, per object, its files, its input fingerprint and the inputs (path, size, mtime,
  sha256 of each file read: model or models_info, images, masks);
* ``config.yaml``: the resolved config.

Every reader raises :class:`RefsError` (a ``ValueError``) for a missing or inconsistent file,
with a message that names the file and says how to remake it.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch
import trimesh

from ..data import bop
from ..runs import file_sha256

__all__ = ["RefsError", "refs_npz_path", "contact_sheet_path", "carved_mesh_path",
           "load_refs_meta", "load_refs", "load_carved_meshes"]


class RefsError(ValueError):
    """References cannot be made or loaded (too few samples, missing or inconsistent files)."""


def refs_npz_path(out_dir, obj_id: int) -> Path:
    """``<out_dir>/refs/obj_XXXXXX.npz``: the arrays of one object."""
    return Path(out_dir) / "refs" / f"obj_{int(obj_id):06d}.npz"


def contact_sheet_path(out_dir, obj_id: int) -> Path:
    """``<out_dir>/refs/obj_XXXXXX.png``: its contact sheet."""
    return Path(out_dir) / "refs" / f"obj_{int(obj_id):06d}.png"


def carved_mesh_path(out_dir, obj_id: int) -> Path:
    """``<out_dir>/refs/obj_XXXXXX_carved.ply``: its carved surface (mesh-less only)."""
    return Path(out_dir) / "refs" / f"obj_{int(obj_id):06d}_carved.ply"


_ARRAYS = {"R": 3, "t": 2, "K": 3, "image": 4, "coords": 4, "mask_modal": 4, "mask_amodal": 4,
           "source": 2}


def load_refs_meta(out_dir) -> dict:
    """The ``refs.json`` of a references folder (RefsError when missing or malformed)."""
    p = Path(out_dir) / "refs.json"
    if not p.is_file():
        raise RefsError(f"no references in {out_dir}: {p} does not exist (run `just render-refs`)")
    try:
        meta = json.loads(p.read_text())
    except ValueError as e:
        raise RefsError(f"{p}: not valid JSON: {e}") from e
    if not isinstance(meta, dict) or not isinstance(meta.get("objects"), dict):
        raise RefsError(f"{p}: expected an object with an 'objects' mapping")
    return meta


def load_refs(out_dir, obj_ids=None) -> dict[int, dict[str, torch.Tensor]]:
    """References for the model: ``{obj_id: {name: tensor}}``.

    Per object: ``R`` (M,3,3), ``t`` (M,3) m, ``K`` (M,3,3), ``image`` (M,3,S,S), ``coords``
    (M,3,S,S), ``mask_modal`` / ``mask_visib`` and ``mask_amodal`` / ``mask`` (M,1,S,S) (both
    names, the second ones are what :meth:`mrpe_dr.model.bank.ReferenceBank.from_objects` takes),
    ``crop_box`` (M,4), ``norm_center`` (3,), ``norm_scale`` () float32, and ``source`` (M,3)
    int64. ``obj_ids``: a subset (default: all objects in ``refs.json``).
    """
    out_dir = Path(out_dir)
    meta = load_refs_meta(out_dir)
    objs = meta["objects"]
    ids = sorted(int(k) for k in objs) if obj_ids is None else [int(o) for o in obj_ids]
    res = {}
    for o in ids:
        e = objs.get(str(o))
        if e is None:
            raise RefsError(f"object {o} has no references in {out_dir / 'refs.json'} "
                            f"(objects: {sorted(int(k) for k in objs)})")
        p = out_dir / e["file"]
        if not p.is_file():
            raise RefsError(f"object {o}: reference file {p} is missing")
        try:
            with np.load(p) as z:
                arrs = {k: z[k] for k in z.files}
        except Exception as ex:  # noqa: BLE001
            raise RefsError(f"object {o}: cannot read {p}: {ex}") from ex
        for k, nd in _ARRAYS.items():
            if k not in arrs:
                raise RefsError(f"{p}: missing array '{k}'")
            if arrs[k].ndim != nd or arrs[k].shape[0] != int(meta.get("M", arrs[k].shape[0])):
                raise RefsError(f"{p}: array '{k}' has shape {arrs[k].shape}, expected {nd} dims "
                                f"with M={meta.get('M')} first")
        if "fingerprint" in arrs and str(arrs["fingerprint"]) != e.get("fingerprint"):
            raise RefsError(f"{p} does not match {out_dir / 'refs.json'} (fingerprints differ): "
                            f"rerun `just render-refs`")
        d = {k: torch.from_numpy(np.asarray(arrs[k], np.float32)) for k in
             ("R", "t", "K", "image", "coords", "crop_box", "norm_center", "norm_scale") if k in arrs}
        d["mask_modal"] = torch.from_numpy(arrs["mask_modal"].astype(np.float32))
        d["mask_amodal"] = torch.from_numpy(arrs["mask_amodal"].astype(np.float32))
        d["mask_visib"] = d["mask_modal"]
        d["mask"] = d["mask_amodal"]
        d["source"] = torch.from_numpy(arrs["source"].astype(np.int64))
        res[o] = d
    return res


def load_carved_meshes(out_dir, obj_ids=None) -> dict:
    """Mesh-less references: ``{obj_id: trimesh.Trimesh (metres)}`` of the carved surfaces (to
    build the FeatureRenderer of training / evaluation). RefsError for a mesh-based folder."""

    out_dir = Path(out_dir)
    meta = load_refs_meta(out_dir)
    if not meta.get("mesh_less"):
        raise RefsError(f"{out_dir / 'refs.json'}: these references were rendered from the meshes "
                        f"(mesh_less: false); there are no carved surfaces")
    objs = meta["objects"]
    ids = sorted(int(k) for k in objs) if obj_ids is None else [int(o) for o in obj_ids]
    res = {}
    for o in ids:
        e = objs.get(str(o))
        if e is None or not e.get("mesh"):
            raise RefsError(f"object {o} has no carved surface in {out_dir / 'refs.json'}")
        p = out_dir / e["mesh"]
        if not p.is_file():
            raise RefsError(f"object {o}: carved surface {p} is missing (rerun `just render-refs`)")
        if e.get("mesh_sha256") and file_sha256(p) != e["mesh_sha256"]:
            raise RefsError(f"{p} does not match {out_dir / 'refs.json'} (hash differs): rerun "
                            f"`just render-refs`")
        d = bop.read_ply(p)
        res[o] = trimesh.Trimesh(d["pts"], d["faces"], process=False)
    return res
