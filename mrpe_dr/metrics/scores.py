"""Scores of one BOP test split: BOP19 average recalls and the classic ADD(-S).

The procedure is bop_toolkit's ``eval_bop19_pose.py`` -> ``eval_calc_errors.py`` ->
``eval_calc_scores.py`` (``score.calc_localization_scores``), for the 6D *localization* task,
with ``n_top = -1`` and ``visib_gt_min = -1`` (the BOP19 settings). Steps 1-3 (pre-selection,
errors, normalization) are :mod:`mrpe_dr.metrics.errors`; this module does the rest:

4. **Valid GT instances** (the targets): in each image, for each target object, the
   ``inst_count`` GT instances with the largest ``visib_fract`` (ties: GT order; a GT without
   ``visib_fract`` counts as fully visible). With ``visib_gt_min >= 0`` instead: every GT of a
   target object with ``visib_fract >= visib_gt_min`` (older BOP protocol).
5. **Matching** per (image, object) and per threshold (:func:`mrpe_dr.metrics.matching.match_poses`):
   estimates by decreasing score, each takes the unmatched valid GT with the lowest error below
   the threshold (strict ``<``).
6. **Recall** = matched valid GTs / valid GTs over the whole split (BOP's ``recall``; targets
   without an estimate count as misses). Per object the same ratio restricted to the object.

BOP19 scores: ``AR_VSD`` = mean recall over ``tau in {0.05, ..., 0.5}`` (fractions of the
diameter, ``delta`` = 15 mm, step cost) x correctness threshold ``theta in {0.05, ..., 0.5}``;
``AR_MSSD`` = mean over ``theta * diameter``, ``theta in {0.05, ..., 0.5}``; ``AR_MSPD`` = mean
over ``{5, 10, ..., 50} px`` at a 640 px wide image; ``AR`` = mean of the three (of MSSD and MSPD
when no depth/renderer is available for VSD; ``ar_vsd`` is then None and ``notes`` says why).

Classic ADD(-S) on the same targets and pre-selection: the error is ADI for objects with
``symmetric`` True, ADD otherwise (bop_toolkit error type ``'ad'``, with its ``inf`` shortcut).
``add_s_{k}d`` is BOP's recall with the correctness threshold ``k * diameter`` (matching per
threshold, as BOP does for any error). ``add_s_auc`` is the YCB-Video AUC of PoseCNN, see
:func:`auc_posecnn`, computed on one error per target: the error of the estimate matched to it
with an unbounded threshold (greedy by score, nearest GT instance; ``inf`` when no estimate is
matched). With one instance per target (YCB-V) the per-target errors thresholded at ``k d`` give
exactly ``add_s_{k}d``; with several instances BOP's per-threshold matching can only be higher.

Units: mm (poses, points, diameters, depth); px for MSPD.
"""

from __future__ import annotations

from typing import Callable, Mapping, Sequence

import numpy as np

from .errors import (BOP19_VSD_TAUS, calc_errors, has_depth, image_gts, normalize_errors,
                     target_key, visib_fract)
from .matching import match_poses, preselect_estimates

__all__ = [
    "BOP19_VSD_TAUS",
    "BOP19_VSD_CORRECT_THS",
    "BOP19_MSSD_THS",
    "BOP19_MSPD_THS",
    "ADD_S_THS",
    "auc_posecnn",
    "gt_valid_mask",
    "localization_recall",
    "add_s_recall",
    "evaluate_split",
]

# The BOP19 values, written as bop_toolkit builds them (``list(np.arange(0.05, 0.51, 0.05))``).
BOP19_VSD_CORRECT_THS = [float(x) for x in np.arange(0.05, 0.51, 0.05)]
BOP19_MSSD_THS = [float(x) for x in np.arange(0.05, 0.51, 0.05)]
BOP19_MSPD_THS = [float(x) for x in np.arange(5, 51, 5)]
ADD_S_THS = (0.02, 0.05, 0.1)


