"""Feature quality of a trained extractor: is ``G_q`` usable? (a diagnostic beside ``eval``).

    python -m mrpe_dr.eval.features --checkpoint runs/demo/train/last.pt --dataset data/demo \
        [--split test] [--scene-ids 1] [--out DIR]
    python -m mrpe_dr.eval.features --compare runs/a/train/features_test runs/b/train/features_test

Pose metrics say *whether* the poses are right; this says whether the geometric feature they are
computed from is. Every ground-truth instance of the split (``visib_fract >= --min-visib``) is
cropped around its ground-truth ``bbox_visib`` exactly like ``eval`` with ground-truth boxes (no
jitter), run through the extractor, and compared with the ground truth rendered by
:class:`~mrpe_dr.render.FeatureRenderer` at the 64x64 crop intrinsics:

* ``coord_err_mm``: the median over the instance's visible pixels (ground-truth modal mask) of the
  Euclidean distance, in mm in the object frame, between the coordinates decoded from ``G_q``
  (:func:`~mrpe_dr.model.decode_geometry`: phase unwrapping for PE, as is for xyz)
  and the true ones. For a symmetric object the true coordinates are only defined up to the
  symmetry: the value is the minimum over the symmetry transforms ``x -> R_s x + t_s`` (BOP
  ``get_symmetry_transformations``, continuous ones discretised) of the medians against
  ``R_s^T (x - t_s)``, the coordinates of the same pixels under the equivalent pose;
* ``coord_err_rel``: ``coord_err_mm`` over the object diameter, in %;
* ``pix_within_10pct``: the fraction of visible pixels within 0.1 diameter (same symmetry rule);
  for PE, surface points at exactly ``+-1`` along the largest bbox axis are ambiguous
  (``gamma(-1) = gamma(1)``) and decode to either end, which counts as an error here;
* ``coord_err_rel_by_k`` ('pe' models): ``coord_err_rel`` when only the first k = 1..N frequencies
  are decoded (a finer frequency the network has not learnt moves the unwrapped estimate by up to
  half its period, so the error can grow with k), and ``coord_err_rel_gated``: decoded with the
  amplitude gate ``min_amplitude`` (default
  :data:`~mrpe_dr.geometry.encoding.GATE_AMPLITUDE`) of
  :func:`~mrpe_dr.geometry.encoding.decode_positional_encoding`, which skips, per pixel and axis,
  the frequencies predicted with a small amplitude;
* ``pe_l1`` (PE models, 'pe' and 'pe_ray'): the masked L1 of ``G_q`` against ``gamma_N(x)`` per frequency
  ``2^0..2^(N-1)``, beside ``pe_l1_zero``, that of predicting 0 (the scale of "nothing learnt");
* ``class_code``: the class code's live dimensions per class, its positive MLP units, the spread
  of AdaIN's alpha / beta over the classes per layer (:func:`mrpe_dr.model.diagnostics.class_code_stats`);
  ``dead_decoder_channels``: per object and decoder layer, the channels whose largest activation
  over all the object's crops is 0 (:class:`~mrpe_dr.model.diagnostics.DecoderActivity`);
* ``iou_visib`` / ``iou_amodal``: IoU of the predicted masks (> 0.5) with the ground truth;
* ``rgb_l1`` ('rgb' models, which have no coordinates: the coordinate errors are NaN): the masked
  L1 of ``G_q`` against ``2 color - 1``.

* ``coarse_p10`` / ``coarse_p90`` ('pe' models, per object only): the 10th / 90th percentile over
  the object's instances of the error decoded from 2^0 alone: whether every crop is about as wrong
  as the mean or some crops are right and others not;
* ``symmetric_objects``: the objects with a symmetry in models_info (for means over the others).

Per-object values are means over the object's instances (but the percentiles); ``all`` is the
mean over objects.

``--compare A B ...`` (features.json files or the folders holding them) judges a lever the way
issue 28 asks: per object, the coarse (2^0 alone) / gated coordinate error and the 2^0 PE L1 of
every report side by side, and each one's difference to the first; it says so when the reports
were not scored on the same instances (dataset, split, scenes, instances per object).
Writes ``features.json`` and ``features.png`` (rows: crop, true coordinates, predicted
coordinates, error map up to 0.1 d — white is >= 0.1 d) into ``--out`` (default: beside the
checkpoint, ``features_<split>``).
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from ..geometry.encoding import GATE_AMPLITUDE
from ..model.extractor import FEATURE_SIZE

__all__ = ["coord_errors", "mask_iou", "evaluate_features", "compare_reports", "main"]


def coord_errors(pred: torch.Tensor, gt: torch.Tensor, mask: torch.Tensor,
                 sym_R: torch.Tensor | None = None, sym_t: torch.Tensor | None = None):
    """Per-pixel coordinate errors under the best symmetry transform of each instance.

    Args:
        pred, gt: (B, 3, H, W) metric object coordinates (same unit as ``sym_t``).
        mask: (B, 1, H, W) pixels to compare (bool or {0, 1}).
        sym_R: (B, S, 3, 3), sym_t (B, S, 3): the symmetry transforms ``x -> R_s x + t_s``
            (identity included); None: identity only.
    Returns:
        ``(err (B, H, W), best (B,))``: the distances ``|pred - R_s^T (gt - t_s)|`` for the
        transform ``s`` with the smallest median over the mask, and that ``s``. Pixels outside
        the mask are 0; an instance with an empty mask has all-zero errors.
    """
    B = pred.shape[0]
    if sym_R is None:
        sym_R = torch.eye(3, dtype=pred.dtype).expand(B, 1, 3, 3)
    if sym_t is None:
        sym_t = torch.zeros(sym_R.shape[:-1], dtype=pred.dtype)
    m = mask[:, 0] > 0.5
    p = pred.flatten(2).transpose(1, 2)  # (B, HW, 3)
    g = gt.flatten(2).transpose(1, 2)
    # R_s^T (g - t_s) for each s: (B, S, HW, 3)
    gs = torch.einsum("bsji,bsnj->bsni", sym_R.to(pred), g[:, None] - sym_t.to(pred)[:, :, None])
    d = (p[:, None] - gs).norm(dim=-1)  # (B, S, HW)
    best = torch.zeros(B, dtype=torch.long)
    out = torch.zeros(B, *pred.shape[2:], dtype=pred.dtype)
    for b in range(B):
        mb = m[b].flatten()
        if not bool(mb.any()):
            continue
        med = d[b][:, mb].median(dim=1).values  # (S,)
        best[b] = int(torch.argmin(med))
        out[b] = (d[b, best[b]] * mb).view(pred.shape[2:])
    return out, best


def mask_iou(pred: torch.Tensor, gt: torch.Tensor) -> torch.Tensor:
    """IoU of ``pred > 0.5`` and ``gt > 0.5``: (B, 1, H, W) x2 -> (B,); 1 where both are empty."""
    p, g = pred > 0.5, gt > 0.5
    inter = (p & g).flatten(1).sum(1).double()
    union = (p | g).flatten(1).sum(1).double()
    return torch.where(union > 0, inter / union.clamp_min(1), torch.ones_like(union))


def _coords_rgb(c: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """(3, H, W) normalised coords in [-1, 1] -> (H, W, 3) uint8, black outside ``mask``."""
    img = np.clip((c.transpose(1, 2, 0) + 1) * 127.5, 0, 255).astype(np.uint8)
    img[~mask] = 0
    return img


@dataclass
class _Setup:
    """What :func:`evaluate_features` reads per batch: the model, the crops, the renderer of the
    ground truth and the per-object constants."""

    ck: dict
    obj_ids: list
    infos: dict
    model: torch.nn.Module
    ecfg: object
    ds: object
    idx: list
    renderer: object
    norm: dict
    sym_R: torch.Tensor
    sym_t: torch.Tensor
    colors: object

    @property
    def is_rgb(self) -> bool:
        return self.ecfg.feature == "rgb"

    @property
    def is_pe(self) -> bool:
        return self.ecfg.feature.startswith("pe")


def _setup(checkpoint, dataset, split, scene_ids, min_visib, max_items) -> _Setup:
    """Data set-up: the checkpoint's model (eval mode), the split's crops (``scene_ids`` only, at
    most ``max_items`` drawn with seed 0), the renderer, normalisation and symmetries."""
    from ..data.meshes import load_meshes
    from ..data.symmetries import symmetry_tensors
    from ..geometry.encoding import normalization_params
    from ..render import FeatureRenderer
    from .data import model_on_dataset, sampled_crops

    ck, obj_ids, infos, model = model_on_dataset(checkpoint, dataset)
    ecfg = model.cfg.extractor
    ds, idx = sampled_crops(dataset, split, obj_ids, ecfg.input_size, min_visib, scene_ids,
                            max_items)
    meshes = load_meshes(dataset, obj_ids)
    renderer = FeatureRenderer(meshes)
    norm = {o: normalization_params(np.asarray(meshes[o].vertices)) for o in obj_ids}
    sym_R, sym_t = symmetry_tensors(infos, obj_ids)
    colors = None
    if ecfg.feature == "rgb":
        from ..render.colors import SurfaceColors

        colors = SurfaceColors.from_dataset(dataset, obj_ids)
    return _Setup(ck, obj_ids, infos, model, ecfg, ds, idx, renderer, norm, sym_R, sym_t, colors)


def _batch_features(su: _Setup, b: dict, activity, min_amplitude: float) -> dict:
    """One batch: the ground truth rendered at the crop intrinsics, the extractor's output, the
    decoded coordinates and their per-pixel errors (metres), mask IoUs and the true feature."""
    from ..geometry.camera import object_ray_directions
    from ..model.features import decode_geometry, encode_geometry, needs_rays
    from ..model.losses import instance_frequency_l1

    ecfg, N = su.ecfg, su.ecfg.n_freqs
    gt = su.renderer.render(b["obj_id"], b["R"], b["t"], b["K"], FEATURE_SIZE, FEATURE_SIZE)
    activity.set_batch(b["obj_index"])
    with torch.no_grad():
        ext = su.model.extractor(b["image"], b["obj_index"])
    modal = b["mask_visib"] * gt["mask"]
    G = ext["G"]
    pred_n = torch.full_like(gt["coords"], float("nan")) if su.is_rgb else decode_geometry(G, ecfg.feature, N)
    oi = b["obj_index"]
    c = torch.stack([torch.as_tensor(su.norm[int(o)][0]) for o in b["obj_id"]]).float()
    s = torch.tensor([float(su.norm[int(o)][1]) for o in b["obj_id"]])
    to_m = lambda x: x * s[:, None, None, None] + c[:, :, None, None]  # noqa: E731
    gt_m = to_m(gt["coords"])
    errors = lambda p: coord_errors(to_m(p), gt_m, modal, su.sym_R[oi], su.sym_t[oi])[0]  # noqa: E731
    err = errors(pred_n)
    extra = {}  # 'pe' only: errors with the first k frequencies, and with the amplitude gate
    if ecfg.feature == "pe":
        for k in range(1, N):
            extra[k] = errors(decode_geometry(G[:, :6 * k], "pe", k))
        extra[N] = err
        extra["gated"] = errors(decode_geometry(G, "pe", N, min_amplitude))
    G_gt, pe = None, {}
    if su.is_rgb:
        G_gt = encode_geometry(gt["coords"], gt["mask"], "rgb", N,
                               color=su.colors.add_to(gt, b["obj_id"])["color"])
    if su.is_pe:
        rays = object_ray_directions(b["R"], b["K"], FEATURE_SIZE, FEATURE_SIZE) if needs_rays(ecfg.feature) else None
        G_gt = encode_geometry(gt["coords"], gt["mask"], ecfg.feature, N, rays)
        mk = (modal > 0.5).to(G.dtype)  # the visible pixels each instance is scored on
        pe = {"pe_l1": instance_frequency_l1(G, G_gt, mk, N),
              "pe_l1_zero": instance_frequency_l1(torch.zeros_like(G_gt), G_gt, mk, N)}
    return {**pe, "gt": gt, "modal": modal, "G": G, "G_gt": G_gt, "pred_n": pred_n, "err": err,
            "extra": extra, "diam": torch.tensor([su.infos[int(o)]["diameter"] / 1000.0 for o in b["obj_id"]]),
            "iou_v": mask_iou(ext["mask_visib"], modal), "iou_a": mask_iou(ext["mask"], gt["mask"])}


def _record_instance(r: dict, f: dict, k: int, mk: torch.Tensor, su: _Setup) -> None:
    """Append instance ``k``'s values (visible pixels ``mk``) to its object's rows ``r``."""
    N, err, extra, diam, G, G_gt = su.ecfg.n_freqs, f["err"], f["extra"], f["diam"], f["G"], f["G_gt"]
    e = err[k][mk]
    r.setdefault("coord_err_mm", []).append(float(e.median()) * 1000.0)
    r.setdefault("coord_err_rel", []).append(100.0 * float(e.median() / diam[k]))
    if extra:
        r.setdefault("coord_err_rel_by_k", []).append(
            [100.0 * float(extra[j][k][mk].median() / diam[k]) for j in range(1, N + 1)])
        r.setdefault("coord_err_rel_gated", []).append(
            100.0 * float(extra["gated"][k][mk].median() / diam[k]))
    within = float("nan") if su.is_rgb else 100.0 * float((e < 0.1 * diam[k]).double().mean())
    r.setdefault("pix_within_10pct", []).append(within)
    r.setdefault("iou_visib", []).append(100.0 * float(f["iou_v"][k]))
    r.setdefault("iou_amodal", []).append(100.0 * float(f["iou_a"][k]))
    if su.is_rgb:
        r.setdefault("rgb_l1", []).append(float((G[k] - G_gt[k]).abs()[:, mk].mean()))
    if su.is_pe:
        r.setdefault("pe_l1", []).append(f["pe_l1"][k].tolist())
        r.setdefault("pe_l1_zero", []).append(f["pe_l1_zero"][k].tolist())


def _picture_row(image: torch.Tensor, f: dict, k: int, mk: torch.Tensor, o: int, err_mm: float,
                 is_rgb: bool) -> np.ndarray:
    """One row of features.png: crop, true coordinates, predicted coordinates, error map."""
    import cv2

    from ..viz import put_label

    err, diam = f["err"], f["diam"]
    img = (image.permute(1, 2, 0).numpy() * 255).astype(np.uint8)
    img = cv2.resize(img, (FEATURE_SIZE, FEATURE_SIZE), interpolation=cv2.INTER_AREA)
    mnp = mk.numpy()
    em = np.nan_to_num(np.clip(err[k].numpy() / (0.1 * float(diam[k])), 0, 1))
    heat = cv2.applyColorMap((em * 255).astype(np.uint8), cv2.COLORMAP_INFERNO)[..., ::-1].copy()
    heat[em >= 1] = 255
    heat[~mnp] = 0
    shown_gt, shown = (f["G_gt"][k], f["G"][k]) if is_rgb else (f["gt"]["coords"][k], f["pred_n"][k])
    tiles = [img, _coords_rgb(shown_gt.numpy(), mnp), _coords_rgb(shown.numpy(), mnp), heat]
    up = [cv2.resize(t, (128, 128), interpolation=cv2.INTER_NEAREST) for t in tiles]
    put_label(up[0], f"obj {o}")
    if not is_rgb:
        put_label(up[3], f"{err_mm:.1f} mm")
    return np.concatenate(up, axis=1)


def _is_symmetric(info: dict) -> bool:
    """A models_info entry with a discrete or continuous symmetry."""
    return bool(info.get("symmetries_discrete") or info.get("symmetries_continuous"))


def _agg(rows: dict) -> dict:
    """Means over an object's instances (element-wise for the per-frequency lists), and the
    spread of the coarse error over them: ``coarse_p10`` / ``coarse_p90``, the 10th / 90th
    percentile of the per-instance error decoded from 2^0 alone (% d). A narrow spread far from
    0 says every crop is learnt equally little; a low p10 beside a high p90, that some crops are
    right and others wrong (hard crops, flips)."""
    out = {"n": len(rows.get("coord_err_mm", []))}
    for key, v in rows.items():
        a = np.asarray(v, dtype=np.float64)
        out[key] = np.round(a.mean(axis=0), 4).tolist() if a.ndim > 1 else round(float(a.mean()), 3)
    if rows.get("coord_err_rel_by_k"):
        coarse = np.asarray(rows["coord_err_rel_by_k"], dtype=np.float64)[:, 0]
        out["coarse_p10"], out["coarse_p90"] = (round(float(np.percentile(coarse, q)), 2)
                                                for q in (10, 90))
    return out


def _aggregate(per: dict, obj_ids: list, feature: str) -> tuple[dict, dict]:
    """Aggregation: ``(per_object, all)``, ``all`` the mean over the objects."""
    per_obj = {str(o): _agg(per[o]) for o in obj_ids if per[o]}
    keys = ["coord_err_mm", "coord_err_rel", "pix_within_10pct", "iou_visib", "iou_amodal"]
    if feature.startswith("pe"):
        keys += ["pe_l1", "pe_l1_zero"]
    if feature == "pe":
        keys += ["coord_err_rel_by_k", "coord_err_rel_gated"]
    if feature == "rgb":
        keys += ["rgb_l1"]
    allv = {}
    for key in keys:
        vals = [np.asarray(per_obj[o][key]) for o in per_obj]
        allv[key] = np.round(np.mean(vals, axis=0), 4).tolist() if vals[0].ndim else round(float(np.mean(vals)), 3)
    allv["n"] = sum(per_obj[o]["n"] for o in per_obj)
    return per_obj, allv


def evaluate_features(checkpoint, dataset, split: str = "test", scene_ids=None,
                      min_visib: float = 0.1, batch: int = 16, max_items: int = 0,
                      n_pictures: int = 2, progress: bool = True,
                      min_amplitude: float = GATE_AMPLITUDE) -> tuple[dict, np.ndarray | None]:
    """The feature report of ``checkpoint`` on ``dataset/split`` (see the module docstring).

    Returns ``(report dict, picture (H, W, 3) uint8 or None)``.
    """
    from ..data.dataset import collate
    from ..model.diagnostics import DecoderActivity, class_code_stats
    from ..viz import contact_sheet

    su = _setup(checkpoint, dataset, split, scene_ids, min_visib, max_items)
    obj_ids, ecfg = su.obj_ids, su.ecfg
    per: dict[int, dict[str, list]] = {o: {} for o in obj_ids}
    pics: dict[int, list] = {o: [] for o in obj_ids}
    activity = DecoderActivity(su.model.extractor)
    it = range(0, len(su.idx), batch)
    if progress:
        from tqdm import tqdm
        it = tqdm(it, desc=f"features {split}", unit="batch", file=sys.stderr)
    for start in it:
        b = collate([su.ds[i] for i in su.idx[start:start + batch]])
        f = _batch_features(su, b, activity, min_amplitude)
        for k in range(len(b["obj_id"])):
            o = int(b["obj_id"][k])
            mk = f["modal"][k, 0] > 0.5
            if not bool(mk.any()):
                continue
            _record_instance(per[o], f, k, mk, su)
            if len(pics[o]) < n_pictures:
                pics[o].append(_picture_row(b["image"][k], f, k, mk, o, per[o]["coord_err_mm"][-1],
                                            su.is_rgb))
    per_obj, allv = _aggregate(per, obj_ids, ecfg.feature)
    dead = activity.dead_channels()
    activity.close()
    report = {"checkpoint": str(checkpoint), "step": int(su.ck.get("step", -1)), "dataset": str(dataset),
              "dataset_resolved": str(Path(dataset).resolve()),
              "split": split, "scene_ids": list(scene_ids) if scene_ids else None,
              "feature": ecfg.feature, "n_freqs": ecfg.n_freqs, "min_amplitude": min_amplitude,
              "all": allv, "per_object": per_obj, "per_object_mode": ecfg.per_object,
              "symmetric_objects": [o for o in obj_ids if _is_symmetric(su.infos.get(o, {}))],
              "class_code": class_code_stats(su.model.extractor),
              "dead_decoder_channels": {str(obj_ids[c]): d for c, d in dead.items()}}
    tiles = [t for o in obj_ids for t in pics[o]]
    picture = contact_sheet(tiles, cols=2) if tiles else None
    return report, picture


def format_report(rep: dict) -> str:
    """A markdown table of the report."""
    lines = [f"feature quality: {rep['checkpoint']} (step {rep['step']}), {rep['dataset']} / "
             f"{rep['split']}{' scenes ' + str(rep['scene_ids']) if rep['scene_ids'] else ''}, "
             f"feature {rep['feature']}", "",
             "| object | n | coord err (mm) | coord err (% d) | px within 0.1 d (%) | IoU modal | IoU amodal |",
             "|---|---|---|---|---|---|---|"]
    rows = list(rep["per_object"].items()) + [("all", rep["all"])]
    for o, r in rows:
        lines.append(f"| {o} | {r['n']} | {r['coord_err_mm']:.1f} | {r['coord_err_rel']:.1f} | "
                     f"{r['pix_within_10pct']:.1f} | {r['iou_visib']:.1f} | {r['iou_amodal']:.1f} |")
    if "pe_l1" in rep["all"]:
        lines += ["", "PE L1 per frequency 2^0..: " + " / ".join(f"{x:.3f}" for x in rep["all"]["pe_l1"])
                  + "  (predicting 0: " + " / ".join(f"{x:.3f}" for x in rep["all"]["pe_l1_zero"]) + ")"]
    if "coord_err_rel_by_k" in rep["all"]:
        a = rep["all"]
        lines += ["", "coord err (% d) decoding the first k = 1.. frequencies: "
                  + " / ".join(f"{x:.1f}" for x in a["coord_err_rel_by_k"])
                  + f"; amplitude-gated decode (min amplitude {rep.get('min_amplitude', GATE_AMPLITUDE)}): "
                  f"{a['coord_err_rel_gated']:.1f}"]
    if "rgb_l1" in rep["all"]:
        lines += ["", f"RGB feature (no coordinates): L1 of G_q against 2 colour - 1: {rep['all']['rgb_l1']:.3f}"]
    lines += _per_object_lines(rep)
    return "\n".join(lines)


def _per_object_lines(rep: dict) -> list[str]:
    """Per object: PE L1 per frequency, coordinate error coarse (2^0 alone) / gated / full, the
    class code's live dimensions and the decoder channels dead for the object."""
    a = rep["all"]
    code, dead = rep.get("class_code") or {}, rep.get("dead_decoder_channels") or {}
    if "pe_l1" not in a and not code and not dead:
        return []
    head = "| object |"
    if "pe_l1" in a:
        head += " PE L1 2^0.. (predicting 0) |"
    if "coord_err_rel_by_k" in a:
        head += " coord err coarse / gated / full (% d) | coarse p10 - p90 |"
    if code:
        head += f" live code dims (of {code['code_dims']}) |"
    if dead:
        head += " dead decoder channels |"
    lines = ["", f"per object ({rep.get('per_object_mode', 'none')} per-object capacity):", "",
             head, "|" + "---|" * (head.count("|") - 1)]
    objs = list(rep["per_object"])
    for j, o in enumerate(objs):
        r = rep["per_object"][o]
        row = f"| {o} |"
        if "pe_l1" in a:
            row += (" " + " / ".join(f"{x:.3f}" for x in r["pe_l1"]) + " ("
                    + " / ".join(f"{x:.2f}" for x in r["pe_l1_zero"]) + ") |")
        if "coord_err_rel_by_k" in a:
            row += (f" {r['coord_err_rel_by_k'][0]:.1f} / {r['coord_err_rel_gated']:.1f} / "
                    f"{r['coord_err_rel']:.1f} |")
            row += (f" {r['coarse_p10']:.1f} - {r['coarse_p90']:.1f} |" if "coarse_p10" in r
                    else " - |")  # reports written before the spread was recorded
        if code:
            c = code["live_code_dims"]
            row += f" {c[j] if j < len(c) else '-'} |"
        if dead:
            d = dead.get(o)
            row += f" {d['total']} of {d['channels']} |" if d else " - |"
        lines.append(row)
    if code:
        lines += ["", "class code (" + code["code"] + "): spread of alpha / beta over the classes per "
                  "AdaIN layer: " + ", ".join(f"{x:.3f}/{y:.3f}" for x, y in
                                              zip(code["alpha_spread"], code["beta_spread"]))]
    return lines


