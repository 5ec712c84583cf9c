"""Model mode: run the estimator image by image, append results, stage CSVs and progress (so an
interrupted run resumes), and summarise the timings."""

from __future__ import annotations

import json
import os
from collections import Counter, defaultdict
from pathlib import Path

import numpy as np

from ..config import save_resolved
from ..data import bop
from .config import EvalConfig, EvalError, estimator_kwargs
from .data import _im_targets, gt_boxes, select_detections


def _append_json_line(path: Path, rec: dict) -> None:
    with open(path, "ab") as f:
        f.write((json.dumps(rec, sort_keys=True) + "\n").encode("utf-8"))
        f.flush()
        os.fsync(f.fileno())


def _read_progress(path: Path) -> list[dict]:
    recs = []
    if not path.is_file():
        return recs
    for line in path.read_text(encoding="utf-8", errors="replace").splitlines():
        line = line.strip()
        if not line:
            continue
        try:
            rec = json.loads(line)
        except ValueError:
            continue  # a torn last line: that image is recomputed
        if isinstance(rec, dict) and "scene_id" in rec and "im_id" in rec:
            recs.append(rec)
    return recs


def _keep_rows_of(path: Path, done: set) -> int:
    """Rewrite a results CSV keeping only the valid rows of the images in ``done``; returns the
    number of rows dropped."""
    if not path.is_file():
        return 0
    rows, errors = bop.load_results_csv(path)
    keep = [r for r in rows if (r["scene_id"], r["im_id"]) in done]
    dropped = len(rows) - len(keep) + len(errors)
    if dropped:
        bop.save_results_csv(path, keep)
    return dropped


def _run_identity(cfg: EvalConfig, boxes: str, split: dict | None = None,
                  refs_dir: str | None = None) -> dict:
    """What the rows of a model-mode run depend on (a resumed run must match all of it): the
    checkpoint's content, the dataset's annotations (:func:`mrpe_dr.runs.dataset_digest`) of
    the evaluated scenes, the detections file's content, the references' index and the config
    keys that change the estimates."""
    from .. import runs

    scenes = sorted({s for s, _ in split["images"]}) if split is not None else None
    refs = refs_dir or cfg.refs_dir
    refs_json = Path(refs) / "refs.json" if refs else None
    # the PnP decode's gate changes PnP estimates only: MRPE identities stay as they were (so
    # MRPE runs written before the key existed still resume)
    pnp_only = {"pnp_min_amplitude": cfg.pnp_min_amplitude} if cfg.method == "pnp" else {}
    return {"command": "eval", "mode": "model", "checkpoint": os.path.abspath(cfg.checkpoint),
            "checkpoint_sha256": runs.file_sha256(cfg.checkpoint),
            "method": cfg.method, "dataset": os.path.abspath(cfg.dataset), "split": cfg.split,
            "dataset_digest": runs.dataset_digest(cfg.dataset, cfg.split, scenes),
            "boxes": boxes,
            "detections_sha256": runs.file_sha256(cfg.detections) if cfg.detections else "",
            "n_iters": cfg.n_iters, "crop_scale": cfg.crop_scale, "bbox_jitter": cfg.bbox_jitter,
            "seed": cfg.seed, "det_per_target": cfg.det_per_target,
            "refs_dir": os.path.abspath(refs) if refs else "",
            "refs_sha256": (runs.file_sha256(refs_json) if refs_json is not None
                            and refs_json.is_file() else ""),
            "pnp_reproj_px": cfg.pnp_reproj_px, "pnp_iterations": cfg.pnp_iterations,
            **pnp_only,
            "obj_ids": sorted(int(o) for o in split["obj_ids"]) if split is not None else []}


_FRESH = "choose another out=... or pass resume=false to start over (this deletes its results)"


def _prepare_out(cfg: EvalConfig, out: Path, ident: dict, stage_names: list[str]):
    """Set up (or resume) the model-mode files; returns (done records by image, dropped rows)."""
    from .. import runs

    res_csv, prog, run_json = out / "results.csv", out / "progress.jsonl", out / "run.json"
    stage_csvs = [out / "stages" / f"{n}.csv" for n in stage_names]
    if cfg.resume and (res_csv.exists() or prog.exists()):
        if not prog.is_file() or not run_json.is_file():
            raise EvalError(f"{res_csv} exists but was not written by a model-mode run of this "
                            f"command (no {prog.name} / {run_json.name}); choose another out=... "
                            f"or pass resume=false to overwrite it")
        try:
            runs.check_identity(out, ident, _FRESH, error=EvalError)
        except runs.RunError as e:  # malformed run.json
            raise EvalError(f"{e}; or pass resume=false to start over") from None
        recs = {(int(r["scene_id"]), int(r["im_id"])): r for r in _read_progress(prog)}
        done = set(recs)
        dropped = _keep_rows_of(res_csv, done)
        for p in stage_csvs:
            _keep_rows_of(p, done)
        return recs, dropped
    old_stages = sorted((out / "stages").glob("*.csv")) if (out / "stages").is_dir() else []
    for p in [res_csv, prog] + stage_csvs + old_stages:
        if p.exists():
            p.unlink()
    runs.write_identity(out, ident)
    return {}, 0