# --------------------------------------------------------------------------------------------
# AUC of the ADD(-S) accuracy-threshold curve (PoseCNN / YCB-Video toolbox).
# --------------------------------------------------------------------------------------------
def auc_posecnn(errors, max_error: float = 100.0) -> float:
    """Area under the accuracy-vs-threshold curve of ADD(-S) up to ``max_error``, normalized.

    The YCB-Video toolbox's definition (``evaluate_poses_keyframe.m`` / ``VOCap``; GDR-Net's
    ``compute_auc_posecnn``), with errors in the unit of ``max_error`` (here mm: 100 mm = 0.1 m):

    1. errors ``> max_error`` (and ``inf``: targets without a match) become ``inf``; sort; the
       accuracy of the i-th sorted error (1-based) is ``i / n`` with ``n`` = *all* errors;
    2. keep the finite ones ``d_1 <= ... <= d_m`` with accuracies ``a_i``; ``x = [0, d_1..d_m,
       max_error]``, ``y = [0, a_1..a_m, a_m]`` (``y`` made non-decreasing);
    3. ``AUC = sum_{j: x_j != x_{j-1}} (x_j - x_{j-1}) * y_j / max_error``.

    Step 3 is the toolbox's rectangle rule with the value at the *right* end of each interval
    (VOC-style), not a trapezoid: on ``(d_{i-1}, d_i]`` it counts ``a_i``, so it slightly exceeds
    the exact area of the step curve (e.g. errors [10, 20] mm of 4 targets -> 0.475, exact area
    0.425). We keep it because it is the number the YCB-V literature reports. All errors 0 -> 1;
    no finite error <= ``max_error`` -> 0 (the toolbox's NaN for an empty set becomes 0 here:
    every target failed).
    """
    d = np.sort(np.asarray(errors, dtype=np.float64).ravel())
    n = d.shape[0]
    if n == 0:
        return 0.0
    d[d > max_error] = np.inf
    accuracy = np.cumsum(np.ones(n)) / n
    keep = np.isfinite(d)
    if not keep.any():
        return 0.0
    d = d[keep]
    accuracy = accuracy[keep]
    mrec = np.concatenate(([0.0], d, [max_error]))
    mpre = np.concatenate(([0.0], accuracy, [accuracy[-1]]))
    mpre = np.maximum.accumulate(mpre)
    ids = np.where(mrec[1:] != mrec[:-1])[0] + 1
    return float(((mrec[ids] - mrec[ids - 1]) * mpre[ids]).sum() / max_error)


# --------------------------------------------------------------------------------------------
# Valid GT instances (the targets).
# --------------------------------------------------------------------------------------------
def _targets_by_image(targets: Sequence[Mapping]) -> dict[tuple[int, int], dict[int, Mapping]]:
    out: dict[tuple[int, int], dict[int, Mapping]] = {}
    for t in targets:
        s, i, o = target_key(t)
        if int(t["inst_count"]) < 0:
            raise ValueError(f"target {(s, i, o)}: negative inst_count")
        out.setdefault((s, i), {})[o] = t
    return out


def gt_valid_mask(im_gts: Sequence[Mapping], im_targets: Mapping[int, Mapping], visib_gt_min=-1):
    """Which GT instances of one image are targets (bop_toolkit ``eval_calc_scores``).

    ``visib_gt_min < 0`` (BOP19): per target object, its ``inst_count`` instances with the largest
    ``visib_fract`` (stable order on ties; missing ``visib_fract`` = 1). Else: instances of a
    target object with ``visib_fract >= visib_gt_min``.
    """
    valid = [False] * len(im_gts)
    if visib_gt_min >= 0:
        for gt_id, gt in enumerate(im_gts):
            valid[gt_id] = int(gt["obj_id"]) in im_targets and visib_fract(gt) >= visib_gt_min
        return valid
    order = sorted(range(len(im_gts)), key=lambda g: visib_fract(im_gts[g]), reverse=True)
    to_add = {o: int(t["inst_count"]) for o, t in im_targets.items()}
    for gt_id in order:
        o = int(im_gts[gt_id]["obj_id"])
        if to_add.get(o, 0) > 0:
            valid[gt_id] = True
            to_add[o] -= 1
    return valid


