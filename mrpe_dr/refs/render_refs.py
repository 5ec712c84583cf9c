"""Offline references (paper: "Offline Reference Generation"; DESIGN.md method points 2 and 9).

For every object of a BOP dataset, ``M`` training samples are chosen by farthest point sampling
of their rotations (:mod:`mrpe_dr.refs.fps`); for each reference ``r`` we store

* ``I_r``: the zoom-in crop of its training image: the square box of side
  ``crop_scale * max(w, h)`` around the centre of ``bbox_obj`` (the amodal box: a reference is
  chosen well visible, and its crop should frame the whole object), cut out at
  ``feat_size * image_supersample`` pixels with bilinear interpolation and area-averaged to
  ``feat_size`` (64), like the query image ``I_q`` of the network (its crop at ``input_size``,
  area-resized to 64);
* ``K_r``: the intrinsics of that 64x64 crop (``crop_intrinsics``);
* ``coords``: normalised object coordinates rendered by :class:`mrpe_dr.render.FeatureRenderer`
  at ``(K_r, R_r, t_r)``, 64x64 (0 on the background); ``G_r = gamma(coords)`` is computed where
  it is used (``ReferenceBank.features``) and not stored;
* ``mask_amodal`` (M_r+): the rendered silhouette;
* ``mask_modal`` (M_r-): the dataset's ``mask_visib`` cropped with the same box (nearest
  neighbour) **intersected with** ``mask_amodal``, so that the modal mask is always a subset of
  the amodal one and both live on the rendered silhouette (the dataset mask and the render can
  differ by a pixel along the boundary, and in the mesh-less setting the carved hull is larger
  than the object).

Files, under the output folder ``out``: see :mod:`mrpe_dr.refs.store`, which reads them.

Up-to-date check: an object is skipped when ``refs.json`` holds its fingerprint (sha256 of the
format version, the config keys that change the result, the object's annotations in the split and
the content of every input file), and its npz (with the same fingerprint inside) and other files
exist. All files are written atomically (:mod:`mrpe_dr.fsio`), ``refs.json`` after each object,
so a killed run leaves complete files or none; stale temporary files of dead runs are removed at
the next start.

Mesh-less setting (``mesh_less: true``, DProST): no model file is read. The M references' full
(amodal) masks ``mask/`` are cropped with their boxes at ``carve_mask_size`` pixels, a visual hull
is carved (:mod:`mrpe_dr.refs.carve`) at ``carve_resolution``^3 voxels inside a box given by
``carve_bounds``: ``models_info`` (default: the object's 3D bounding box from models_info.json,
six numbers of metadata that BOP ships with every dataset, enlarged by ``carve_margin`` per side;
no vertex or face of the model is read) or ``masks`` (strictly model-free: a box from the masks
and poses alone, see :func:`mrpe_dr.refs.carve.bounds_from_masks`), and its surface is rendered
instead of the mesh. The box matters with few views: a hull from M=4 FPS views has large
unobserved wedges that the models_info box cuts off (``tests/refs/carve_chamfer.py`` measures
both).
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np
import torch
import trimesh

from ..config import ConfigError, save_resolved, to_dict
from ..data import bop
from ..fsio import atomic_write_json, atomic_write_npz, remove_stale_tmp
from ..geometry.camera import crop_box_from_bbox, crop_image, crop_intrinsics
from ..geometry.encoding import positional_encoding_image
from ..runs import file_sha256
from ..viz import save_png
from . import carve as carve_mod
from .fps import eligible_mask, select_references
from .store import (RefsError, carved_mesh_path, contact_sheet_path, load_carved_meshes, load_refs,
                    load_refs_meta, refs_npz_path)

__all__ = ["RefsConfig", "RefsError", "FORMAT_VERSION", "build_references", "load_refs",
           "load_refs_meta", "load_carved_meshes", "refs_npz_path", "contact_sheet_path",
           "carved_mesh_path", "default_out_dir", "image_size", "reference_inputs",
           "carve_object", "reference_sheet"]

FORMAT_VERSION = 1
"""Bump when the content of the stored references changes for the same inputs."""


@dataclass
class RefsConfig:
    """Offline references: FPS selection over a BOP training split + rendered features."""

    dataset: str = ""
    """BOP dataset root (with models/ and the split folder); required."""
    split: str = "train_pbr"
    """Training split to choose the references from."""
    out: str = ""
    """Output folder; empty: runs/refs/<dataset name>_<split>_M<num_refs>[_meshless]."""
    obj_ids: list[int] = field(default_factory=list)
    """Objects to process; empty: every object annotated in the split."""
    num_refs: int = field(default=4, metadata={"min": 1})
    """M, references per object (paper: 4; 1 and 8 in the ablation)."""
    n_freqs: int = field(default=5, metadata={"min": 1})
    """N, positional-encoding frequencies (recorded in refs.json, used by the contact sheet)."""
    feat_size: int = field(default=64, metadata={"min": 8})
    """Side of the stored reference images and features (paper: 64)."""
    crop_scale: float = field(default=1.5, metadata={"min": 1.0})
    """Zoom-in crop side relative to max(w, h) of bbox_obj."""
    image_supersample: int = field(default=2, metadata={"min": 1})
    """I_r is cropped at feat_size * this (bilinear) and area-averaged to feat_size."""
    min_visib_fract: float = field(default=0.75, metadata={"min": 0.0, "max": 1.0})
    """Only samples with visib_fract >= this may become references."""
    require_inside: bool = True
    """Only samples whose bbox_obj lies inside the image may become references."""
    model_type: str = ""
    """Model folder: '' -> models/, 'eval' -> models_eval/ (mesh mode only)."""
    mesh_less: bool = False
    """Mesh-less setting: render from a visual hull carved from the reference masks."""
    carve_resolution: int = field(default=64, metadata={"min": 8})
    """Voxels per axis of the carved volume."""
    carve_mask_size: int = field(default=256, metadata={"min": 16})
    """Side of the mask crops used for carving (pixels)."""
    carve_bounds: Literal["models_info", "masks"] = "models_info"
    """Carving volume: the models_info.json bbox (+margin), or from the masks and poses alone."""
    carve_margin: float = field(default=0.05, metadata={"min": 0.0})
    """Relative enlargement per side of the carving box."""
    carve_smooth: int = field(default=0, metadata={"min": 0})
    """Taubin smoothing iterations of the carved surface."""
    contact_sheet: bool = True
    """Write refs/obj_XXXXXX.png contact sheets."""
    force: bool = False
    """Recompute every object even when its references are up to date."""
    variant: str = "llvm_ad_rgb"
    """Mitsuba variant of the renderer."""
    progress: bool = True
    """Show a progress bar."""

    def validate(self) -> None:
        if self.carve_resolution > 512:
            raise ValueError(f"key 'carve_resolution': must be <= 512, got {self.carve_resolution}")


# keys that do not change the stored references
_NON_RESULT_KEYS = ("dataset", "split", "out", "obj_ids", "force", "variant", "progress",
                    "contact_sheet")


def _result_config(cfg: RefsConfig) -> dict:
    d = to_dict(cfg)
    for k in _NON_RESULT_KEYS:
        d.pop(k, None)
    if not cfg.mesh_less:
        for k in list(d):
            if k.startswith("carve_"):
                d.pop(k)
    else:
        d.pop("model_type", None)
    return d


def default_out_dir(cfg: RefsConfig) -> Path:
    """``cfg.out`` or ``runs/refs/<dataset name>_<split>_M<num_refs>[_meshless]``."""
    if cfg.out:
        return Path(cfg.out)
    name = Path(os.path.abspath(cfg.dataset)).name or "dataset"
    return Path("runs") / "refs" / f"{name}_{cfg.split}_M{cfg.num_refs}{'_meshless' if cfg.mesh_less else ''}"


# ---------------------------------------------------------------------------------------------
# small helpers: image size from the header, hashing
# ---------------------------------------------------------------------------------------------

def image_size(path) -> tuple[int, int]:
    """``(width, height)`` of a PNG or JPEG read from its header (falls back to decoding):
    :func:`mrpe_dr.data.validate.image_size`."""
    from ..data.validate import image_size as _size

    return _size(path)


def _file_record(path, cache: dict) -> dict:
    p = os.path.abspath(os.fspath(path))
    if p in cache:
        return cache[p]
    try:
        st = os.stat(p)
        sha256 = file_sha256(p)
    except OSError as e:
        raise bop.BopError(f"cannot read input file: {e}", p) from e
    rec = {"path": p, "size": st.st_size, "mtime": st.st_mtime, "sha256": sha256}
    cache[p] = rec
    return rec


def _annotations_hash(samples: list[dict]) -> str:
    h = hashlib.sha256()
    for s in samples:
        h.update(np.array([s["scene_id"], s["im_id"], s["gt_idx"], s["obj_id"]], np.int64).tobytes())
        for k in ("R", "t", "K", "bbox_obj", "visib_fract"):
            h.update(np.asarray(s[k], np.float64).tobytes())
    return h.hexdigest()


# ---------------------------------------------------------------------------------------------
# selection and inputs
# ---------------------------------------------------------------------------------------------

def _eligible(samples: list[dict], cfg: RefsConfig, size_cache: dict) -> list[int]:
    """Indices into ``samples`` of the eligible ones (visibility, then bbox inside the image)."""
    vis_ok = eligible_mask(samples, cfg.min_visib_fract)
    idx = [i for i in range(len(samples)) if vis_ok[i]]
    if not cfg.require_inside or not idx:
        return idx
    sizes = []
    for i in idx:
        p = samples[i]["rgb_path"]
        if p not in size_cache:
            size_cache[p] = image_size(p)
        sizes.append(size_cache[p])
    ok = eligible_mask([samples[i] for i in idx], cfg.min_visib_fract, sizes)
    return [i for i, k in zip(idx, ok) if k]


def _choose(samples: list[dict], obj_id: int, cfg: RefsConfig, size_cache: dict) -> list[dict]:
    elig = _eligible(samples, cfg, size_cache)
    if len(elig) < cfg.num_refs:
        cond = f"visib_fract >= {cfg.min_visib_fract}"
        if cfg.require_inside:
            cond += " and bbox_obj inside the image"
        raise RefsError(
            f"object {obj_id}: split '{cfg.split}' of {cfg.dataset} has only {len(elig)} samples "
            f"with {cond} (of {len(samples)} annotated); num_refs={cfg.num_refs} references are "
            f"needed. Lower 'min_visib_fract' (now {cfg.min_visib_fract}) or 'num_refs', or set "
            f"require_inside=false.")
    chosen = select_references([samples[i] for i in elig], cfg.num_refs)
    return [samples[elig[int(i)]] for i in chosen]


def reference_inputs(chosen: list[dict], cfg: RefsConfig) -> dict:
    """Crops of the chosen samples: image (M,3,S,S) float32, K (M,3,3) at S = feat_size,
    mask_visib (M,S,S) bool, crop_box (M,4)."""
    import cv2

    S = cfg.feat_size
    big = S * cfg.image_supersample
    images, Ks, mvis, boxes = [], [], [], []
    for s in chosen:
        box = crop_box_from_bbox(np.asarray(s["bbox_obj"], np.float64), cfg.crop_scale)
        img = bop.load_image(s["rgb_path"]).astype(np.float32) / 255.0
        crop = crop_image(img, box, big, cv2.INTER_LINEAR)
        if big != S:
            crop = cv2.resize(crop, (S, S), interpolation=cv2.INTER_AREA)
        images.append(np.clip(crop, 0.0, 1.0).transpose(2, 0, 1))
        m = bop.load_mask(s["mask_visib_path"])
        mvis.append(crop_image(m, box, S, cv2.INTER_NEAREST))
        Ks.append(crop_intrinsics(np.asarray(s["K"], np.float64), box, S))
        boxes.append(box)
    return {"image": np.stack(images).astype(np.float32), "K": np.stack(Ks),
            "mask_visib": np.stack(mvis).astype(bool), "crop_box": np.stack(boxes)}


def carve_object(chosen: list[dict], cfg: RefsConfig, model_info: dict | None = None):
    """Mesh-less surface of an object from its references' full masks.

    Returns ``(mesh (trimesh, metres), bounds (2,3))``. ``model_info`` (BOP mm form) is needed
    for ``carve_bounds: models_info``.
    """
    import cv2

    S = cfg.carve_mask_size
    masks, Ks, Rs, ts = [], [], [], []
    for s in chosen:
        box = crop_box_from_bbox(np.asarray(s["bbox_obj"], np.float64), cfg.crop_scale)
        masks.append(crop_image(bop.load_mask(s["mask_path"]), box, S, cv2.INTER_NEAREST))
        Ks.append(crop_intrinsics(np.asarray(s["K"], np.float64), box, S))
        Rs.append(_rotation(s))
        ts.append(np.asarray(s["t"], np.float64))
    masks, Ks, Rs, ts = np.stack(masks), np.stack(Ks), np.stack(Rs), np.stack(ts)
    for m, s in zip(masks, chosen):
        if not m.any():
            raise RefsError(f"mesh-less carving: the mask {s['mask_path']} is empty inside its crop")
    if cfg.carve_bounds == "models_info":
        if model_info is None:
            raise RefsError("carve_bounds=models_info needs the object's models_info.json entry")
        lo = np.array([model_info["min_x"], model_info["min_y"], model_info["min_z"]]) / 1000.0
        size = np.array([model_info["size_x"], model_info["size_y"], model_info["size_z"]]) / 1000.0
        size = np.maximum(size, 1e-3 * size.max())
        bounds = np.stack([lo - cfg.carve_margin * size, lo + size + cfg.carve_margin * size])
    else:
        bounds = carve_mod.bounds_from_masks(masks, Ks, Rs, ts, margin=cfg.carve_margin)
    field_ = carve_mod.visual_hull_field(masks, Ks, Rs, ts, bounds, cfg.carve_resolution)
    if not (field_ > 0).any():
        raise RefsError("mesh-less carving left no voxel: the reference masks and poses disagree")
    mesh = carve_mod.occupancy_to_mesh(field_, bounds, cfg.carve_smooth)
    return mesh, bounds


def _rotation(sample: dict) -> np.ndarray:
    """The sample's GT rotation as an exact rotation (the nearest one, by SVD): real BOP ground
    truth is orthonormal only to ~1e-2, the renderer refuses more than 1e-3, and the references'
    poses enter Algorithm 1 as rotations."""
    from ..data.validate import nearest_rotation

    return np.asarray(nearest_rotation(np.asarray(sample["R"], np.float64).reshape(3, 3)), np.float64)


def _make_renderer(meshes: dict, cfg: RefsConfig):
    from ..render import FeatureRenderer

    return FeatureRenderer(meshes, variant=cfg.variant)


def _render(renderer, obj_id: int, chosen: list[dict], K: np.ndarray, S: int) -> dict:
    M = len(chosen)
    R = torch.from_numpy(np.stack([_rotation(s) for s in chosen])).float()
    t = torch.from_numpy(np.stack([np.asarray(s["t"], np.float64) for s in chosen])).float()
    Kt = torch.from_numpy(np.asarray(K, np.float64)).float()
    out = renderer.render(torch.full((M,), int(obj_id), dtype=torch.long), R, t, Kt, S, S)
    return {k: np.array(v.detach().cpu().numpy() if isinstance(v, torch.Tensor) else v)
            for k, v in out.items()}


# ---------------------------------------------------------------------------------------------
# contact sheet
# ---------------------------------------------------------------------------------------------

def reference_sheet(image, coords, mask_modal, mask_amodal, n_freqs: int, source=None,
                    zoom: int = 2) -> np.ndarray:
    """uint8 RGB sheet, one row per reference: image | sin(2^0 pi p) | sin(2^(N-1) pi p) | modal |
    amodal (the PE images show the x, y, z channels as R, G, B, mapped from [-1, 1] to [0, 1]).

    Arrays as stored in the npz (numpy, leading M).
    """
    import cv2

    coords_t = torch.from_numpy(np.asarray(coords, np.float32))
    amodal_t = torch.from_numpy(np.asarray(mask_amodal, np.float32))
    pe = positional_encoding_image(coords_t, amodal_t, n_freqs, background=0.0).numpy()
    lo = pe[:, 0:3]
    hi = pe[:, 6 * (n_freqs - 1): 6 * (n_freqs - 1) + 3]
    M, _, H, W = np.asarray(image).shape
    cols = [np.asarray(image, np.float32), 0.5 * (lo + 1), 0.5 * (hi + 1),
            np.repeat(np.asarray(mask_modal, np.float32), 3, 1),
            np.repeat(np.asarray(mask_amodal, np.float32), 3, 1)]
    labels = ["image I_r", "sin(pi p)", f"sin(2^{n_freqs - 1} pi p)", "modal M-", "amodal M+"]
    th, tw = H * zoom, W * zoom
    head, gap = 18, 2
    sheet = np.full((head + M * (th + gap), len(cols) * (tw + gap), 3), 255, np.uint8)
    for c, lab in enumerate(labels):
        cv2.putText(sheet, lab, (c * (tw + gap) + 3, 13), cv2.FONT_HERSHEY_SIMPLEX, 0.36,
                    (0, 0, 0), 1, cv2.LINE_AA)
    for r in range(M):
        y0 = head + r * (th + gap)
        for c, col in enumerate(cols):
            tile = (np.clip(col[r].transpose(1, 2, 0), 0, 1) * 255 + 0.5).astype(np.uint8)
            tile = cv2.resize(tile, (tw, th), interpolation=cv2.INTER_NEAREST)
            x0 = c * (tw + gap)
            sheet[y0:y0 + th, x0:x0 + tw] = tile
        if source is not None:
            s = np.asarray(source)[r]
            txt = f"{int(s[0])}/{int(s[1])}/{int(s[2])}"
            cv2.putText(sheet, txt, (3, y0 + th - 4), cv2.FONT_HERSHEY_SIMPLEX, 0.3,
                        (255, 255, 0), 1, cv2.LINE_AA)
    return sheet


# ---------------------------------------------------------------------------------------------
# the program
# ---------------------------------------------------------------------------------------------

def _load_json_or_empty(path: Path) -> dict:
    if not path.is_file():
        return {}
    try:
        d = json.loads(path.read_text())
        return d if isinstance(d, dict) else {}
    except (OSError, ValueError):
        return {}


def _npz_fingerprint(path: Path) -> str | None:
    try:
        with np.load(path) as z:
            return str(z["fingerprint"])
    except Exception:  # noqa: BLE001 - unreadable / old / partial file: not up to date
        return None


def build_references(cfg: RefsConfig) -> dict:
    """Make (or bring up to date) the references of ``cfg``; returns a summary
    ``{"out": Path, "rendered": [obj_id...], "skipped": [obj_id...]}``. One process at a time
    per output folder (``<out>/.refs.lock``, :class:`mrpe_dr.runs.RunLock`).

    Raises :class:`RefsError` (too few eligible samples, unknown object, output folder in use or
    not writable), ``BopError`` (bad dataset files) or ``ConfigError`` (missing ``dataset``).
    """
    import contextlib

    with contextlib.ExitStack() as stack:  # the lock is taken once the selection succeeded
        return _build_references(cfg, stack)


@dataclass
class _Run:
    """What the objects of one :func:`build_references` run share."""

    cfg: RefsConfig
    root: str  # absolute dataset root
    out: Path
    info_path: str  # models_info.json of the dataset
    infos: dict | None  # its entries {obj_id: ...}: only read for carve_bounds=models_info
    config_hash: str
    file_cache: dict = field(default_factory=dict)  # {abs path: _file_record}

    @property
    def need_info(self) -> bool:
        return _needs_models_info(self.cfg)


def _needs_models_info(cfg: RefsConfig) -> bool:
    """Mesh-less carving inside the models_info box: the object's entry is an input."""
    return cfg.mesh_less and cfg.carve_bounds == "models_info"


