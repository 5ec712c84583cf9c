"""``python -m mrpe_dr.eval``: pose estimation on a BOP test split, BOP results CSV, metrics, report.

Two modes of one command (see ``--help``):

* **model mode** (``checkpoint=...``): runs :class:`mrpe_dr.infer.estimator.PoseEstimator` (MRPE, or
  the PnP baseline with ``method=pnp``) on every image of ``test_targets_bop19.json`` and scores
  the poses;
* **results mode** (``results=FILE.csv``): scores an existing BOP19 results CSV of any method,
  without a model.

Outputs in ``out``:

* ``results.csv``: BOP19 results (``scene_id,im_id,obj_id,score,R,t,time``); ``time`` is the
  wall time of the pose estimation of the whole image (crops, network, renders, PnP; not the
  image loading and not the detector), the same for every row of an image. In results mode, the
  valid rows of the input file.
* ``metrics.json``: ``add_s_0.02d, add_s_0.05d, add_s_0.1d, add_s_auc, ar_vsd (null without
  depth or with vsd=false), ar_mssd, ar_mspd, ar, num_targets, num_estimates`` (fractions in
  [0, 1]; :func:`mrpe_dr.metrics.scores.evaluate_split`), ``per_object`` (the same per object id),
  ``time_per_image_s`` (mean over images), ``time_per_object_s`` (total time / estimated objects),
  ``timings`` (per stage: the median over images of stage time / objects of the image, ms),
  ``timings_per_image_ms`` (per stage: mean ms per image), ``timings_per_object_id`` (median ms
  per object instance, per object id), ``boxes`` (``gt``, ``gt+jitter`` or
  ``detections:FILE``), ``method``, ``skipped`` (``{reason: count}``), ``stages`` (ADD(-S) recall
  at 0.1 d of the medoid pose P_m and after each single-reference iteration: ``medoid, iter_1,
  ...``; for the PnP baseline ``pnp``; empty in results mode), ``pose_errors`` (where the poses
  are wrong, :mod:`mrpe_dr.metrics.breakdown`: medians of the symmetry-aware rotation error,
  the lateral offset and the depth ratio of the matched estimates, ``all``, ``per_object`` and
  per stage) and ``notes``.
* ``report.md``: the same as readable tables, which boxes were used, the skipped items, notes.
* ``config.yaml``: the resolved config; ``run.json``: the identity of the run (the checkpoint's
  content hash, the digest of the dataset's annotations, the detections file's and the
  references' hashes, the settings that change the estimates; :mod:`mrpe_dr.runs`): a resumed
  run must match it, else it is refused with the key that differs. ``.run.lock`` keeps a second
  eval out of the folder while one runs, and a folder holding another command's outputs (a
  training run's ``last.pt``) is refused.
* ``overlays/SSSSSS_IIIIII.png`` for ``n_overlays`` images (evenly spread over the target
  images): the ground truth's amodal silhouette contour in green and the estimates' in red
  (rendered with the image K at full size by :class:`mrpe_dr.render.FeatureRenderer`), object ids
  written next to them; ``overlays.png``: a contact sheet of them.
* model mode only: ``stages/medoid.csv``, ``stages/iter_K.csv`` (BOP CSVs of the intermediate
  poses, scored for ``stages``) and ``progress.jsonl`` (one line per finished image: its time,
  stage timings, counts).

Boxes: with ``detections=FILE`` (BOP/COCO json), the detections of each target image whose object
is a target of that image, the ``det_per_target`` best by score per object (-1: the target's
``inst_count``; 0: all). Without it, the ground-truth ``bbox_visib`` (scene_gt_info.json) of the
target instances (per target object, the ``inst_count`` instances with the largest
``visib_fract``, as BOP selects the valid GTs), score = ``visib_fract``, optionally jittered:
with ``bbox_jitter = j`` the centre moves by ``U(-j, j) * (w, h)`` and w, h are scaled by
``1 + U(-j, j)`` each, from a generator seeded with ``(seed, scene_id, im_id)`` (so a resumed run
sees the same boxes).

Robustness: a detection of an object the checkpoint or the models do not know is skipped and
counted (``unknown_object``), and so is a box that misses the image or is absurdly large
(``bbox_outside_image``); an image without detections or targets is fine (noted); an unreadable
(empty, undecodable) RGB image is skipped and counted (``image_unreadable``) on every run; a GT
instance of a non-target object without a model is counted (``gt_without_model``); a checkpoint
that was not trained on the evaluated objects is refused
(:class:`mrpe_dr.checkpoint.CheckpointError`). Results mode: malformed CSV rows are skipped,
counted and listed; rotations are scored as they are when they are rotations up to float noise
(as bop_toolkit; the official GT is orthonormal to ~1e-2), rows whose R is not a rotation at all
(det <= 0, max ``|R R^T - I|`` > 0.1) are counted (``invalid_rotation``) with the reason; a file
that is empty, binary or has no parseable row is an error. Every RGB and depth image must have
the camera's size (:mod:`mrpe_dr.data.validate`). Results are written image by
image (append + fsync): an interrupted run keeps every finished image, and a rerun with the same
``out`` (``resume: true``) skips the images listed in ``progress.jsonl`` (rows of an image that
was being written when the run died are dropped and recomputed) when its identity
(``run.json``) matches. Errors are one line on stderr (exit 2), Ctrl-C too (exit 130).

VSD (``vsd: true``) needs the split's ``depth/`` images; it renders the model's depth for every
pre-selected estimate and every GT (slow on large splits). Without depth it is skipped with a
note and ``ar`` is the mean of ``ar_mssd`` and ``ar_mspd``.
"""
from __future__ import annotations

import mrpe_dr  # noqa: F401  (selects a usable libLLVM before Dr.Jit is imported)

from .config import DESCRIPTION, METRIC_KEYS, MM, EvalConfig, EvalError
from .data import gt_boxes, load_split, metric_models, select_detections
from .runner import run
from .cli import main

__all__ = ["EvalConfig", "EvalError", "run", "main", "gt_boxes", "select_detections",
           "load_split", "metric_models"]