def _progress_bar(it, total, enabled, desc):
    try:
        from tqdm import tqdm
    except ImportError:  # pragma: no cover
        return it
    return tqdm(it, total=total, disable=not enabled, desc=desc, unit="img", dynamic_ncols=True)


def _warmup(est, cfg: EvalConfig, split: dict, im) -> None:
    """One untimed estimate on the first image's targets, so that one-time costs (Dr.Jit kernel
    compilation, torch's first-call set-up) do not count in the first image's time."""
    s, i = im
    try:
        rgb = bop.load_image(bop.rgb_path(cfg.dataset, cfg.split, s, i))
    except (bop.BopError, OSError, ValueError):
        return
    gts = split["gts"][(s, i)]
    dets = [{"obj_id": g["obj_id"], "bbox": g["bbox_visib"], "score": 1.0} for g in gts
            if g["obj_id"] in est.known and g.get("bbox_visib") is not None
            and g["bbox_visib"][2] > 0 and g["bbox_visib"][3] > 0][:1]
    if dets:
        est.estimate(rgb, split["cams"][(s, i)]["K"], dets)


def _load_detections(cfg: EvalConfig, split: dict, notes: list):
    """``(boxes label, detections per (scene, image) or None)``: ``cfg.detections`` read and
    grouped by image (a note counts the target images without one), None for ground-truth boxes."""
    if not cfg.detections:
        return ("gt+jitter" if cfg.bbox_jitter > 0 else "gt"), None
    dets_all = defaultdict(list)
    for d in bop.load_detections(cfg.detections):
        dets_all[(d["scene_id"], d["im_id"])].append(d)
    n_none = sum(1 for im in split["images"] if not dets_all.get(im))
    if n_none:
        notes.append(f"{n_none} of {len(split['images'])} target image(s) have no detection "
                     f"in {cfg.detections}: their targets count as misses")
    return f"detections:{cfg.detections}", dets_all


def _image_boxes(cfg: EvalConfig, split: dict, dets_all, targets, known, s: int, i: int):
    """``(detections, skipped Counter)`` of image ``(s, i)``: its ground-truth boxes (jittered
    with the image's own seed) or its detections selected per target."""
    im_skip = Counter()
    if dets_all is None:
        rng = np.random.default_rng([cfg.seed, s, i]) if cfg.bbox_jitter > 0 else None
        dets, n_empty = gt_boxes(split["gts"][(s, i)], targets, cfg.bbox_jitter, rng)
        if n_empty:
            im_skip["gt_box_empty"] += n_empty
    else:
        dets, c = select_detections(dets_all.get((s, i), []), targets, known, cfg.det_per_target)
        im_skip.update(c)
    return dets, im_skip


def _write_results(writer, stage_w: dict, s: int, i: int, results: list, time_s: float) -> None:
    """The image's rows: final poses to ``writer``, each stage's poses to its ``stage_w`` CSV."""
    base = {"scene_id": s, "im_id": i, "time": time_s}
    writer.write([{**base, "obj_id": r["obj_id"], "score": r["score"], "R": r["R"],
                   "t": r["t"]} for r in results])
    for n, w in stage_w.items():
        k = 0 if n == "medoid" else int(n.split("_")[1])
        w.write([{**base, "obj_id": r["obj_id"], "score": r["score"],
                  "R": r["R_m"] if k == 0 else r["stages"][k - 1][0],
                  "t": r["t_m"] if k == 0 else r["stages"][k - 1][1]} for r in results])


