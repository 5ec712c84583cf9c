"""Learning curves of a training run: accuracy on a test split at several checkpoints.

    python bench/learning_curve.py CKPT_OR_DIR [...] --out DIR [--dataset DIR] [--scenes 1 2]
                                   [--max-images N] [--feature-items N]
    just learning-curve runs/bench/train/snapshots --out runs/bench/curve

The training loss (``loss.png``) says whether the network fits its training crops; this says
whether the poses get better. Each checkpoint (a ``snapshots/step_NNNNNN.pt`` of
``snapshot_every``, a ``last.pt``, or a folder of them) is evaluated like the demo — MRPE with
ground-truth boxes, VSD off — on each test scene (``OUT/step_NNNNNN/eval_sS``), and the quality
of its geometric feature G_q is measured by ``mrpe_dr.eval_features`` on the same scenes
(``OUT/step_NNNNNN/features``; ``--feature-items 0`` skips it). Finished evaluations are
reused, so a rerun with more checkpoints only evaluates the new ones.

Writes ``OUT/curve.json`` (one row per step), ``OUT/curve.md`` (the table) and ``OUT/curve.png``
(ADD(-S) 0.1d and AUC per scene and the coordinate error of G_q in % of the diameter against
the training step).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

__all__ = ["checkpoint_list", "curve_rows", "format_table", "main"]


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
    ``add_0.1d_sS``, ``auc_sS``, ``ar_sS`` (%), ``ms_per_object_sS``, and from the feature report
    ``coord_err_pct_d``, ``px_within_0.1d``, ``iou_visib`` (missing values are None)."""
    rows = []
    for d in sorted(out.glob("step_*")):
        if not d.is_dir():
            continue
        row = {"step": int(d.name.removeprefix("step_"))}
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
        f = json.loads(fp.read_text())["all"] if fp.exists() else {}
        row["coord_err_pct_d"] = f.get("coord_err_rel")
        row["px_within_0.1d"] = f.get("pix_within_10pct")
        row["iou_visib"] = f.get("iou_visib")
        rows.append(row)
    return rows


def format_table(rows: list[dict], scenes: list[int]) -> str:
    """Markdown table of :func:`curve_rows`."""
    cols = ["step"]
    for s in scenes:
        cols += [f"add_0.1d_s{s}", f"auc_s{s}", f"ar_s{s}"]
    cols += ["coord_err_pct_d", "px_within_0.1d", "iou_visib"]
    names = {"step": "step", "coord_err_pct_d": "coord err (% d)",
             "px_within_0.1d": "px within 0.1 d (%)", "iou_visib": "IoU modal (%)"}
    for s in scenes:
        names.update({f"add_0.1d_s{s}": f"scene {s} ADD(-S) 0.1d", f"auc_s{s}": f"scene {s} AUC",
                      f"ar_s{s}": f"scene {s} AR"})
    fmt = lambda v: "-" if v is None else (str(v) if isinstance(v, int) else f"{v:.1f}")
    lines = ["| " + " | ".join(names[c] for c in cols) + " |", "|" + "---|" * len(cols)]
    lines += ["| " + " | ".join(fmt(r.get(c)) for c in cols) + " |" for r in rows]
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
    a = ap.parse_intermixed_args(argv)

    from mrpe_dr import eval as ev
    from mrpe_dr import eval_features
    from mrpe_dr.checkpoint import CheckpointError, load_checkpoint
    from mrpe_dr.demo import eval_argv
    from mrpe_dr.fsio import atomic_write_text
    from mrpe_dr.viz import save_png

    try:
        cks = checkpoint_list(a.checkpoints)
        steps = {}
        for ck in cks:
            c = load_checkpoint(ck)
            steps[ck] = (int(c.get("step", 0)), a.dataset or str(c.get("dataset", "")))
            del c
    except (FileNotFoundError, CheckpointError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    out = Path(a.out)
    seen = {}
    for ck, (step, dataset) in steps.items():
        if step in seen:
            print(f"skipping {ck}: step {step} is also {seen[step]}", flush=True)
            continue
        seen[step] = ck
        if not dataset:
            print(f"error: {ck} records no dataset; pass --dataset", file=sys.stderr)
            return 2
        d = out / f"step_{step:06d}"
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
    atomic_write_text(out / "curve.json", json.dumps(rows, indent=1) + "\n")
    atomic_write_text(out / "curve.md", f"# Learning curve ({', '.join(map(str, cks))})\n\n"
                                        f"{table}\n")
    save_png(out / "curve.png", _plot(rows, a.scenes, f"accuracy vs training step ({out})"))
    print("\n" + table)
    print(f"\nwrote {out / 'curve.md'}, {out / 'curve.png'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
