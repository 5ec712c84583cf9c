"""Learning curves of a training run: accuracy on a test split at several checkpoints.

    python bench/learning_curve.py CKPT_OR_DIR [...] --out DIR [--dataset DIR] [--scenes 1 2]
                                   [--max-images N] [--feature-items N]
    just learning-curve runs/bench/train/snapshots --out runs/bench/curve

The training loss (``loss.png``) says whether the network fits its training crops; this says
whether the poses get better. Each checkpoint (a ``snapshots/step_NNNNNN.pt`` of
``snapshot_every``, a ``last.pt``, or a folder of them) is evaluated like the demo — MRPE with
ground-truth boxes, VSD off — on each test scene (``OUT/step_NNNNNN/eval_sS``), and the quality
of its geometric feature G_q is measured by ``mrpe_dr.eval.features`` on the same scenes
(``OUT/step_NNNNNN/features``; ``--feature-items 0`` skips it). Finished evaluations are
reused, so a rerun with more checkpoints only evaluates the new ones.

Writes ``OUT/curve.json`` (one row per step), ``OUT/curve.md`` (the table) and ``OUT/curve.png``
(ADD(-S) 0.1d and AUC per scene and the coordinate error of G_q in % of the diameter against
the training step).

Where would a target be met? ``curve.md`` and ``extrapolation.json`` also hold, for each of issue 28's
targets (gated coordinate error <= 15 % d, scene 1 ADD(-S) 0.1d >= 85 %, scene 2 >= 40 %), a power
law fitted by least squares in log-log to the *gap* (coordinate error; 100 - ADD(-S)) against
the training minutes of each checkpoint (``train_time_s``), and the training time at which the
fit meets the target. A power law is the usual shape of such curves (error ~ compute^-b); with a
handful of noisy points it is a rough guide, not a promise, and only points from
``--fit-from-min`` on enter the fit (the first minutes follow another law).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

__all__ = ["checkpoint_list", "curve_rows", "format_table", "power_law_fit", "extrapolate",
           "format_extrapolation", "TARGETS", "main"]

#: issue 28's targets: (row key, name, target value, True where higher is better)
TARGETS = [("gated_pct_d", "gated coord err (% d) <= 15", 15.0, False),
           ("add_0.1d_s1", "scene 1 ADD(-S) 0.1d >= 85 %", 85.0, True),
           ("add_0.1d_s2", "scene 2 ADD(-S) 0.1d >= 40 %", 40.0, True)]


def checkpoint_list(paths: list[str]) -> list[Path]:
    """Checkpoint files: the files given and the ``*.pt`` of the folders given, in order."""
    out = []
    for p in map(Path, paths):
        if p.is_dir():
            found = sorted(p.glob("*.pt"))
            if not found:
                raise FileNotFoundError(f"{p}: no *.pt checkpoint in this folder")
            out += found
        elif p.is_file():
            out.append(p)
        else:
            raise FileNotFoundError(f"{p}: no such checkpoint file or folder")
    return out


def curve_rows(out: Path, scenes: list[int]) -> list[dict]:
    """One row per ``OUT/step_NNNNNN`` folder with finished results: ``step``, per scene ``S``
    ``add_0.1d_sS``, ``auc_sS``, ``ar_sS`` (%), ``ms_per_object_sS``, ``train_min`` (the
    checkpoint's summed training step time, from ``checkpoint.json``), and from the feature report
    ``coord_err_pct_d`` (all frequencies decoded), ``gated_pct_d`` (amplitude-gated decode),
    ``coarse_pct_d`` (2^0 alone; mean over the objects) and ``coarse_asym_pct_d`` (the same over
    the objects without symmetry), ``pe_l1_f0`` (the 2^0 PE L1), ``px_within_0.1d``,
    ``iou_visib`` (missing values are None: reports of RGB / xyz models, or written before a key
    existed)."""
    rows = []
    for d in sorted(out.glob("step_*")):
        if not d.is_dir():
            continue
        row = {"step": int(d.name.removeprefix("step_"))}
        cp = d / "checkpoint.json"
        tt = json.loads(cp.read_text()).get("train_time_s") if cp.exists() else None
        row["train_min"] = None if tt is None else tt / 60.0
        for s in scenes:
            mp = d / f"eval_s{s}" / "metrics.json"
            m = json.loads(mp.read_text()) if mp.exists() else {}
            pct = lambda k: None if m.get(k) is None else 100.0 * m[k]
            row[f"add_0.1d_s{s}"] = pct("add_s_0.1d")
            row[f"auc_s{s}"] = pct("add_s_auc")
            row[f"ar_s{s}"] = pct("ar")
            row[f"ms_per_object_s{s}"] = (None if m.get("time_per_object_s") is None
                                          else 1000.0 * m["time_per_object_s"])
        fp = d / "features" / "features.json"
        rep = json.loads(fp.read_text()) if fp.exists() else {}
        f = rep.get("all", {})
        row["coord_err_pct_d"] = f.get("coord_err_rel")
        row["gated_pct_d"] = f.get("coord_err_rel_gated")
        row["coarse_pct_d"] = (f.get("coord_err_rel_by_k") or [None])[0]
        sym = rep.get("symmetric_objects")
        asym = [v["coord_err_rel_by_k"][0] for o, v in rep.get("per_object", {}).items()
                if sym is not None and int(o) not in sym and v.get("coord_err_rel_by_k")]
        row["coarse_asym_pct_d"] = float(np.mean(asym)) if asym else None
        row["pe_l1_f0"] = (f.get("pe_l1") or [None])[0]
        row["px_within_0.1d"] = f.get("pix_within_10pct")
        row["iou_visib"] = f.get("iou_visib")
        rows.append(row)
    return rows


def format_table(rows: list[dict], scenes: list[int]) -> str:
    """Markdown table of :func:`curve_rows`."""
    cols = ["step", "train_min"]
    for s in scenes:
        cols += [f"add_0.1d_s{s}", f"auc_s{s}", f"ar_s{s}"]
    cols += ["coord_err_pct_d", "gated_pct_d", "coarse_pct_d", "coarse_asym_pct_d", "pe_l1_f0",
             "px_within_0.1d", "iou_visib"]
    names = {"step": "step", "train_min": "train min", "coord_err_pct_d": "coord err (% d)",
             "gated_pct_d": "gated (% d)", "coarse_pct_d": "coarse 2^0 (% d)",
             "coarse_asym_pct_d": "coarse, asymmetric (% d)", "pe_l1_f0": "2^0 PE L1",
             "px_within_0.1d": "px within 0.1 d (%)", "iou_visib": "IoU modal (%)"}
    for s in scenes:
        names.update({f"add_0.1d_s{s}": f"scene {s} ADD(-S) 0.1d", f"auc_s{s}": f"scene {s} AUC",
                      f"ar_s{s}": f"scene {s} AR"})
    fmt = lambda c, v: ("-" if v is None else str(v) if isinstance(v, int)
                        else f"{v:.3f}" if c == "pe_l1_f0" else f"{v:.1f}")
    lines = ["| " + " | ".join(names[c] for c in cols) + " |", "|" + "---|" * len(cols)]
    lines += ["| " + " | ".join(fmt(c, r.get(c)) for c in cols) + " |" for r in rows]
    return "\n".join(lines)


def power_law_fit(x: list[float], y: list[float]) -> tuple[float, float]:
    """Least-squares fit of ``y = a * x**b`` in log-log: ``log y = log a + b log x``.

    Args:
        x, y: (N,) positive values, N >= 2 with at least two distinct x.
    Returns:
        ``(a, b)``.
    """
    if len(x) != len(y) or len(x) < 2:
        raise ValueError(f"power_law_fit: need >= 2 (x, y) pairs, got {len(x)} and {len(y)}")
    if min(x) <= 0 or min(y) <= 0:
        raise ValueError("power_law_fit: x and y must be > 0")
    if len(set(x)) < 2:
        raise ValueError("power_law_fit: all x are equal")
    b, log_a = np.polyfit(np.log(x), np.log(y), 1)
    return math.exp(log_a), float(b)


def extrapolate(rows: list[dict], targets=TARGETS, fit_from_min: float = 0.0) -> list[dict]:
    """For each target, the power law of :func:`power_law_fit` through the gap to perfection
    (the value where lower is better, ``100 - value`` where higher is better) against
    ``train_min``, over the rows from ``fit_from_min`` minutes on that have both.

    Returns one dict per target: ``key``, ``target`` (name), ``n_points``, ``a``, ``b`` (None
    below 3 points), ``last_min`` and ``last_value`` (the latest point), ``reached_at_min`` (the
    minutes at which a point first met the target, else None) and ``predicted_min`` (where the
    fit meets it; ``inf`` when the fitted gap does not shrink, None without a fit).
    """
    out = []
    for key, name, target, higher in targets:
        pts = [(r["train_min"], r[key]) for r in rows
               if r.get("train_min") is not None and r.get(key) is not None
               and r["train_min"] >= fit_from_min]
        pts.sort()
        gap = lambda v: (100.0 - v) if higher else v
        met = [t for t, v in pts if (v >= target if higher else v <= target)]
        e = {"key": key, "target": name, "n_points": len(pts), "a": None, "b": None,
             "last_min": pts[-1][0] if pts else None, "last_value": pts[-1][1] if pts else None,
             "reached_at_min": met[0] if met else None, "predicted_min": None}
        usable = [(t, gap(v)) for t, v in pts if t > 0 and gap(v) > 0]
        if len(usable) >= 3 and len({t for t, _ in usable}) >= 2:
            a, b = power_law_fit([t for t, _ in usable], [g for _, g in usable])
            e["a"], e["b"] = a, b
            g_target = gap(target)
            # log of the minutes where a * t^b = g_target; a gap that barely shrinks (b -> 0-)
            # puts it beyond any float: never
            log_t = math.log(g_target / a) / b if b < 0 and g_target > 0 else math.inf
            e["predicted_min"] = math.exp(log_t) if log_t < 700 else math.inf
        out.append(e)
    return out


def format_extrapolation(ex: list[dict]) -> str:
    """Markdown table of :func:`extrapolate`."""
    f = lambda v, p=1: ("-" if v is None else "never" if v == math.inf
                        else f"{v:.2g}" if v >= 1e5 else f"{v:.{p}f}")
    lines = ["| target | points | last (min: value) | fit: gap = a * min^b | met at (min) | "
             "fit meets it at (min) |", "|---|---|---|---|---|---|"]
    for e in ex:
        fit = "-" if e["a"] is None else f"{e['a']:.3g} * min^{e['b']:.3f}"
        last = "-" if e["last_min"] is None else f"{e['last_min']:.0f}: {e['last_value']:.1f}"
        lines.append(f"| {e['target']} | {e['n_points']} | {last} | {fit} | "
                     f"{f(e['reached_at_min'], 0)} | {f(e['predicted_min'], 0)} |")
    return "\n".join(lines)


def _plot(rows: list[dict], scenes: list[int], title: str):
    from mrpe_dr.viz import plot_curves

    steps = [r["step"] for r in rows]
    nan = float("nan")
    val = lambda k: [nan if r.get(k) is None else r[k] for r in rows]
    series = {}
    for s in scenes:
        series[f"s{s} ADD(-S) 0.1d"] = (steps, val(f"add_0.1d_s{s}"))
        series[f"s{s} AUC"] = (steps, val(f"auc_s{s}"))
    series["coord err % d"] = (steps, val("coord_err_pct_d"))
    series["gated % d"] = (steps, val("gated_pct_d"))
    series["coarse asym % d"] = (steps, val("coarse_asym_pct_d"))
    return plot_curves(series, title=title, log_y=False)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python bench/learning_curve.py",
                                 description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter,
                                 epilog=__doc__.split("\n\n", 1)[1])
    ap.add_argument("checkpoints", nargs="+",
                    help="checkpoint files or folders of them (snapshots/, last.pt)")
    ap.add_argument("--out", required=True, help="output folder")
    ap.add_argument("--dataset", default="", help="BOP dataset (default: the checkpoints')")
    ap.add_argument("--split", default="test", help="split with ground truth (default test)")
    ap.add_argument("--scenes", type=int, nargs="+", default=[1, 2],
                    help="test scenes, each evaluated on its own (default 1 2: LM-like, LM-O-like)")
    ap.add_argument("--max-images", type=int, default=0,
                    help="evaluate only the first N images of each scene (0: all)")
    ap.add_argument("--feature-items", type=int, default=300,
                    help="instances sampled for the feature report (0: no feature report)")
    ap.add_argument("--fit-from-min", type=float, default=0.0,
                    help="fit the extrapolation to the checkpoints from this many training "
                         "minutes on (default 0: all)")
    a = ap.parse_intermixed_args(argv)

    from mrpe_dr import eval as ev
    from mrpe_dr.eval import features as eval_features
    from mrpe_dr.checkpoint import CheckpointError, load_checkpoint
    from mrpe_dr.demo import eval_argv
    from mrpe_dr.fsio import atomic_write_text
    from mrpe_dr.viz import save_png

    try:
        cks = checkpoint_list(a.checkpoints)
        steps = {}
        for ck in cks:
            c = load_checkpoint(ck)
            steps[ck] = (int(c.get("step", 0)), a.dataset or str(c.get("dataset", "")),
                         c.get("train_time_s"))
            del c
    except (FileNotFoundError, CheckpointError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    out = Path(a.out)
    seen = {}
    for ck, (step, dataset, train_time_s) in steps.items():
        if step in seen:
            print(f"skipping {ck}: step {step} is also {seen[step]}", flush=True)
            continue
        seen[step] = ck
        if not dataset:
            print(f"error: {ck} records no dataset; pass --dataset", file=sys.stderr)
            return 2
        d = out / f"step_{step:06d}"
        if train_time_s is not None:
            d.mkdir(parents=True, exist_ok=True)
            atomic_write_text(d / "checkpoint.json", json.dumps(
                {"checkpoint": str(ck), "step": step, "train_time_s": float(train_time_s)}) + "\n")
        for s in a.scenes:
            eo = d / f"eval_s{s}"
            if (eo / "metrics.json").exists():
                continue
            print(f"\n=== step {step}: eval scene {s} ({ck})", flush=True)
            rc = ev.main(eval_argv(dataset, ck, eo, s, f"max_images={a.max_images}", "n_overlays=2",
                                   split=a.split, config=ROOT / "configs/eval.yaml"))
            if rc:
                return rc
        if a.feature_items and not (d / "features" / "features.json").exists():
            print(f"\n=== step {step}: feature report", flush=True)
            rc = eval_features.main(["--checkpoint", str(ck), "--dataset", dataset, "--split",
                                     a.split, "--scene-ids", *map(str, a.scenes), "--max-items",
                                     str(a.feature_items), "--out", str(d / "features")])
            if rc:
                return rc
    rows = curve_rows(out, a.scenes)
    table = format_table(rows, a.scenes)
    ex = extrapolate(rows, [t for t in TARGETS if t[0] in rows[0]] if rows else [],
                     a.fit_from_min)
    ex_md = format_extrapolation(ex)
    atomic_write_text(out / "curve.json", json.dumps(rows, indent=1) + "\n")
    # JSON has no infinity: a fit that never meets its target is "never": true
    ex_json = [e | {"predicted_min": None if e["predicted_min"] == math.inf else e["predicted_min"],
                    "never": e["predicted_min"] == math.inf} for e in ex]
    atomic_write_text(out / "extrapolation.json", json.dumps(ex_json, indent=1) + "\n")
    atomic_write_text(out / "curve.md", f"# Learning curve ({', '.join(map(str, cks))})\n\n"
                                        f"{table}\n\n## Where the targets would be met "
                                        f"(power law in training minutes, points from "
                                        f"{a.fit_from_min:g} min on)\n\n{ex_md}\n")
    save_png(out / "curve.png", _plot(rows, a.scenes, f"accuracy vs training step ({out})"))
    print("\n" + table)
    print("\n" + ex_md)
    print(f"\nwrote {out / 'curve.md'}, {out / 'curve.png'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