def _estimator(cfg: EvalConfig, split: dict):
    """The :class:`~mrpe_dr.infer.estimator.PoseEstimator` of the config and the names of its
    intermediate stages (``medoid``, ``iter_1``.. for MRPE; none for PnP)."""
    from ..infer.estimator import PoseEstimator, iter_stage

    est = PoseEstimator.from_checkpoint(
        cfg.checkpoint, cfg.dataset, refs_dir=cfg.refs_dir or None, obj_ids=split["obj_ids"],
        **estimator_kwargs(cfg))
    stage_names = (["medoid"] + [iter_stage(k) for k in range(1, cfg.n_iters + 1)]
                   if cfg.method == "mrpe" else [])
    return est, stage_names


def _run_model(cfg: EvalConfig, split: dict, out: Path, skipped: Counter, notes: list):
    """Run the estimator over the images not done yet, writing results, stage CSVs and
    progress image by image; returns (estimator, boxes, stage names, records, run identity)."""
    import torch

    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    boxes, dets_all = _load_detections(cfg, split, notes)
    est, stage_names = _estimator(cfg, split)
    ident = _run_identity(cfg, boxes, split, est.refs_dir)
    recs, dropped = _prepare_out(cfg, out, ident, stage_names)
    save_resolved(cfg, out)
    if recs:
        notes.append(f"resumed: {len(recs)} image(s) were already done in {out}")
    if dropped:
        notes.append(f"resume dropped {dropped} row(s) of unfinished images from results.csv")
    writer = bop.ResultsWriter(out / "results.csv")
    stage_w = {n: bop.ResultsWriter(out / "stages" / f"{n}.csv") for n in stage_names}
    im_targets = _im_targets(split["targets"])
    todo = [im for im in split["images"] if im not in recs]
    known = set(est.known)
    prog = out / "progress.jsonl"
    if cfg.warmup and todo:
        _warmup(est, cfg, split, todo[0])
    try:
        for s, i in _progress_bar(todo, len(todo), cfg.progress, f"eval {cfg.method}"):
            cam = split["cams"][(s, i)]
            try:
                rgb = bop.load_image(bop.rgb_path(cfg.dataset, cfg.split, s, i))
            except (bop.BopError, OSError, ValueError) as e:
                skipped["image_unreadable"] += 1
                notes.append(f"scene {s} im {i}: image not read ({e})")
                continue
            dets, im_skip = _image_boxes(cfg, split, dets_all, im_targets[(s, i)], known, s, i)
            results, info = est.estimate_with_info(rgb, cam["K"], dets)
            im_skip.update(info["skipped"])
            _write_results(writer, stage_w, s, i, results, info["time_s"])
            rec = {"scene_id": s, "im_id": i, "time_s": info["time_s"],
                   "n_objects": info["n_objects"], "n_estimates": info["n_estimates"],
                   "timings": info["timings"], "skipped": dict(im_skip),
                   "obj_ids": [r["obj_id"] for r in results]}
            _append_json_line(prog, rec)
            recs[(s, i)] = rec
    finally:
        writer.close()
        for w in stage_w.values():
            w.close()
    for r in recs.values():
        skipped.update(r.get("skipped", {}))
    return est, boxes, stage_names, recs, ident


# ----------------------------------------------------------------------------------------------
# timings
# ----------------------------------------------------------------------------------------------

def _timing_summary(recs: dict, stage_order: list[str]) -> dict:
    per_obj_stage = defaultdict(list)
    per_img_stage = defaultdict(list)
    per_obj_id = defaultdict(list)
    times, n_objs = [], 0
    for r in recs.values():
        n = int(r.get("n_objects", 0))
        times.append(float(r["time_s"]))
        n_objs += n
        if n <= 0:
            continue
        for k, v in r.get("timings", {}).items():
            per_obj_stage[k].append(1e3 * float(v) / n)
            per_img_stage[k].append(1e3 * float(v))
        per_obj_stage["total"].append(1e3 * float(r["time_s"]) / n)
        per_img_stage["total"].append(1e3 * float(r["time_s"]))
        for o in r.get("obj_ids", []):
            per_obj_id[int(o)].append(1e3 * float(r["time_s"]) / n)
    order = [s for s in stage_order if s in per_obj_stage]
    order += sorted(k for k in per_obj_stage if k not in order and k != "total") + ["total"]
    order = [k for k in order if k in per_obj_stage]
    return {
        "time_per_image_s": float(np.mean(times)) if times else None,
        "time_per_object_s": float(np.sum(times) / n_objs) if n_objs else None,
        "timings": {k: float(np.median(per_obj_stage[k])) for k in order},
        "timings_per_image_ms": {k: float(np.mean(per_img_stage[k])) for k in order},
        "timings_per_object_id": {str(o): float(np.median(v)) for o, v in sorted(per_obj_id.items())},
        "num_images": len(recs),
    }

