"""``report.md`` (readable tables of metrics.json) and the JSON sanitiser of metrics.json."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..fsio import atomic_write_text
from .config import EvalConfig


def _fmt(v, pct=True):
    if v is None:
        return "n/a"
    if isinstance(v, float):
        return f"{100 * v:.1f}" if pct else f"{v:.1f}"
    return str(v)


def _write_report(path: Path, m: dict, cfg: EvalConfig, overlays: list[Path], skipped_detail):
    L = (_header_lines(m, cfg) + _metric_lines(m) + _pose_error_lines(m) + _timing_lines(m)
         + _skipped_lines(m, skipped_detail) + _notes_lines(m, overlays))
    atomic_write_text(path, "\n".join(L) + "\n")


def _header_lines(m: dict, cfg: EvalConfig) -> list[str]:
    """The title and what was evaluated: dataset, method, boxes, counts."""
    L = ["# mrpe_dr evaluation", ""]
    L.append(f"- dataset: `{cfg.dataset}`, split `{cfg.split}`")
    if m["method"] == "results":
        L.append(f"- scored results file: `{cfg.results}` (no model run)")
    else:
        L.append(f"- method: **{m['method']}**, checkpoint `{cfg.checkpoint}`, "
                 f"{cfg.n_iters} single-reference iteration(s), crop scale {cfg.crop_scale}")
    b = m["boxes"]
    if b == "gt":
        btxt = "ground-truth boxes (bbox_visib of scene_gt_info.json), no jitter"
    elif b == "gt+jitter":
        btxt = (f"ground-truth boxes (bbox_visib of scene_gt_info.json) with jitter "
                f"{cfg.bbox_jitter} (seed {cfg.seed})")
    elif b.startswith("detections:"):
        btxt = f"detections from `{b.split(':', 1)[1]}`"
    else:
        btxt = b
    L.append(f"- boxes: {btxt}")
    L.append(f"- images: {m['num_images']}, targets: {m['num_targets']}, "
             f"estimates (pre-selected): {m['num_estimates']}")
    return L


def _metric_lines(m: dict) -> list[str]:
    """The metrics, per object and per stage."""
    L = ["", "## Metrics (%)", "",
          "| AR | AR_VSD | AR_MSSD | AR_MSPD | ADD(-S) 0.02d | ADD(-S) 0.05d | ADD(-S) 0.1d | AUC ADD(-S) |",
          "|---|---|---|---|---|---|---|---|",
          "| " + " | ".join(_fmt(m[k]) for k in ("ar", "ar_vsd", "ar_mssd", "ar_mspd", "add_s_0.02d",
                                                  "add_s_0.05d", "add_s_0.1d", "add_s_auc")) + " |"]
    L += ["", "## Per object (%)", "",
          "| obj | targets | estimates | AR | AR_VSD | AR_MSSD | AR_MSPD | ADD(-S) 0.1d | AUC |",
          "|---|---|---|---|---|---|---|---|---|"]
    for o, po in m["per_object"].items():
        L.append(f"| {o} | {po['num_targets']} | {po['num_estimates']} | " + " | ".join(
            _fmt(po[k]) for k in ("ar", "ar_vsd", "ar_mssd", "ar_mspd", "add_s_0.1d", "add_s_auc"))
            + " |")
    L += ["", "## Stages: ADD(-S) 0.1d (%)", ""]
    if m["stages"]:
        L += ["| stage | ADD(-S) 0.1d |", "|---|---|"]
        for k, v in m["stages"].items():
            L.append(f"| {k} | {_fmt(v)} |")
    else:
        L.append("No intermediate poses (results mode scores only the final poses).")
    return L


def _timing_lines(m: dict) -> list[str]:
    """Time per image and object, per stage and per object id."""
    L = ["", "## Timings", ""]
    if m["timings"]:
        tpo = m["time_per_object_s"]
        L.append(f"Time per image {_fmt(m['time_per_image_s'] * 1e3, False)} ms (mean), per object "
                 f"{_fmt(tpo * 1e3 if tpo is not None else None, False)} ms (total time / "
                 f"objects). Stage times are measured for the batch of each image and divided by "
                 f"its number of objects; render_k is part of iter_k.")
        L += ["", "| stage | median ms / object | mean ms / image |", "|---|---|---|"]
        for k, v in m["timings"].items():
            L.append(f"| {k} | {v:.1f} | {m['timings_per_image_ms'][k]:.1f} |")
        if m.get("timings_per_object_id"):
            L += ["", "| obj | median ms / instance |", "|---|---|"]
            for o, v in m["timings_per_object_id"].items():
                L.append(f"| {o} | {v:.1f} |")
    elif m["time_per_image_s"] is not None and m["method"] == "results":
        tpo = m["time_per_object_s"]
        L.append(f"From the CSV's time column: {m['time_per_image_s'] * 1e3:.1f} ms per image "
                 f"(mean), {_fmt(tpo * 1e3 if tpo is not None else None, False)} ms per object.")
    elif m["time_per_image_s"] is not None:
        L.append(f"Time per image {m['time_per_image_s'] * 1e3:.1f} ms (mean); no object was "
                 f"estimated, so there are no stage timings.")
    else:
        L.append("No timing information.")
    return L


def _skipped_lines(m: dict, skipped_detail) -> list[str]:
    """What was skipped, with the first 20 details."""
    L = ["", "## Skipped", ""]
    if m["skipped"]:
        for k, v in sorted(m["skipped"].items()):
            L.append(f"- {k}: {v}")
        for d in skipped_detail[:20]:
            L.append(f"  - {d}")
        if len(skipped_detail) > 20:
            L.append(f"  - ... {len(skipped_detail) - 20} more")
    else:
        L.append("Nothing was skipped.")
    return L


def _num(v, fmt: str) -> str:
    return "n/a" if v is None else format(v, fmt)


def _pose_error_row(name, b: dict) -> str:
    return (f"| {name} | {b['n']} / {b['n_targets']} | {_num(b['rot_deg'], '.1f')} | "
            f"{_fmt(b['rot_within_15deg'])} | {_num(b['lateral_mm'], '.1f')} | "
            f"{_fmt(b['lateral_rel'])} | {_num(b['depth_ratio'], '.3f')} | "
            f"{_num(b['depth_mm'], '.1f')} |")


def _pose_error_lines(m: dict) -> list[str]:
    """Where the poses are wrong: rotation, sideways, depth (:mod:`mrpe_dr.metrics.breakdown`)."""
    pe = m.get("pose_errors")
    if not pe:
        return []
    head = ["| {} | targets with an estimate | rotation (deg) | within 15 deg (%) | lateral (mm) "
            "| lateral (% d) | depth ratio | abs depth error (mm) |",
            "|---|---|---|---|---|---|---|---|"]
    L = ["", "## Pose errors (median over targets)", "",
         "Of the estimate matched to each target: the rotation error is symmetry-aware (the "
         "smallest over the object's symmetries; a uniformly random rotation has a median of ~132 deg), "
         "the lateral error is the image-plane offset at the true depth, the depth ratio is "
         "estimated / true depth.", ""]
    L += [head[0].format("obj"), head[1]]
    L += [_pose_error_row(o, b) for o, b in pe["per_object"].items()]
    L.append(_pose_error_row("all", pe["all"]))
    if pe.get("stages"):
        L += ["", "Per stage, all targets:", "", head[0].format("stage"), head[1]]
        L += [_pose_error_row(n, b) for n, b in pe["stages"].items()]
    return L


def _notes_lines(m: dict, overlays: list[Path]) -> list[str]:
    """The run's notes and the overlay pictures."""
    L = ["", "## Notes", ""]
    L += [f"- {n}" for n in m["notes"]] or ["- none"]
    if overlays:
        L += ["", "## Overlays", "",
              "Green: ground-truth silhouette contour; red: estimate (amodal, rendered at full "
              "size with the image K). Contact sheet: `overlays.png`.", ""]
        L += [f"- `overlays/{p.name}`" for p in overlays]
        L += ["", "![overlays](overlays.png)"]
    return L


def _json_safe(x):
    if isinstance(x, dict):
        return {str(k): _json_safe(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_json_safe(v) for v in x]
    if isinstance(x, (np.floating, float)):
        v = float(x)
        return v if np.isfinite(v) else None
    if isinstance(x, np.integer):
        return int(x)
    return x