def _split_objects(cfg: RefsConfig) -> tuple[str, dict[int, list[dict]], list[int]]:
    """``(root, {obj_id: samples of the split}, obj_ids to process)``; ConfigError / RefsError for
    a missing dataset key or folder, an empty split or an object without samples."""
    if not cfg.dataset:
        raise ConfigError("key 'dataset' is required (the BOP dataset root), e.g. dataset=data/synth")
    root = os.path.abspath(cfg.dataset)
    if not os.path.isdir(root):
        raise RefsError(f"dataset folder {root} does not exist (key 'dataset')")
    index = bop.load_split_index(root, cfg.split, check_models=not cfg.mesh_less)
    by_obj: dict[int, list[dict]] = {}
    for s in index:
        by_obj.setdefault(int(s["obj_id"]), []).append(s)
    obj_ids = [int(o) for o in cfg.obj_ids] if cfg.obj_ids else sorted(by_obj)
    if not obj_ids:
        raise RefsError(f"split '{cfg.split}' of {root} has no annotated objects")
    for o in obj_ids:
        if o not in by_obj:
            raise RefsError(f"object {o}: no samples in split '{cfg.split}' of {root} (objects there: "
                            f"{sorted(by_obj)})")
    return root, by_obj, obj_ids


def _open_out(out: Path, stack) -> None:
    """Make ``out`` and ``out/refs``, take the lock (held by ``stack``) and remove stale
    temporary files."""
    from ..runs import RunLock, check_writable_dir

    check_writable_dir(out, "out", error=RefsError)
    stack.enter_context(RunLock(out, ".refs.lock", "render-refs", error=RefsError))
    refs_dir = out / "refs"
    refs_dir.mkdir(parents=True, exist_ok=True)
    remove_stale_tmp(refs_dir)
    remove_stale_tmp(out)