# --------------------------------------------------------------------------------------------
# Matching and recall (eval_calc_scores.py, score.calc_localization_scores).
# --------------------------------------------------------------------------------------------
def _valid_masks(targets, gts, visib_gt_min):
    by_im = _targets_by_image(targets)
    return {im: gt_valid_mask(image_gts(gts, *im), tg, visib_gt_min) for im, tg in by_im.items()}


def _element(errs: Mapping, idx: int | None):
    """Keep only error element ``idx`` (VSD: one tau)."""
    if idx is None:
        return errs
    return {
        k: [{**e, "errors": {g: [v[idx]] for g, v in e["errors"].items()}} for e in lst]
        for k, lst in errs.items()
    }


def _match_all(errs: Mapping, valid: Mapping, error_ths, n_top: int):
    """Per target image, the matches of every GT: ``{(scene, im): [match or None per gt_id]}``."""
    out: dict[tuple, list] = {}
    for (s, i), mask in valid.items():
        out[(s, i)] = [None] * len(mask)
    for (s, i, o), lst in errs.items():
        if not lst:
            continue
        for m in match_poses(lst, error_ths, n_top, valid[(s, i)]):
            out[(s, i)][m["gt_id"]] = m
    return out


def _recall_from_matches(matched, valid, gts, n_top: int):
    """BOP recall: tp / targets, overall and per object (targets = valid GTs, capped at n_top per
    image and object when n_top > 0)."""
    tars: dict[int, int] = {}
    tps: dict[int, int] = {}
    for (s, i), mask in valid.items():
        im_gts = gts[(s, i)]
        count: dict[int, int] = {}
        for gt_id, ok in enumerate(mask):
            if not ok:
                continue
            o = int(im_gts[gt_id]["obj_id"])
            count[o] = count.get(o, 0) + 1
            tps.setdefault(o, 0)
            if matched[(s, i)][gt_id] is not None:
                tps[o] += 1
        for o, c in count.items():
            tars[o] = tars.get(o, 0) + (min(n_top, c) if n_top > 0 else c)
    n_tar = sum(tars.values())
    n_tp = sum(tps.values())
    return {
        "recall": n_tp / n_tar if n_tar else 0.0,
        "obj_recalls": {o: (tps.get(o, 0) / c if c else 0.0) for o, c in tars.items()},
        "targets_count": n_tar,
        "tp_count": n_tp,
        "obj_targets": dict(tars),
    }


def localization_recall(
    errs: Mapping,
    targets: Sequence[Mapping],
    gts: Mapping,
    error_ths,
    *,
    n_top: int = -1,
    visib_gt_min: float = -1,
) -> dict:
    """BOP localization recall of *normalized* errors (see :func:`normalize_errors`) at one
    correctness threshold (``error_ths``: one value per error element).

    Returns ``{'recall', 'obj_recalls': {obj_id: r}, 'targets_count', 'tp_count', 'obj_targets'}``.
    """
    valid = _valid_masks(targets, gts, visib_gt_min)
    matched = _match_all(errs, valid, list(np.atleast_1d(error_ths)), n_top)
    return _recall_from_matches(matched, valid, gts, n_top)


# --------------------------------------------------------------------------------------------
# Classic ADD(-S).
# --------------------------------------------------------------------------------------------
def _th_key(th: float) -> str:
    return f"add_s_{th:g}d"


