"""The evaluation of one config: model mode or results mode, then scoring, overlays, report."""

from __future__ import annotations

import json
from collections import Counter
from pathlib import Path

from .. import runs
from ..data import bop
from ..fsio import atomic_write_text
from .config import METRIC_KEYS, EvalConfig, EvalError
from .data import (_cameras, _gts_mm, _image_width, _render_depth_fn, _rows_mm, load_split,
                   metric_models)
from .model_run import _run_model, _timing_summary
from .overlays import _overlays
from .report import _json_safe, _write_report
from .results_mode import score_results_file


def run(cfg: EvalConfig) -> dict:
    """Run the evaluation of ``cfg`` (module docstring); returns the metrics dict."""
    if not cfg.out:
        raise EvalError("key 'out' is required (the output folder)")
    if not cfg.checkpoint and not cfg.results:
        raise EvalError("give 'checkpoint' (run the model) or 'results' (score a CSV)")
    out = Path(cfg.out)
    if cfg.results and (out / "progress.jsonl").exists():
        raise EvalError(f"{out} holds the results of a model run (progress.jsonl); scoring "
                        f"{cfg.results} there would replace its results.csv: choose another "
                        f"out=...")
    runs.check_device(cfg.device, error=EvalError)
    runs.check_variant(cfg.variant, error=EvalError)
    runs.check_writable_dir(out, "out", error=EvalError)
    runs.claim_folder(out, "eval", error=EvalError)
    with runs.RunLock(out, ".run.lock", "eval", error=EvalError):
        return _run(cfg, out)


class _MetricRenderer:
    """The renderer of VSD and the overlays, built on first use from the metric meshes (None
    without meshes) unless the estimator's is handed over (``value``)."""

    def __init__(self, meshes, variant: str):
        self.meshes, self.variant, self.value = meshes, variant, None

    def get(self):
        if self.value is None:
            from ..render import FeatureRenderer

            self.value = FeatureRenderer(self.meshes, variant=self.variant) if self.meshes else None
        return self.value


def _run(cfg: EvalConfig, out: Path) -> dict:
    split = load_split(cfg)
    notes = list(split["notes"])
    skipped: Counter = Counter()
    skipped_detail: list[str] = []
    models, meshes = metric_models(cfg.dataset, split["obj_ids"], cfg.max_sym_disc_step)
    _count_gt_without_model(cfg, split, skipped, skipped_detail, notes)
    renderer = _MetricRenderer(meshes, cfg.variant)
    stage_names: list[str] = []
    if cfg.checkpoint:
        est, boxes, stage_names, rows, timing = _model_mode(cfg, split, out, skipped,
                                                            skipped_detail, notes)
        if not est.mesh_less:
            renderer.value = est.renderer  # the dataset meshes of the evaluated objects
        method = cfg.method
    else:
        method, boxes = "results", "n/a (results mode: the boxes of the method that wrote the CSV)"
        rows, timing = score_results_file(cfg, split, out, skipped, skipped_detail, notes)
    res, stages, pose_errors = _score(cfg, split, out, rows, models, renderer, stage_names,
                                      method, notes)
    metrics = {k: res[k] for k in METRIC_KEYS}
    metrics.update(timing)
    metrics.update(boxes=boxes, method=method, skipped=dict(sorted(skipped.items())),
                   stages=stages, dataset=cfg.dataset, split=cfg.split,
                   checkpoint=cfg.checkpoint or None, results_file=cfg.results or None,
                   per_object={str(o): {k: po[k] for k in METRIC_KEYS if k in po}
                               for o, po in res.get("per_object", {}).items()},
                   pose_errors=pose_errors)
    # ---- overlays (the final rows), report
    overlay_paths = []
    if cfg.n_overlays and split["images"]:
        r_ov = renderer.get()
        if r_ov is not None:
            overlay_paths = _overlays(cfg, split, rows, r_ov, out, notes)
    metrics["notes"] = notes
    metrics["skipped_details"] = skipped_detail[:100]
    atomic_write_text(out / "metrics.json", json.dumps(_json_safe(metrics), indent=1) + "\n")
    _write_report(out / "report.md", metrics, cfg, overlay_paths, skipped_detail)
    return metrics