def _start_meta(run: _Run, meta_path: Path) -> tuple[dict, dict]:
    """``(meta, objects)``: the refs.json content of this run, with ``objects`` the entries of the
    existing refs.json that have this run's config hash (``meta['objects']`` at first)."""
    cfg = run.cfg
    old = _load_json_or_empty(meta_path)
    objects = {k: v for k, v in old.get("objects", {}).items()
               if isinstance(v, dict) and v.get("config_hash") == run.config_hash}
    meta = {
        "format_version": FORMAT_VERSION,
        "N": cfg.n_freqs, "M": cfg.num_refs, "feat_size": cfg.feat_size,
        "dataset": run.root, "split": cfg.split, "mesh_less": cfg.mesh_less,
        "config": to_dict(cfg), "config_hash": run.config_hash, "objects": objects,
    }
    return meta, objects


def _object_inputs(run: _Run, obj_id: int, chosen: list[dict]) -> list[dict]:
    """The input files of one object, ``[{'role', **_file_record}]``: model (mesh mode) or
    models_info (carve_bounds=models_info), then per reference rgb, mask_visib (and mask)."""
    cfg = run.cfg
    inputs = []
    if cfg.mesh_less:
        if run.need_info:
            if obj_id not in run.infos:
                raise RefsError(f"object {obj_id}: no entry in {run.info_path} (needed by "
                                f"carve_bounds=models_info)")
            inputs.append({"role": "models_info", **_file_record(run.info_path, run.file_cache)})
    else:
        inputs.append({"role": "model", **_file_record(
            bop.model_path(run.root, obj_id, cfg.model_type or None), run.file_cache)})
    for s in chosen:
        inputs.append({"role": "rgb", **_file_record(s["rgb_path"], run.file_cache)})
        inputs.append({"role": "mask_visib", **_file_record(s["mask_visib_path"], run.file_cache)})
        if cfg.mesh_less:
            inputs.append({"role": "mask", **_file_record(s["mask_path"], run.file_cache)})
    return inputs