def add_s_recall(
    targets: Sequence[Mapping],
    gts: Mapping,
    estimates: Sequence[Mapping],
    models: Mapping,
    *,
    thresholds: Sequence[float] = ADD_S_THS,
    auc_max_mm: float = 100.0,
    n_top: int = -1,
    visib_gt_min: float = -1,
    errs: Mapping | None = None,
) -> dict:
    """ADD(-S) recalls and the YCB-V AUC of one estimate set (e.g. the medoid poses of a stage).

    The error is ADI for models with ``symmetric`` True, ADD otherwise (mm, ``inf`` when
    ``||t_e - t_g|| >= diameter``). Returns::

        {'add_s_0.02d': r, 'add_s_0.05d': r, 'add_s_0.1d': r,   # BOP recall at k * diameter
         'add_s_auc': a,                                        # auc_posecnn, max auc_max_mm
         'num_targets': n, 'num_estimates': m,                  # valid GTs, pre-selected ests
         'per_object': {obj_id: {same keys}},
         'per_target': [{'scene_id', 'im_id', 'obj_id', 'gt_id', 'est_id' (-1: none),
                         'error' (mm, inf: none), 'diameter'}, ...]}

    ``per_target`` holds the error of the estimate matched to each valid GT with an unbounded
    threshold (greedy by score, nearest GT). ``errs`` may pass precomputed
    ``calc_errors('ad', ...)`` output.
    """
    if errs is None:
        errs = calc_errors("ad", targets, gts, estimates, models, n_top=n_top)
    valid = _valid_masks(targets, gts, visib_gt_min)
    errs_norm = normalize_errors(errs, "ad", models)
    num_est_obj: dict[int, int] = {}
    for (s, i, o), lst in errs.items():
        num_est_obj[o] = num_est_obj.get(o, 0) + len(lst)

    res_th = {}
    for th in thresholds:
        matched = _match_all(errs_norm, valid, [th], n_top)
        res_th[th] = _recall_from_matches(matched, valid, gts, n_top)

    matched_inf = _match_all(errs, valid, [np.inf], n_top)
    per_target = []
    for (s, i), mask in valid.items():
        im_gts = gts[(s, i)]
        for gt_id, ok in enumerate(mask):
            if not ok:
                continue
            o = int(im_gts[gt_id]["obj_id"])
            m = matched_inf[(s, i)][gt_id]
            per_target.append(
                {"scene_id": s, "im_id": i, "obj_id": o, "gt_id": gt_id,
                 "est_id": -1 if m is None else int(m["est_id"]),
                 "error": np.inf if m is None else float(m["error"][0]),
                 "diameter": float(models[o]["diameter"])}
            )  # fmt: skip

    out = {_th_key(th): float(r["recall"]) for th, r in res_th.items()}
    out["add_s_auc"] = auc_posecnn([p["error"] for p in per_target], auc_max_mm)
    out["num_targets"] = len(per_target)
    out["num_estimates"] = int(sum(num_est_obj.values()))
    per_object = {}
    for o in sorted({target_key(t)[2] for t in targets}):
        d = {_th_key(th): float(r["obj_recalls"].get(o, 0.0)) for th, r in res_th.items()}
        errs_o = [p["error"] for p in per_target if p["obj_id"] == o]
        d["add_s_auc"] = auc_posecnn(errs_o, auc_max_mm)
        d["num_targets"] = len(errs_o)
        d["num_estimates"] = num_est_obj.get(o, 0)
        per_object[o] = d
    out["per_object"] = per_object
    out["per_target"] = per_target
    return out


# --------------------------------------------------------------------------------------------
# The end-to-end scorer.
# --------------------------------------------------------------------------------------------
def _vsd_unavailable_reason(targets, preselected, cameras, render_depth) -> str | None:
    if render_depth is None:
        return "VSD not computed: no render_depth callable given; ar is the mean of ar_mssd and ar_mspd"
    missing = sorted(
        {(s, i) for (s, i, o), ests in preselected.items() if ests and not has_depth(cameras, s, i)}
    )
    if missing:
        return (
            f"VSD not computed: {len(missing)} image(s) with estimates lack a depth image "
            f"(first: scene {missing[0][0]}, im {missing[0][1]}); ar is the mean of ar_mssd and ar_mspd"
        )
    return None