def _model_mode(cfg: EvalConfig, split: dict, out: Path, skipped: Counter, skipped_detail: list,
                notes: list):
    """Model mode: run the estimator (:func:`_run_model`), read back its results.csv; returns
    ``(estimator, boxes label, stage names, rows, timing summary)``."""
    est, boxes, stage_names, recs, _ = _run_model(cfg, split, out, skipped, notes)
    rows, errors = bop.load_results_csv(out / "results.csv")
    if errors:
        skipped["malformed_row"] += len(errors)
        skipped_detail += errors
    timing = _timing_summary(recs, est.stage_names() + [f"render_{k}" for k in
                                                        range(1, cfg.n_iters + 1)])
    timing["num_images"] = len(recs)
    notes.append("time = pose estimation of the whole image (crops, network, renders"
                 + (", PnP" if cfg.method == "pnp" else "") + "); image loading and the detector "
                 "are not included")
    return est, boxes, stage_names, rows, timing


def _score(cfg: EvalConfig, split: dict, out: Path, rows, models, renderer: _MetricRenderer,
           stage_names: list, method: str, notes: list):
    """Scoring: the split's metrics (VSD where there is depth), ADD(-S) 0.1d of each
    intermediate stage and the pose errors' breakdown (:mod:`mrpe_dr.metrics.breakdown`) of the
    final poses, per object, and of each stage; returns ``(evaluate_split's dict, stages,
    breakdown)``."""
    from ..metrics.breakdown import summarize_breakdown, target_breakdown
    from ..metrics.scores import add_s_recall, evaluate_split

    want_vsd = bool(cfg.vsd)
    if not cfg.vsd:
        notes.append("VSD off (vsd=false): ar is the mean of ar_mssd and ar_mspd")
    cameras, has_depth = _cameras(cfg, split, want_vsd, notes)
    rend = renderer.get() if has_depth else None
    gts_mm = _gts_mm(split["gts"])
    width = _image_width(cfg, split)
    est_mm = _rows_mm(rows)
    res = evaluate_split(split["targets"], gts_mm, est_mm, models, cameras, width,
                         _render_depth_fn(rend) if rend is not None else None,
                         vsd_delta=cfg.vsd_delta)
    # without depth (or vsd=false) our own note above says why VSD is missing
    notes += [n for n in res["notes"] if has_depth or not n.startswith("VSD not computed")]
    # ---- stages: ADD(-S) 0.1d of the intermediate poses
    breakdown = summarize_breakdown(target_breakdown(res["per_target"], gts_mm, est_mm, models),
                                    res["per_target"])
    stages, breakdown["stages"] = {}, {}
    for n in stage_names:
        srows, _ = bop.load_results_csv(out / "stages" / f"{n}.csv")
        s_mm = _rows_mm(srows)
        r = add_s_recall(split["targets"], gts_mm, s_mm, models)
        stages[n] = r["add_s_0.1d"]
        breakdown["stages"][n] = summarize_breakdown(
            target_breakdown(r["per_target"], gts_mm, s_mm, models), r["per_target"])["all"]
    if method == "pnp":
        stages["pnp"] = res["add_s_0.1d"]
    return res, stages, breakdown


def _count_gt_without_model(cfg: EvalConfig, split: dict, skipped: Counter, skipped_detail: list,
                            notes: list) -> None:
    """GT instances of objects that have no model. A target object without one is an error
    (:func:`metric_models`); an instance of a non-target object is not scored, as in BOP, which
    is legitimate, but it is counted (``gt_without_model``) and named instead of being dropped
    without a word."""
    infos = bop.load_models_info(bop.models_info_path(cfg.dataset))
    lost = [(s, i, g["gt_idx"], g["obj_id"]) for (s, i), lst in sorted(split["gts"].items())
            for g in lst if g["obj_id"] not in infos]
    if not lost:
        return
    skipped["gt_without_model"] += len(lost)
    skipped_detail += [f"{bop.scene_gt_path(cfg.dataset, cfg.split, s)}: im_id {i} gt {gi}: "
                       f"obj_id {o} has no model (not in {bop.models_info_path(cfg.dataset)})"
                       for s, i, gi, o in lost]
    objs = sorted({o for *_, o in lost})
    notes.append(f"{len(lost)} GT instance(s) of object(s) {objs} without a model are not "
                 f"targets and are not scored (as BOP); they still occlude the targets")