def _fingerprint(run: _Run, obj_id: int, samples: list[dict], inputs: list[dict]) -> str:
    """sha256 of the config hash, the object's annotations in the split and its input files."""
    return hashlib.sha256(json.dumps({
        "config_hash": run.config_hash, "obj_id": obj_id,
        "annotations": _annotations_hash(samples),
        "inputs": [(r["role"], r["sha256"]) for r in inputs],
        "info": (run.infos[obj_id] if run.need_info else None),
    }, sort_keys=True, default=str).encode()).hexdigest()


def _up_to_date(run: _Run, obj_id: int, entry: dict | None, fp: str) -> bool:
    """The object's refs.json ``entry`` has fingerprint ``fp`` and its files exist and agree."""
    cfg, out = run.cfg, run.out
    npz_path = refs_npz_path(out, obj_id)
    ply_path = carved_mesh_path(out, obj_id)
    return (not cfg.force and entry is not None and entry.get("fingerprint") == fp
            and npz_path.is_file() and _npz_fingerprint(npz_path) == fp
            and (not cfg.contact_sheet or contact_sheet_path(out, obj_id).is_file())
            and (not cfg.mesh_less or (ply_path.is_file() and _file_record(
                ply_path, {})["sha256"] == entry.get("mesh_sha256"))))