def _recalls_at(errs_norm: Mapping, ths: Sequence[float], valid, gts, n_top: int) -> list[dict]:
    """:func:`_recall_from_matches` of normalized errors at each threshold of ``ths`` (one
    matching per threshold)."""
    return [
        _recall_from_matches(_match_all(errs_norm, valid, [th], n_top), valid, gts, n_top)
        for th in ths
    ]


def _mean_recalls(rs: Sequence[dict], obj_ids: Sequence[int]) -> tuple[float, dict[int, float]]:
    """Mean recall over thresholds: overall (0 without thresholds) and ``{obj_id: mean}``."""
    overall = float(np.mean([r["recall"] for r in rs])) if rs else 0.0
    per_obj = {o: float(np.mean([r["obj_recalls"].get(o, 0.0) for r in rs])) for o in obj_ids}
    return overall, per_obj


def _ar_of(v: float | None, s: float, p: float) -> float:
    """AR = mean of AR_VSD, AR_MSSD, AR_MSPD; of the last two when ``v`` (VSD) is None."""
    return float(np.mean([s, p])) if v is None else float(np.mean([v, s, p]))


def _split_summary(add_s: dict, add_s_ths, rs_mssd, rs_mspd, rs_vsd, obj_ids, notes, n_input):
    """The :func:`evaluate_split` dict from the :func:`add_s_recall` result and the BOP19 recall
    dicts: ``rs_mssd`` / ``rs_mspd`` one per threshold, ``rs_vsd`` (n_tau, n_th) or None."""
    ar_mssd, ar_mssd_obj = _mean_recalls(rs_mssd, obj_ids)
    ar_mspd, ar_mspd_obj = _mean_recalls(rs_mspd, obj_ids)
    if rs_vsd is None:
        ar_vsd, ar_vsd_obj, vsd_table = None, {o: None for o in obj_ids}, None
    else:
        ar_vsd, ar_vsd_obj = _mean_recalls([r for row in rs_vsd for r in row], obj_ids)
        vsd_table = [[r["recall"] for r in row] for row in rs_vsd]
    out = {k: add_s[k] for k in [_th_key(th) for th in add_s_ths] + ["add_s_auc"]}
    out.update(
        ar_vsd=ar_vsd,
        ar_mssd=ar_mssd,
        ar_mspd=ar_mspd,
        ar=_ar_of(ar_vsd, ar_mssd, ar_mspd),
        num_targets=add_s["num_targets"],
        num_estimates=add_s["num_estimates"],
        num_estimates_input=n_input,
        notes=notes,
    )
    per_object = {}
    for o in obj_ids:
        po = dict(add_s["per_object"][o])
        po.update(
            ar_vsd=ar_vsd_obj[o],
            ar_mssd=ar_mssd_obj[o],
            ar_mspd=ar_mspd_obj[o],
            ar=_ar_of(ar_vsd_obj[o], ar_mssd_obj[o], ar_mspd_obj[o]),
        )
        per_object[o] = po
    out["per_object"] = per_object
    out["recalls"] = {
        "vsd": vsd_table,
        "mssd": [r["recall"] for r in rs_mssd],
        "mspd": [r["recall"] for r in rs_mspd],
    }
    out["per_target"] = add_s["per_target"]
    return out


