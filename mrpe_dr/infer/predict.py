"""``python -m mrpe_dr.predict``: the 6D poses of the objects in one RGB image.

A thin front end of the estimator that ``python -m mrpe_dr.eval`` runs: one image, its camera
intrinsics, boxes with object ids, a checkpoint and the objects' BOP ``models/`` folder go in;
the poses come out as JSON, as BOP19 results CSV rows and as an overlay picture. No BOP dataset
is needed::

    python -m mrpe_dr.predict --image IMG.png --K cam.json --boxes boxes.json \\
        --checkpoint runs/demo/train/last.pt --models data/demo/models --out runs/predict

The poses are those of :class:`mrpe_dr.infer.estimator.PoseEstimator`, built with
:meth:`~mrpe_dr.infer.estimator.PoseEstimator.from_checkpoint` exactly as ``mrpe_dr.eval``'s model mode
builds it (``mrpe_dr/eval/model_run.py``), with the estimator settings (``method``, ``n_iters``,
``crop_scale``, ``variant``, PnP keys) read from eval's config (``configs/eval.yaml``) unless a
flag here sets them: the same box on the same image gives the same pose as ``mrpe_dr.eval``. The
references are the checkpoint's ``refs_dir`` (``--refs-dir`` overrides it).

Inputs (see ``--help``):

* ``--K``: a JSON file holding ``cam_K`` or ``K`` (9 row-major numbers or a 3x3 list), a bare
  3x3 / 9-number JSON list, a BOP ``camera.json`` (``fx, fy, cx, cy``) or a BOP
  ``scene_camera.json`` (the entry of the image's ``im_id``); or 9 numbers on the command line.
  A K that is not a camera matrix (not 3x3, not finite, ``fx`` or ``fy`` <= 0, last row not
  ``0 0 1``) is refused.
* ``--boxes``: a JSON list of ``{"obj_id", "bbox": [x, y, w, h], "score" (optional, 1)}``, a
  BOP/COCO detections file (read by :func:`mrpe_dr.data.bop.load_detections`, as ``mrpe_dr.eval
  --detections``; the entries of the image's ``scene_id`` / ``im_id``), or a BOP
  ``scene_gt_info.json`` (the ``bbox_visib`` of the image's entries, object ids from the
  ``scene_gt.json`` beside it); and/or ``--box OBJ_ID X Y W H`` (repeatable). A box that does not
  overlap the image, has no area or is more than ``MAX_BOX_SIZE`` times the image, and an object
  id unknown to the checkpoint or to ``models_info.json``, are refused.
* ``scene_id`` / ``im_id`` (for the CSV rows and for picking entries of BOP files) come from a
  BOP image path ``.../SSSSSS/rgb/IIIIII.png``, else ``--scene-id`` / ``--im-id`` (default 0).

Outputs in ``--out``: ``poses.json`` (one entry per box, in box order: ``obj_id, bbox, score,
R`` (3x3, row lists), ``t`` (mm), ``time_s`` (the image's estimation time divided by its number
of boxes); ``R``/``t`` are null with a ``skipped`` reason where the estimator gave no pose),
``results.csv`` (BOP19, one row per pose, ``time`` = the image's estimation time, as eval
writes it; :func:`mrpe_dr.data.bop.save_results_csv`) and ``overlay.png`` (the boxes in
yellow, each pose's rendered silhouette contour in red with its object id, drawn with
:mod:`mrpe_dr.viz` as eval's overlays). Errors are one line on stderr and exit status 2.

Without ``--checkpoint`` / ``--models`` the shipped model of the embedded procedural objects and
their models folder are used (:func:`default_checkpoint`, :func:`default_models`), where this
version carries one (:mod:`mrpe_dr.weights`).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import re
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from ..data import bop
from ..data.bop.errors import checked_number, checked_vector, required_field

__all__ = ["PredictError", "predict", "main", "load_intrinsics", "check_camera_matrix",
           "load_boxes", "check_boxes", "image_ids_from_path", "default_checkpoint",
           "default_models"]

DEFAULT_CHECKPOINT: str | None = None
"""A fixed default for ``--checkpoint`` (overrides the shipped model when set); None: the
shipped model (issue 29 item 1, :mod:`mrpe_dr.weights`) where this version carries one."""
DEFAULT_MODELS: str | None = None
"""A fixed default for ``--models``; None: the shipped model's objects' models folder."""


class PredictError(ValueError):
    """Bad input of ``predict``: the message names the file (or flag), the field and what was
    expected."""


def _shipped() -> tuple[str, str] | None:
    """``(checkpoint, models folder)`` of the shipped model (:mod:`mrpe_dr.weights`), written
    once into the cache (``~/.cache/mrpe_dr``) after its checks, or None when this version
    carries none. A damaged or refused shipped model is an error (ShippedModelError, a
    CheckpointError), not a silent fallback."""
    from .. import weights

    if not weights.has_shipped():
        return None
    ckpt, models = weights.materialize()
    return str(ckpt), str(models)


def default_checkpoint() -> str | None:
    """The checkpoint used without ``--checkpoint``: :data:`DEFAULT_CHECKPOINT` where set, else
    the shipped model (``mrpe_dr/weights/procedural9.pt``, see :mod:`mrpe_dr.weights`) as a
    checkpoint file in the cache, None when there is none."""
    if DEFAULT_CHECKPOINT:
        return DEFAULT_CHECKPOINT
    shipped = _shipped()
    return shipped[0] if shipped else None


def default_models() -> str | None:
    """The models folder used without ``--models``: :data:`DEFAULT_MODELS` where set, else,
    with a shipped model, the BOP ``models/`` folder of the embedded procedural objects
    (generated into the cache by :func:`mrpe_dr.weights.procedural_models_dir`, as the demo's
    synthesizer writes it); None without a shipped model."""
    if DEFAULT_MODELS:
        return DEFAULT_MODELS
    shipped = _shipped()
    return shipped[1] if shipped else None


# ----------------------------------------------------------------------------------------------
# inputs
# ----------------------------------------------------------------------------------------------

_BOP_IMAGE = re.compile(r"(\d{6})[/\\]+rgb[/\\]+(\d{6})\.[A-Za-z]+$")


def image_ids_from_path(path) -> tuple[int | None, int | None]:
    """``(scene_id, im_id)`` of a BOP image path ``.../SSSSSS/rgb/IIIIII.ext``, else
    ``(None, None)``."""
    m = _BOP_IMAGE.search(os.fspath(path))
    return (int(m.group(1)), int(m.group(2))) if m else (None, None)


def check_camera_matrix(K, src: str, field: str = "K") -> np.ndarray:
    """``K`` as a float64 (3, 3) pinhole camera matrix ``[[fx, s, cx], [0, fy, cy], [0, 0, 1]]``
    with ``fx, fy > 0``; :class:`PredictError` naming ``src`` and ``field`` otherwise."""
    expected = "a 3x3 camera matrix [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] (9 numbers, row-major)"
    try:
        arr = np.asarray(K, dtype=np.float64)
    except (TypeError, ValueError):
        raise PredictError(f"{src}: field '{field}': expected {expected}, got {K!r:.80}") from None
    if arr.size != 9 or arr.shape not in ((9,), (3, 3), (1, 9), (9, 1)):
        raise PredictError(f"{src}: field '{field}': expected {expected}, got shape "
                           f"{list(arr.shape)} ({arr.size} numbers)")
    arr = arr.reshape(3, 3)
    if not np.all(np.isfinite(arr)):
        raise PredictError(f"{src}: field '{field}': expected finite numbers, got {arr.tolist()}")
    if not (arr[0, 0] > 0 and arr[1, 1] > 0):
        raise PredictError(f"{src}: field '{field}': expected focal lengths fx = K[0][0] > 0 and "
                           f"fy = K[1][1] > 0, got fx = {arr[0, 0]:g}, fy = {arr[1, 1]:g}")
    if not np.allclose(arr[2], [0.0, 0.0, 1.0], rtol=0.0, atol=1e-9) or arr[1, 0] != 0:
        raise PredictError(f"{src}: field '{field}': expected {expected}: the last row must be "
                           f"0 0 1 and K[1][0] 0, got {arr.tolist()}")
    return arr


def _numbers(tokens: list[str], src: str) -> list[float]:
    vals = []
    for tok in tokens:
        for part in re.split(r"[,\s]+", tok.strip().strip("[]")):
            if not part:
                continue
            try:
                vals.append(float(part.strip("[]")))
            except ValueError:
                raise PredictError(f"{src}: expected a JSON file or 9 numbers (fx 0 cx 0 fy cy "
                                   f"0 0 1), got {part!r}") from None
    return vals


def load_intrinsics(spec, im_id: int | None = None) -> tuple[np.ndarray, str]:
    """``(K (3, 3), where it came from)`` from ``--K``'s value(s): a JSON file (module docstring)
    or 9 numbers (one string or nine)."""
    tokens = [spec] if isinstance(spec, (str, os.PathLike)) else [str(s) for s in spec]
    if len(tokens) == 1 and (os.path.exists(tokens[0]) or tokens[0].lower().endswith(".json")):
        return _load_intrinsics_file(tokens[0], im_id)
    src = "--K"
    return check_camera_matrix(_numbers(tokens, src), src, "K"), "command line (--K)"


def _only_im_id(entries: dict, im_id: int | None, what: str) -> int:
    """``im_id`` as given, else the one image of a per-image BOP file (``entries`` keyed by
    im_id); several images and no ``im_id``: an error that starts with ``what``."""
    if im_id is not None:
        return im_id
    if len(entries) != 1:
        raise PredictError(f"{what}: pass --im-id (or an image path .../rgb/IIIIII.png) to "
                           f"choose one")
    return next(iter(entries))


def _load_intrinsics_file(path: str, im_id: int | None) -> tuple[np.ndarray, str]:
    from ..data.bop.files import load_json

    content = load_json(path, object)
    if isinstance(content, list):
        return check_camera_matrix(content, path, "K"), path
    if not isinstance(content, dict):
        raise PredictError(f"{path}: expected a JSON object with 'cam_K' or 'K' (or a 3x3 list), "
                           f"got {type(content).__name__}")
    for key in ("cam_K", "K"):
        if key in content:
            return check_camera_matrix(content[key], path, key), path
    if "fx" in content:  # BOP camera.json
        return check_camera_matrix(bop.load_camera_json(path)["K"], path, "fx, fy, cx, cy"), path
    if content and all(isinstance(k, str) and k.isdigit() for k in content):  # scene_camera.json
        cams = bop.load_scene_camera(path)
        im_id = _only_im_id(cams, im_id, f"{path}: a scene_camera.json with {len(cams)} images")
        if im_id not in cams:
            raise PredictError(f"{path}: no entry for im_id {im_id} (it has im_ids "
                               f"{sorted(cams)[:10]}{' ...' if len(cams) > 10 else ''})")
        return check_camera_matrix(cams[im_id]["cam_K"], path, f"{im_id}.cam_K"), \
            f"{path} (im_id {im_id})"
    raise PredictError(f"{path}: expected a field 'cam_K' or 'K' (9 numbers or a 3x3 list), a BOP "
                       f"camera.json (fx, fy, cx, cy) or a BOP scene_camera.json; got the keys "
                       f"{sorted(content)[:8]}")


def _pick_image(entries: dict, path: str, scene_id, im_id, what: str) -> list:
    """The entries of one image of ``{(scene_id, im_id): [...]}`` read from a BOP file."""
    keys = sorted(entries)
    if scene_id is None or im_id is None:
        if len(keys) != 1:
            raise PredictError(f"{path}: {what} of {len(keys)} images: pass --scene-id and "
                               f"--im-id (or an image path .../SSSSSS/rgb/IIIIII.png) to choose "
                               f"one")
        return entries[keys[0]]
    lst = entries.get((scene_id, im_id))
    if not lst:
        raise PredictError(f"{path}: no {what} for scene_id {scene_id} im_id {im_id} (it has "
                           f"{len(keys)} image(s), e.g. {keys[:3]})")
    return lst


def load_boxes(path, scene_id: int | None = None, im_id: int | None = None) -> list[dict]:
    """The boxes of ``--boxes FILE`` -> ``[dict(obj_id, bbox [4 floats], score, where)]`` in file
    order (formats in the module docstring); ``where`` names the file and the entry."""
    from ..data.bop.files import load_json

    path = os.fspath(path)
    content = load_json(path, object)
    if isinstance(content, dict):
        if content and all(isinstance(k, str) and k.isdigit() for k in content):
            return _boxes_from_gt_info(path, scene_id, im_id)
        raise PredictError(f"{path}: expected a JSON list of boxes {{\"obj_id\", \"bbox\": "
                           f"[x, y, w, h]}}, a BOP detections list or a scene_gt_info.json; got "
                           f"an object with the keys {sorted(content)[:8]}")
    if not isinstance(content, list):
        raise PredictError(f"{path}: expected a JSON list of boxes, got {type(content).__name__}")
    if any(isinstance(e, dict) and ({"scene_id", "image_id", "category_id"} & set(e))
           for e in content):
        by_im: dict = {}
        for k, d in enumerate(bop.load_detections(path)):  # the reader of eval --detections
            by_im.setdefault((d["scene_id"], d["im_id"]), []).append(
                {"obj_id": d["obj_id"], "bbox": d["bbox"], "score": d["score"],
                 "where": f"{path}: detection {k}"})
        return _pick_image(by_im, path, scene_id, im_id, "detections")
    out = []
    for k, e in enumerate(content):
        where = f"box {k}"
        o = checked_number(required_field(e, "obj_id", path, where), path, where, "obj_id", integer=True)
        bb = checked_vector(required_field(e, "bbox", path, where), 4, path, where, "bbox", "x, y, width, height")
        score = checked_number(e["score"], path, where, "score") if "score" in e else 1.0
        out.append({"obj_id": o, "bbox": bb.tolist(), "score": score, "where": f"{path}: {where}"})
    return out


def _boxes_from_gt_info(path: str, scene_id, im_id) -> list[dict]:
    """The ``bbox_visib`` of one image of a scene_gt_info.json, object ids from its scene_gt.json
    (score: ``visib_fract``, as eval's ground-truth boxes); fully occluded instances (empty box)
    are left out with a note on stderr."""
    infos = bop.load_scene_gt_info(path)
    gt_path = os.path.join(os.path.dirname(path), "scene_gt.json")
    if not os.path.isfile(gt_path):
        raise PredictError(f"{path}: a scene_gt_info.json gives boxes without object ids; they "
                           f"are read from {gt_path}, which does not exist")
    gts = bop.load_scene_gt(gt_path)
    im_id = _only_im_id(infos, im_id, f"{path}: boxes of {len(infos)} images")
    if im_id not in infos or im_id not in gts:
        raise PredictError(f"{path}: no entry for im_id {im_id} (here or in {gt_path})")
    if len(infos[im_id]) != len(gts[im_id]):
        raise PredictError(f"{path}: im_id {im_id} has {len(infos[im_id])} entries but "
                           f"{gt_path} has {len(gts[im_id])}: expected one per instance")
    out = []
    for gi, (inf, g) in enumerate(zip(infos[im_id], gts[im_id])):
        bb = inf["bbox_visib"]
        if bb[2] <= 0 or bb[3] <= 0:
            print(f"predict: {path}: im_id {im_id} gt {gi} (obj_id {g['obj_id']}) is not visible "
                  f"(bbox_visib {bb}): no box", file=sys.stderr)
            continue
        out.append({"obj_id": int(g["obj_id"]), "bbox": [float(v) for v in bb],
                    "score": float(inf["visib_fract"]),
                    "where": f"{path}: im_id {im_id} gt {gi} field 'bbox_visib'"})
    return out


def check_boxes(boxes: list[dict], width: int, height: int, image: str) -> None:
    """Refuse a box that the estimator could not use (PredictError naming the box): no area,
    not overlapping the image, or more than ``MAX_BOX_SIZE`` times the image."""
    from .estimator import MAX_BOX_SIZE

    if not boxes:
        raise PredictError("no boxes: give --boxes FILE and/or --box OBJ_ID X Y W H")
    for b in boxes:
        x, y, w, h = (float(v) for v in b["bbox"])
        if not (w > 0 and h > 0):
            raise PredictError(f"{b['where']}: field 'bbox' [x, y, w, h]: expected a positive "
                               f"width and height, got {[x, y, w, h]}")
        if x >= width or y >= height or x + w <= 0 or y + h <= 0:
            raise PredictError(f"{b['where']}: field 'bbox' [x, y, w, h] = {[x, y, w, h]} lies "
                               f"outside the {width}x{height} image {image}: expected a box that "
                               f"overlaps it (x < {width}, y < {height}, x + w > 0, y + h > 0)")
        if max(w, h) > MAX_BOX_SIZE * max(width, height):
            raise PredictError(f"{b['where']}: field 'bbox' [x, y, w, h] = {[x, y, w, h]} is more "
                               f"than {MAX_BOX_SIZE:g} times the {width}x{height} image {image}")


def _check_objects(boxes: list[dict], ck: dict, models_info: dict, info_path: str) -> None:
    have_ck = sorted(int(o) for o in ck["obj_ids"])
    for b in boxes:
        o = int(b["obj_id"])
        if o not in have_ck:
            raise PredictError(f"{b['where']}: field 'obj_id': object {o} is not known to the "
                               f"checkpoint {ck['_path']} (it was trained on objects {have_ck})")
        if o not in models_info:
            raise PredictError(f"{b['where']}: field 'obj_id': object {o} has no model in "
                               f"{info_path} (it lists objects {sorted(models_info)})")


@contextlib.contextmanager
def _dataset_root(models: str):
    """A BOP dataset root whose ``models/`` is the folder ``models`` (the estimator loads the
    meshes of a dataset root): its parent when it is named ``models``, else a temporary folder
    holding a link named ``models`` to it."""
    models = os.path.abspath(models)
    if os.path.basename(models.rstrip(os.sep)) == "models":
        yield os.path.dirname(models.rstrip(os.sep))
        return
    with tempfile.TemporaryDirectory(prefix="mrpe_predict_") as tmp:
        os.symlink(models, os.path.join(tmp, "models"))
        yield tmp


# ----------------------------------------------------------------------------------------------
# estimation
# ----------------------------------------------------------------------------------------------

def _eval_config(config: str | None, overrides: dict):
    """eval's config (its default file, configs/eval.yaml where present) with the flags given
    here: the estimator settings of ``predict`` are ``mrpe_dr.eval``'s."""
    from ..config import load_config
    from ..eval.cli import default_config
    from ..eval.config import EvalConfig

    cfg = load_config(EvalConfig, config if config is not None else default_config())
    for k, v in overrides.items():
        if v is not None:
            setattr(cfg, k, v)
    return cfg


def build_estimator(checkpoint: str, models: str, obj_ids, cfg, refs_dir: str | None = None):
    """The :class:`~mrpe_dr.infer.estimator.PoseEstimator` of ``checkpoint`` for the objects
    ``obj_ids`` of the models folder, built as ``mrpe_dr.eval``'s model mode builds it."""
    from ..eval.config import estimator_kwargs
    from .estimator import PoseEstimator

    with _dataset_root(models) as root:
        return PoseEstimator.from_checkpoint(
            checkpoint, root, refs_dir=refs_dir or cfg.refs_dir or None,
            obj_ids=sorted({int(o) for o in obj_ids}), **estimator_kwargs(cfg))


def _required(checkpoint, models, K_spec) -> tuple[str, str]:
    """The checkpoint and models folder to use (the shipped defaults where there are some);
    a PredictError naming the flag for each missing input."""
    checkpoint = checkpoint or default_checkpoint()
    if not checkpoint:
        raise PredictError("--checkpoint: required (there is no shipped model yet): pass a "
                           "checkpoint written by `just train` or `just demo`, e.g. "
                           "runs/demo/train/last.pt")
    models = models or default_models()
    if not models:
        raise PredictError("--models: required: the BOP models/ folder of the objects "
                           "(obj_XXXXXX.ply + models_info.json), e.g. data/demo/models")
    if K_spec is None:
        raise PredictError("--K: required: a JSON file with 'cam_K' (or 'K'), or 9 numbers")
    return checkpoint, models


def boxes_from_args(box_args) -> list[dict]:
    """``--box OBJ_ID X Y W H`` arguments (lists of 5 strings) -> box dicts (score 1)."""
    boxes = []
    for k, b in enumerate(box_args or []):
        try:
            o, x, y, w, h = (float(v) for v in b)
        except ValueError:
            raise PredictError(f"--box {' '.join(b)}: expected OBJ_ID X Y W H (numbers)") from None
        if o != int(o):
            raise PredictError(f"--box {' '.join(b)}: field 'obj_id': expected an integer, "
                               f"got {o:g}")
        boxes.append({"obj_id": int(o), "bbox": [x, y, w, h], "score": 1.0,
                      "where": f"--box {k} ({' '.join(b)})"})
    return boxes


def _check_models(boxes: list[dict], checkpoint: str, models: str) -> None:
    """Every box's object is known to the checkpoint and has a model in ``models``."""
    from ..checkpoint import load_checkpoint

    info_path = os.path.join(models, "models_info.json")
    if not os.path.isfile(info_path):
        raise PredictError(f"--models {models}: expected a BOP models folder with "
                           f"models_info.json and obj_XXXXXX.ply; {info_path} does not exist")
    _check_objects(boxes, load_checkpoint(checkpoint), bop.load_models_info(info_path), info_path)


def _pose_entries(boxes: list[dict], results: list[dict], info: dict) -> list[dict]:
    """One ``poses.json`` entry per box: its pose (R, t in mm) or why there is none."""
    by_det = {r["det_index"]: r for r in results}
    n = max(int(info["n_objects"]), 1)
    why = ", ".join(sorted(info["skipped"])) or "no pose"
    poses = []
    for k, b in enumerate(boxes):
        r = by_det.get(k)
        e = {"box_index": k, "obj_id": int(b["obj_id"]), "bbox": [float(v) for v in b["bbox"]],
             "score": float(b["score"]), "time_s": info["time_s"] / n}
        if r is None:
            e.update(R=None, t=None, skipped=why)
        else:
            e.update(R=np.asarray(r["R"], np.float64).tolist(),
                     t=(np.asarray(r["t"], np.float64) * bop.MM_PER_M).tolist())
        poses.append(e)
    return poses


def predict(image: str, K_spec, boxes_file: str | None, box_args, checkpoint: str | None,
            models: str | None, out: str, refs_dir: str | None = None,
            scene_id: int | None = None, im_id: int | None = None, config: str | None = None,
            settings: dict | None = None, warmup: bool = True) -> dict:
    """Everything ``main`` does; returns the content of ``poses.json``."""
    checkpoint, models = _required(checkpoint, models, K_spec)
    # ---- the image and its ids, camera, boxes
    rgb = bop.load_image(image)  # BopError naming the file when missing or not decodable
    H, W = rgb.shape[:2]
    s_path, i_path = image_ids_from_path(image)
    scene_id = scene_id if scene_id is not None else s_path
    im_id = im_id if im_id is not None else i_path
    K, K_src = load_intrinsics(K_spec, im_id)
    boxes = (load_boxes(boxes_file, scene_id, im_id) if boxes_file else []) + boxes_from_args(box_args)
    check_boxes(boxes, W, H, image)
    _check_models(boxes, checkpoint, models)
    # ---- the estimator, as eval builds it
    cfg = _eval_config(config, settings or {})
    from .. import runs

    runs.check_device(cfg.device, error=PredictError)
    runs.check_variant(cfg.variant, error=PredictError)
    if cfg.threads:
        import torch

        torch.set_num_threads(cfg.threads)
    t_load = time.perf_counter()
    est = build_estimator(checkpoint, models, [b["obj_id"] for b in boxes], cfg, refs_dir)
    load_s = time.perf_counter() - t_load
    dets = [{"obj_id": b["obj_id"], "bbox": b["bbox"], "score": b["score"]} for b in boxes]
    if warmup:  # one untimed estimate (Dr.Jit kernels, torch set-up), as eval's warm-up
        est.estimate(rgb, K, dets[:1])
    results, info = est.estimate_with_info(rgb, K, dets)
    # ---- outputs
    out_dir = Path(out)
    out_dir.mkdir(parents=True, exist_ok=True)
    sid, iid = (scene_id if scene_id is not None else 0), (im_id if im_id is not None else 0)
    csv_path = out_dir / "results.csv"
    bop.save_results_csv(csv_path, [{"scene_id": sid, "im_id": iid, "obj_id": r["obj_id"],
                                     "score": r["score"], "R": r["R"], "t": r["t"],
                                     "time": info["time_s"]} for r in results])
    png_path = out_dir / "overlay.png"
    _overlay(rgb, K, boxes, results, est.renderer, png_path)
    doc = {"image": os.fspath(image), "image_size": [int(W), int(H)], "K": K.tolist(),
           "K_source": K_src, "scene_id": sid, "im_id": iid, "checkpoint": os.fspath(checkpoint),
           "models": os.fspath(models), "refs_dir": est.refs_dir, "method": cfg.method,
           "n_iters": cfg.n_iters, "crop_scale": cfg.crop_scale,
           "units": {"t": "mm", "time_s": "s"}, "time_s": info["time_s"],
           "timings_s": info["timings"], "model_load_s": load_s, "warmup": bool(warmup),
           "poses": _pose_entries(boxes, results, info), "results_csv": os.fspath(csv_path),
           "overlay": os.fspath(png_path)}
    from ..fsio import atomic_write_text

    atomic_write_text(out_dir / "poses.json", _dumps(doc))
    return doc


def _dumps(doc: dict) -> str:
    """Indented JSON with every list of numbers on one line (a row of R, t, a box); only the
    lists that the indentation spread over lines are joined (a string holds no raw newline)."""
    def join(m):
        if "\n" not in m.group(0):
            return m.group(0)
        return "[" + ", ".join(v.strip() for v in m.group(0)[1:-1].split(",") if v.strip()) + "]"
    return re.sub(r"\[[-+0-9.eE,\s]*\]", join, json.dumps(doc, indent=1)) + "\n"


def _overlay(rgb, K, boxes, results, renderer, path) -> None:
    """The boxes (yellow) and each pose's silhouette contour (red) with its object id, drawn as
    eval's overlays (:mod:`mrpe_dr.viz`, the renderer of the estimator, the image K)."""
    import cv2

    from .. import viz
    from ..data.validate import nearest_rotation

    img = rgb.copy()
    H, W = img.shape[:2]
    for b in boxes:
        x, y, w, h = (int(round(float(v))) for v in b["bbox"])
        cv2.rectangle(img, (x, y), (x + w - 1, y + h - 1), (255, 225, 25), 1)
    if results:
        r = renderer.render([int(e["obj_id"]) for e in results],
                            np.stack([nearest_rotation(e["R"]) for e in results]),
                            np.stack([np.asarray(e["t"], np.float64) for e in results]), K, H, W)
        masks = r["mask"][:, 0].cpu().numpy() > 0.5
        for m in masks:
            viz.draw_mask_contour(img, m, (255, 0, 0), 1)
        for e, m in zip(results, masks):
            if m.any():
                ys, xs = np.nonzero(m)
                org = (int(xs.max()) - 8, min(H - 3, int(ys.max()) + 11))
            else:  # the pose projects outside the picture: label the box
                x, y = (int(v) for v in e["bbox"][:2])
                org = (max(0, x), max(10, y - 2))
            viz.put_label(img, str(int(e["obj_id"])), org=org, color=(255, 60, 60), scale=0.4)
    viz.save_png(path, img)


# ----------------------------------------------------------------------------------------------
# command line
# ----------------------------------------------------------------------------------------------

EPILOG = """\
outputs (in --out):
  poses.json    one entry per box, in box order: obj_id, bbox, score, R (3x3 rows), t (mm,
                x_cam = R x_obj + t), time_s (the image's estimation time / number of boxes);
                R and t are null, with 'skipped', where the estimator found no pose
  results.csv   BOP19 results (scene_id,im_id,obj_id,score,R,t,time), one row per pose
  overlay.png   the boxes in yellow, each pose's silhouette contour in red with its object id

The estimator and its settings are those of `python -m mrpe_dr.eval` (read from its config,
configs/eval.yaml); the same box on the same image gives the same pose. Exit status: 0 done,
2 bad input (one line on stderr naming the file and field), 130 interrupted.

example (an image the demo writes; `just demo` first):
  python -m mrpe_dr.predict --image data/demo/test/000001/rgb/000000.png \\
      --K data/demo/test/000001/scene_camera.json \\
      --boxes data/demo/test/000001/scene_gt_info.json \\
      --checkpoint runs/demo/train/last.pt --models data/demo/models --out runs/predict
"""


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m mrpe_dr.predict",
        description="6D poses (MRPE) of the objects in one RGB image, from its camera intrinsics "
                    "and boxes with object ids; writes poses.json, a BOP results CSV and an "
                    "overlay picture.",
        epilog=EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--image", required=True, metavar="IMG",
                   help="the RGB image (PNG or JPEG; grey images are read as RGB). A BOP path "
                        ".../SSSSSS/rgb/IIIIII.png also gives scene_id and im_id")
    p.add_argument("--K", nargs="+", metavar="K",
                   help="camera intrinsics: a JSON file with 'cam_K' or 'K' (9 row-major numbers "
                        "or a 3x3 list), a 3x3 JSON list, a BOP camera.json (fx, fy, cx, cy) or "
                        "a BOP scene_camera.json (the image's im_id entry); or 9 numbers "
                        "'fx 0 cx 0 fy cy 0 0 1' (spaces or commas). Required")
    p.add_argument("--boxes", metavar="FILE",
                   help="boxes: a JSON list of {\"obj_id\": int, \"bbox\": [x, y, w, h] "
                        "(pixels, top-left corner + size), \"score\": optional}, a BOP/COCO "
                        "detections file as `mrpe_dr.eval --detections` reads (the entries of "
                        "this image's scene_id/im_id), or a BOP scene_gt_info.json (bbox_visib, "
                        "object ids from scene_gt.json beside it)")
    p.add_argument("--box", nargs=5, action="append", metavar=("OBJ_ID", "X", "Y", "W", "H"),
                   help="one box on the command line (repeatable; added after --boxes')")
    p.add_argument("--checkpoint", metavar="CKPT",
                   help="the model: a checkpoint of `just train` / `just demo` (e.g. "
                        "runs/demo/train/last.pt); required for now (a shipped default model "
                        "will come)")
    p.add_argument("--models", metavar="DIR",
                   help="the objects' BOP models folder: obj_XXXXXX.ply (mm) and "
                        "models_info.json, e.g. data/demo/models; required")
    p.add_argument("--refs-dir", dest="refs_dir", metavar="DIR",
                   help="the offline references (default: the refs_dir the checkpoint names)")
    p.add_argument("--out", default="runs/predict", metavar="DIR",
                   help="output folder for poses.json, results.csv, overlay.png "
                        "(default: runs/predict)")
    p.add_argument("--scene-id", dest="scene_id", type=int, metavar="N",
                   help="scene_id of the CSV rows and of the entries picked from BOP files "
                        "(default: from a BOP image path, else 0)")
    p.add_argument("--im-id", dest="im_id", type=int, metavar="N",
                   help="im_id, likewise (default: from a BOP image path, else 0)")
    p.add_argument("--method", choices=("mrpe", "pnp"),
                   help="mrpe (default, as eval) or the PnP baseline")
    p.add_argument("--n-iters", dest="n_iters", type=int, metavar="N",
                   help="single-reference refinement iterations (default: eval's, 4)")
    p.add_argument("--crop-scale", dest="crop_scale", type=float, metavar="S",
                   help="zoom-in crop side relative to max(w, h) of the box (default: eval's, 1.5)")
    p.add_argument("--device", help="torch device of the network: cpu (default), cuda, cuda:N")
    p.add_argument("--threads", type=int, metavar="N",
                   help="torch threads for the network (default: torch's)")
    p.add_argument("--no-warmup", dest="warmup", action="store_false",
                   help="skip the untimed warm-up estimate (faster in all, but the reported "
                        "time then includes one-time compilation)")
    p.add_argument("--config", metavar="FILE",
                   help="eval config whose estimator settings are used (default: eval's, "
                        "configs/eval.yaml)")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    from ..checkpoint import CheckpointError
    from ..config import ConfigError
    from ..eval.config import EvalError

    try:
        from ..refs.store import RefsError
    except ImportError:  # pragma: no cover
        RefsError = PredictError  # noqa: N806
    for k in ("n_iters", "threads"):
        v = getattr(args, k)
        if v is not None and v < 0:
            print(f"error: --{k.replace('_', '-')}: expected a number >= 0, got {v}",
                  file=sys.stderr)
            return 2
    if args.crop_scale is not None and not args.crop_scale >= 1.0:
        print(f"error: --crop-scale: expected a number >= 1, got {args.crop_scale}",
              file=sys.stderr)
        return 2
    settings = {k: getattr(args, k) for k in ("method", "n_iters", "crop_scale", "device",
                                                "threads")}
    try:
        doc = predict(args.image, args.K, args.boxes, args.box, args.checkpoint, args.models,
                      args.out, refs_dir=args.refs_dir, scene_id=args.scene_id, im_id=args.im_id,
                      config=args.config, settings=settings, warmup=args.warmup)
    except (PredictError, bop.BopError, CheckpointError, ConfigError, EvalError, RefsError,
            OSError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("predict: interrupted", file=sys.stderr)
        return 130
    for e in doc["poses"]:
        if e["t"] is None:
            print(f"box {e['box_index']} obj {e['obj_id']}: no pose ({e['skipped']})")
        else:
            t = ", ".join(f"{v:.1f}" for v in e["t"])
            print(f"box {e['box_index']} obj {e['obj_id']}: t = [{t}] mm")
    print(f"{len(doc['poses'])} box(es) in {1000 * doc['time_s']:.0f} ms (model loaded in "
          f"{doc['model_load_s']:.1f} s); wrote {Path(args.out) / 'poses.json'}, "
          f"{doc['results_csv']}, {doc['overlay']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