def _object_mesh(run: _Run, obj_id: int, chosen: list[dict]):
    """``(mesh (trimesh, metres), carve bounds (2, 3) or None)``: the carved surface (mesh-less)
    or the dataset's model."""
    cfg = run.cfg
    if cfg.mesh_less:
        carved, bounds = carve_object(chosen, cfg, run.infos[obj_id] if run.need_info else None)
        # render exactly the surface that the ply will hold (float32 millimetres)
        v = (np.asarray(carved.vertices) * 1000.0).astype(np.float32).astype(np.float64) / 1000.0
        return trimesh.Trimesh(v, np.asarray(carved.faces), process=False), bounds
    mpath = bop.model_path(run.root, obj_id, cfg.model_type or None)
    d = bop.load_model(run.root, obj_id) if not cfg.model_type else bop.read_ply(mpath)
    if len(d["faces"]) == 0:
        raise RefsError(f"object {obj_id}: model {mpath} has no faces (a mesh is needed "
                        f"to render coordinates; or use mesh_less=true)")
    return trimesh.Trimesh(d["pts"], d["faces"], process=False), None


def _reference_arrays(renderer, obj_id: int, chosen: list[dict], crops: dict, S: int,
                      fp: str) -> dict:
    """The npz arrays of one object (module docstring): its M crops ``crops``
    (:func:`reference_inputs`) and their renders at S x S."""
    r = _render(renderer, obj_id, chosen, crops["K"], S)
    amodal = np.asarray(r["mask"]) > 0.5
    modal = crops["mask_visib"][:, None] & amodal
    center, scale = renderer.norm_params[obj_id]
    return {
        "R": np.stack([_rotation(s) for s in chosen]).astype(np.float32),
        "t": np.stack([np.asarray(s["t"], np.float64) for s in chosen]).astype(np.float32),
        "K": crops["K"].astype(np.float32),
        "image": crops["image"],
        "coords": np.asarray(r["coords"], np.float32),
        "mask_modal": modal,
        "mask_amodal": amodal,
        "source": np.array([[s["scene_id"], s["im_id"], s["gt_idx"]] for s in chosen], np.int64),
        "crop_box": crops["crop_box"].astype(np.float32),
        "norm_center": np.asarray(center, np.float64).reshape(3),
        "norm_scale": np.asarray(float(scale), np.float64),
        "fingerprint": np.array(fp),
    }