def _comparable(reps: list[dict]) -> list[str]:
    """What differs between the reports in what was scored (empty: the same instances)."""
    out = []
    # the same folder named from two working directories is the same dataset (reports written
    # before the resolved path was recorded compare the names as given)
    ds = "dataset_resolved" if all("dataset_resolved" in r for r in reps) else "dataset"
    for key in (ds, "split", "scene_ids", "feature", "n_freqs", "min_amplitude"):
        vals = [r.get(key) for r in reps]
        if any(v != vals[0] for v in vals[1:]):
            out.append(f"{key} {' vs '.join(map(str, vals))}")
    ns = [{o: v["n"] for o, v in r["per_object"].items()} for r in reps]
    if any(n != ns[0] for n in ns[1:]):
        out.append("instances per object " + " vs ".join(
            "/".join(str(n.get(o, 0)) for o in sorted(ns[0], key=int)) for n in ns))
    return out


def compare_reports(reps: list[dict], names: list[str]) -> str:
    """Markdown: per object (and ``all``), the coarse / gated coordinate error (% d) and the 2^0
    PE L1 of each report of :func:`evaluate_features`, and its difference to the first report
    (negative: better than the first). ``names`` label the reports (one per report)."""
    if len(reps) < 2 or len(names) != len(reps):
        raise ValueError(f"compare_reports: need two or more reports and a name each, got "
                         f"{len(reps)} reports and {len(names)} names")
    pe = all("pe_l1" in r["all"] and "coord_err_rel_by_k" in r["all"] for r in reps)
    if not pe:
        raise ValueError("compare_reports: every report must be of a PE model (pe_l1, coord_err_rel_by_k)")
    lines = ["feature quality compared (coarse = 2^0 alone / gated decode, % d; 2^0 PE L1; "
             "d = difference to the first report):", ""]
    lines += [f"- {n}: {r['checkpoint']} (step {r['step']})" for n, r in zip(names, reps)]
    diff = _comparable(reps)
    if diff:
        lines += ["", "**not scored on the same instances**: " + "; ".join(diff)]
    head = "| object | " + " | ".join(f"{n}: coarse / gated / 2^0 L1" for n in names)
    head += " | " + " | ".join(f"d {n}: gated / 2^0 L1" for n in names[1:]) + " |"
    lines += ["", head, "|" + "---|" * (head.count("|") - 1)]
    objs = [o for o in reps[0]["per_object"] if all(o in r["per_object"] for r in reps)]

    def cells(r: dict) -> tuple[float, float, float]:
        return r["coord_err_rel_by_k"][0], r["coord_err_rel_gated"], r["pe_l1"][0]

    for o in objs + ["all"]:
        vals = [cells(r["all"] if o == "all" else r["per_object"][o]) for r in reps]
        row = f"| {o} | " + " | ".join(f"{c:.1f} / {g:.1f} / {l:.3f}" for c, g, l in vals)
        row += " | " + " | ".join(f"{g - vals[0][1]:+.1f} / {l - vals[0][2]:+.3f}"
                                  for _, g, l in vals[1:]) + " |"
        lines.append(row)
    lines += ["", "PE L1 per frequency 2^0.. (all): " + "; ".join(
        f"{n} " + " / ".join(f"{x:.3f}" for x in r["all"]["pe_l1"]) for n, r in zip(names, reps))]
    return "\n".join(lines)


