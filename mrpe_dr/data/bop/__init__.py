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

Modules
    This package re-exports every name listed below; the code lives in
    :mod:`~mrpe_dr.data.bop.models` (PLY, models_info.json), :mod:`~mrpe_dr.data.bop.symmetries`,
    :mod:`~mrpe_dr.data.bop.scenes` (scene_*.json, camera.json), :mod:`~mrpe_dr.data.bop.targets`,
    :mod:`~mrpe_dr.data.bop.images`, :mod:`~mrpe_dr.data.bop.results` (CSV),
    :mod:`~mrpe_dr.data.bop.detections`, :mod:`~mrpe_dr.data.bop.paths` (dataset layout),
    :mod:`~mrpe_dr.data.bop.index` (split index), :mod:`~mrpe_dr.data.bop.errors`
    (:class:`BopError`, field checks), :mod:`~mrpe_dr.data.bop.checks` (is it a rotation, a
    renderable mesh) and :mod:`~mrpe_dr.data.bop.files` (atomic writes, JSON).
"""

from __future__ import annotations

from .detections import load_detections, save_detections
from .errors import BopError
from .files import MM_PER_M, save_json  # noqa: F401  (not in __all__, importable as before)
from .images import load_depth, load_image, load_mask, save_depth, save_image, save_mask
from .index import load_split_index
from .models import (compute_model_info, load_model, load_models_info, read_ply, save_models_info,
                     write_models_dir, write_ply)
from .paths import (camera_path, depth_path, list_scenes, mask_path, mask_visib_path, model_path,
                    models_dir, models_info_path, rgb_path, scene_camera_path, scene_dir,
                    scene_gt_info_path, scene_gt_path, split_dir, test_targets_path)
from .results import RESULTS_HEADER, ResultsWriter, load_results_csv, save_results_csv
from .scenes import (load_camera_json, load_scene_camera, load_scene_gt, load_scene_gt_info,
                     save_camera_json, save_scene_camera, save_scene_gt, save_scene_gt_info)
from .symmetries import get_symmetry_transformations
from .targets import load_test_targets, save_test_targets

__all__ = [
    "BopError",
    # ply / models
    "read_ply", "write_ply", "compute_model_info", "load_models_info", "save_models_info",
    "get_symmetry_transformations", "load_model", "write_models_dir",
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