def _write_object(run: _Run, obj_id: int, arrays: dict, mesh) -> str | None:
    """Write the npz, then (mesh-less) the ply, then the contact sheet; returns the ply's sha256
    (None in mesh mode). In this order, and refs.json after: a run killed in between leaves an
    npz / ply whose fingerprint / hash disagrees with refs.json, which load_refs /
    load_carved_meshes reject."""
    cfg, out = run.cfg, run.out
    atomic_write_npz(refs_npz_path(out, obj_id), arrays)
    mesh_sha = None
    if cfg.mesh_less:
        ply_path = carved_mesh_path(out, obj_id)
        bop.write_ply(ply_path, mesh.vertices, mesh.faces)
        mesh_sha = _file_record(ply_path, {})["sha256"]
    if cfg.contact_sheet:
        save_png(contact_sheet_path(out, obj_id), reference_sheet(
            arrays["image"], arrays["coords"], arrays["mask_modal"], arrays["mask_amodal"],
            cfg.n_freqs, arrays["source"]))
    return mesh_sha


def _make_object(run: _Run, obj_id: int, samples, chosen, inputs, fp: str) -> dict:
    """Crop, (carve,) render and write the references of one object; returns its refs.json
    entry."""
    cfg, out = run.cfg, run.out
    sheet = contact_sheet_path(out, obj_id)
    crops = reference_inputs(chosen, cfg)
    mesh, bounds = _object_mesh(run, obj_id, chosen)
    renderer = _make_renderer({obj_id: mesh}, cfg)
    arrays = _reference_arrays(renderer, obj_id, chosen, crops, cfg.feat_size, fp)
    mesh_sha = _write_object(run, obj_id, arrays, mesh)
    return {
        "file": str(refs_npz_path(out, obj_id).relative_to(out)),
        "sheet": str(sheet.relative_to(out)) if cfg.contact_sheet else None,
        "mesh": str(carved_mesh_path(out, obj_id).relative_to(out)) if cfg.mesh_less else None,
        "mesh_sha256": mesh_sha,
        "carve_bounds_m": bounds.tolist() if bounds is not None else None,
        "fingerprint": fp, "config_hash": run.config_hash,
        "num_samples": len(samples),
        "source": arrays["source"].tolist(),
        "visib_fract": [float(s["visib_fract"]) for s in chosen],
        "inputs": inputs,
    }