def _load_report(path: str) -> dict:
    p = Path(path)
    p = p / "features.json" if p.is_dir() else p
    if not p.is_file():
        raise FileNotFoundError(f"--compare {path}: no features.json there (the output of "
                                f"`python -m mrpe_dr.eval.features --checkpoint ...`)")
    try:
        rep = json.loads(p.read_text())
    except ValueError as e:
        raise FileNotFoundError(f"--compare {path}: {p} is not valid JSON: {e}") from None
    if not isinstance(rep, dict) or "all" not in rep or "per_object" not in rep:
        raise FileNotFoundError(f"--compare {path}: {p} is not a features report (keys 'all', "
                                f"'per_object' expected)")
    return rep


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m mrpe_dr.eval.features", formatter_class=argparse.RawDescriptionHelpFormatter,
        description="Feature quality of a checkpoint's extractor (coordinate error in mm, mask IoU, "
                    "PE error per frequency) on a BOP split with ground truth.",
        epilog=__doc__.split("\n\n", 2)[2])
    p.add_argument("--checkpoint", help="training checkpoint (last.pt); required unless --compare")
    p.add_argument("--dataset", help="BOP dataset folder; required unless --compare")
    p.add_argument("--compare", nargs="+", metavar="REPORT", default=None,
                   help="instead of scoring: compare two or more features.json files (or their "
                        "folders) per object, each against the first")
    p.add_argument("--names", nargs="+", default=None,
                   help="with --compare: a label per report (default: the folder names)")
    p.add_argument("--split", default="test", help="split with ground truth (default test)")
    p.add_argument("--scene-ids", type=int, nargs="*", default=None, help="only these scenes")
    p.add_argument("--min-visib", type=float, default=0.1, help="skip less visible instances")
    p.add_argument("--max-items", type=int, default=0, help="sample at most this many instances (0: all)")
    p.add_argument("--batch", type=int, default=16)
    p.add_argument("--min-amplitude", type=float, default=GATE_AMPLITUDE,
                   help="amplitude a PE frequency needs in the gated decode (coord_err_rel_gated; "
                        f"default {GATE_AMPLITUDE})")
    p.add_argument("--out", default=None, help="output folder (default <checkpoint dir>/features_<split>)")
    a = p.parse_args(argv)
    if a.compare is not None:
        return _compare_main(p, a)
    if not a.checkpoint or not a.dataset:
        p.error("--checkpoint and --dataset are required (or --compare REPORT REPORT ...)")
    from ..checkpoint import CheckpointError
    from ..data.bop import BopError
    from ..fsio import atomic_write_text
    from ..viz import save_png

    try:
        rep, pic = evaluate_features(a.checkpoint, a.dataset, a.split, a.scene_ids, a.min_visib,
                                     a.batch, a.max_items, min_amplitude=a.min_amplitude)
    except (CheckpointError, BopError, FileNotFoundError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    out = Path(a.out) if a.out else Path(a.checkpoint).parent / f"features_{a.split}"
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out / "features.json", json.dumps(rep, indent=1))
    text = format_report(rep)
    atomic_write_text(out / "features.md", text + "\n")
    if pic is not None:
        save_png(out / "features.png", pic)
    print(text)
    print(f"\nwrote {out / 'features.json'}, {out / 'features.md'}"
          + (f", {out / 'features.png'}" if pic is not None else ""))
    return 0


def _report_name(path: str) -> str:
    """A report's default label: the run folder of ``<run>/train/features_<split>[/features.json]``,
    else the report's folder name."""
    p = Path(path)
    p = p.parent if p.name == "features.json" else p
    if p.name.startswith("features_") and p.parent.name == "train":
        return p.parent.parent.name
    return p.name


def _compare_main(p: argparse.ArgumentParser, a) -> int:
    if len(a.compare) < 2:
        p.error("--compare needs two or more reports")
    names = a.names or [_report_name(c) for c in a.compare]
    if len(names) != len(a.compare):
        p.error(f"--names: {len(names)} names for {len(a.compare)} reports")
    try:
        print(compare_reports([_load_report(c) for c in a.compare], names))
    except (FileNotFoundError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