def evaluate_split(
    targets: Sequence[Mapping],
    gts: Mapping,
    estimates: Sequence[Mapping],
    models: Mapping,
    cameras: Mapping,
    image_width: float = 640.0,
    render_depth: Callable | None = None,
    *,
    vsd_delta: float = 15.0,
    vsd_taus: Sequence[float] = BOP19_VSD_TAUS,
    vsd_correct_ths: Sequence[float] = BOP19_VSD_CORRECT_THS,
    mssd_ths: Sequence[float] = BOP19_MSSD_THS,
    mspd_ths: Sequence[float] = BOP19_MSPD_THS,
    add_s_ths: Sequence[float] = ADD_S_THS,
    auc_max_mm: float = 100.0,
    n_top: int = -1,
    visib_gt_min: float = -1,
) -> dict:
    """Score one split: BOP19 AR (VSD, MSSD, MSPD) and classic ADD(-S) (module docstring).

    Inputs (mm):
    - ``targets``: ``[{scene_id, im_id, obj_id, inst_count}]`` (``test_targets_bop19.json``);
    - ``gts``: ``{(scene_id, im_id): [{obj_id, R (3, 3), t (3,), visib_fract (optional)}]}``;
    - ``estimates``: ``[{scene_id, im_id, obj_id, score, R, t}]``;
    - ``models``: ``{obj_id: {pts (N, 3), diameter, syms (list of {R, t}), symmetric (bool)}}``;
    - ``cameras``: ``{(scene_id, im_id): K (3, 3)}`` or ``{...: {'K': K, 'depth': (H, W) array or
      zero-argument loader}}`` (depth in mm, needed for VSD);
    - ``image_width``: for the MSPD normalization (``640 / image_width``);
    - ``render_depth(obj_id, R, t_mm, K, H, W) -> (H, W)`` model depth in mm (0 off the object).

    Returns ``{'add_s_0.02d', 'add_s_0.05d', 'add_s_0.1d', 'add_s_auc', 'ar_vsd' (None without
    depth / renderer), 'ar_mssd', 'ar_mspd', 'ar', 'num_targets', 'num_estimates', 'notes' (list
    of str), 'per_object': {obj_id: same keys but notes}, 'recalls': {'vsd': (n_tau, n_th) list or
    None, 'mssd': [...], 'mspd': [...]}, 'per_target': (see add_s_recall)}``.
    """
    notes: list[str] = []
    preselected = preselect_estimates(estimates, targets, n_top)
    valid = _valid_masks(targets, gts, visib_gt_min)
    obj_ids = sorted({target_key(t)[2] for t in targets})
    common = dict(n_top=n_top, preselected=preselected)
    inputs = (targets, gts, estimates, models, cameras)
    # MSSD.
    e_mssd = normalize_errors(calc_errors("mssd", *inputs, **common), "mssd", models)
    rs_mssd = _recalls_at(e_mssd, mssd_ths, valid, gts, n_top)
    # MSPD.
    e_mspd = normalize_errors(calc_errors("mspd", *inputs, **common), "mspd", models, image_width)
    rs_mspd = _recalls_at(e_mspd, mspd_ths, valid, gts, n_top)
    # VSD.
    rs_vsd = None
    reason = _vsd_unavailable_reason(targets, preselected, cameras, render_depth)
    if reason is None:
        e_vsd = calc_errors("vsd", *inputs, render_depth=render_depth, vsd_delta=vsd_delta,
                            vsd_taus=vsd_taus, **common)  # fmt: skip
        rs_vsd = [_recalls_at(_element(e_vsd, k), vsd_correct_ths, valid, gts, n_top)
                  for k in range(len(vsd_taus))]  # fmt: skip
    else:
        notes.append(reason)
    # Classic ADD(-S) (no camera needed).
    e_ad = calc_errors("ad", targets, gts, estimates, models, **common)
    add_s = add_s_recall(
        targets, gts, estimates, models, thresholds=add_s_ths, auc_max_mm=auc_max_mm,
        n_top=n_top, visib_gt_min=visib_gt_min, errs=e_ad,
    )  # fmt: skip
    return _split_summary(add_s, add_s_ths, rs_mssd, rs_mspd, rs_vsd, obj_ids, notes,
                          len(estimates))