def _build_references(cfg: RefsConfig, stack) -> dict:
    from tqdm import tqdm

    root, by_obj, obj_ids = _split_objects(cfg)
    out = default_out_dir(cfg)
    info_path = bop.models_info_path(root, None if cfg.mesh_less else (cfg.model_type or None))
    infos = bop.load_models_info(info_path) if _needs_models_info(cfg) else None

    # select first, so that an object with too few samples fails before anything is written
    size_cache: dict = {}
    chosen_of = {o: _choose(by_obj[o], o, cfg, size_cache) for o in obj_ids}

    _open_out(out, stack)
    config_hash = hashlib.sha256(json.dumps({"format": FORMAT_VERSION, **_result_config(cfg)},
                                            sort_keys=True).encode()).hexdigest()
    run = _Run(cfg, root, out, info_path, infos, config_hash)
    meta_path = out / "refs.json"
    meta, objects = _start_meta(run, meta_path)
    summary = {"out": out, "rendered": [], "skipped": []}
    bar = tqdm(obj_ids, desc="references", unit="obj", disable=not cfg.progress)
    for obj_id in bar:
        bar.set_postfix_str(f"obj {obj_id}")
        samples, chosen = by_obj[obj_id], chosen_of[obj_id]
        inputs = _object_inputs(run, obj_id, chosen)
        fp = _fingerprint(run, obj_id, samples, inputs)
        if _up_to_date(run, obj_id, objects.get(str(obj_id)), fp):
            summary["skipped"].append(obj_id)
            continue
        objects[str(obj_id)] = _make_object(run, obj_id, samples, chosen, inputs, fp)
        meta["objects"] = dict(sorted(objects.items(), key=lambda kv: int(kv[0])))
        atomic_write_json(meta_path, meta)
        summary["rendered"].append(obj_id)
    bar.close()
    meta["objects"] = dict(sorted(objects.items(), key=lambda kv: int(kv[0])))
    atomic_write_json(meta_path, meta)
    save_resolved(cfg, out, "config.yaml")
    return summary
