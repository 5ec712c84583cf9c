"""Learning-speed harness: how good does the network get in a fixed wall-clock budget?

    python bench/learning_speed.py [--minutes 20] [--name NAME] [--dataset data/demo]
        [--refs runs/demo/refs] [--config configs/demo/train.yaml] [key=value ...]
    just learning-speed --name lr1e-3 optim.lr=1e-3
    just learning-speed --table            # the markdown table of every run so far

Trains the real :class:`mrpe_dr.train.Trainer` for ``--minutes`` of step wall time
(``optim.time_budget_min``: the warm-up + cosine schedule runs over the time, not over steps, so
every lever gets a complete schedule in the same budget) on a fixed dataset (default: the demo's),
then measures the checkpoint on fixed test data:

* the geometric feature G_q on the test crops of both scenes (``mrpe_dr.eval.features``, the
  same ``--feature-items`` instances every run): median coordinate error in % of the diameter
  (symmetry-aware), share of visible pixels within 0.1 d, modal-mask IoU; each for all objects
  and for the asymmetric ones;
* the poses (``python -m mrpe_dr.eval``, ground-truth boxes, VSD off, as the demo evaluates):
  ADD(-S) 0.1d of the medoid pose and of the refined pose on the LM-like scene (1) and the
  LM-O-like scene (2), for all targets and split into asymmetric (ADD) / symmetric (ADD-S)
  objects;
* the training throughput: samples per second of step wall time (the steps' own time, as the
  budget counts it), and the steps done.

Levers are compared at **equal wall-clock**: a faster step buys more samples, a slower one
fewer. A run resumes where it stopped (``<out>/train/last.pt``), evaluations are redone. Writes
``<out>/learning_speed.json``; the last printed line is the same JSON object.
Runs take ``--minutes`` + ~2 min of evaluation; run one at a time, with the machine otherwise
idle (two cores shared make timings meaningless).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from mrpe_dr.runs import cpu_name  # noqa: E402  (re-exported for the other bench scripts)

__all__ = ["group_recall", "summarise", "asymmetric_ids", "format_table", "main"]


def asymmetric_ids(models_info: dict) -> list[int]:
    """Object ids without ``symmetries_discrete`` / ``symmetries_continuous`` (scored with ADD)."""
    return sorted(int(o) for o, i in models_info.items()
                  if not i.get("symmetries_discrete") and not i.get("symmetries_continuous"))


def group_recall(per_object: dict, obj_ids, key: str = "add_s_0.1d") -> float | None:
    """Recall over the targets of ``obj_ids``: the per-object recalls of an eval ``metrics.json``
    (``per_object``: {id: {key, num_targets}}) weighted by their target counts; None when none of
    ``obj_ids`` has a target."""
    num = den = 0.0
    for o in obj_ids:
        po = per_object.get(str(int(o)))
        if not po or not po.get("num_targets") or po.get(key) is None:
            continue
        num += po[key] * po["num_targets"]
        den += po["num_targets"]
    return num / den if den else None


def summarise(metrics: dict, medoid_metrics: dict | None, asym: list[int], sym: list[int]) -> dict:
    """ADD(-S) 0.1d of one scene: refined and medoid, all / asymmetric / symmetric objects."""
    out = {"targets": metrics.get("num_targets"), "refined": metrics.get("add_s_0.1d"),
           "refined_asym": group_recall(metrics.get("per_object", {}), asym),
           "refined_sym": group_recall(metrics.get("per_object", {}), sym),
           "medoid": (metrics.get("stages") or {}).get("medoid")}
    if medoid_metrics is not None:
        out["medoid_asym"] = group_recall(medoid_metrics.get("per_object", {}), asym)
        out["medoid_sym"] = group_recall(medoid_metrics.get("per_object", {}), sym)
    return out


def _feature_summary(rep: dict, asym: list[int]) -> dict:
    po = rep["per_object"]
    a = [po[str(o)] for o in asym if str(o) in po]

    def mean(key, rows):
        return round(sum(r[key] for r in rows) / len(rows), 3) if rows else None
    return {"coord_err_pct_d": rep["all"]["coord_err_rel"],
            "coord_err_pct_d_asym": mean("coord_err_rel", a),
            "px_within_0.1d": rep["all"]["pix_within_10pct"],
            "px_within_0.1d_asym": mean("pix_within_10pct", a),
            "iou_modal": rep["all"]["iou_visib"], "instances": rep["all"]["n"]}


def format_table(rows: list[dict]) -> str:
    """Markdown table of learning-speed results (one ``learning_speed.json`` per row): the lever
    (its overrides), steps, samples/s, G_q quality, ADD(-S) 0.1d per scene (refined; asymmetric
    objects in brackets) and the medoid's on scene 1."""
    pct = lambda v: "-" if v is None else f"{100 * v:.1f}"  # noqa: E731
    head = ("| run | overrides | min | steps | samples/s | coord err % d (asym) | px < 0.1 d % | "
            "IoU modal % | S1 ADD(-S) 0.1d (asym) | S1 medoid | S2 ADD(-S) 0.1d (asym) |")
    lines = [head, "|" + "---|" * (head.count("|") - 1)]
    for r in rows:
        p1, p2 = r["poses"].get("scene1", {}), r["poses"].get("scene2", {})
        lines.append(
            f"| {r['name']} | `{' '.join(r['overrides']) or '-'}` | {r['minutes']:g} | {r['steps']} | "
            f"{r['samples_per_s']:.1f} | {r['coord_err_pct_d']:.1f} ({r['coord_err_pct_d_asym']:.1f}) | "
            f"{r['px_within_0.1d']:.1f} | {r['iou_modal']:.1f} | {pct(p1.get('refined'))} "
            f"({pct(p1.get('refined_asym'))}) | {pct(p1.get('medoid'))} | {pct(p2.get('refined'))} "
            f"({pct(p2.get('refined_asym'))}) |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter,
                                 epilog=__doc__.split("\n\n", 1)[1])
    ap.add_argument("--minutes", type=float, default=20.0, help="training budget (default 20)")
    ap.add_argument("--name", default="baseline", help="run name (default baseline)")
    ap.add_argument("--out", default="", help="run folder (default runs/learning_speed/NAME)")
    ap.add_argument("--dataset", default="data/demo", help="BOP dataset (default data/demo)")
    ap.add_argument("--refs", default="runs/demo/refs", help="its references (default runs/demo/refs)")
    ap.add_argument("--config", default="configs/demo/train.yaml", help="training config")
    ap.add_argument("--scenes", type=int, nargs="+", default=[1, 2], help="test scenes (default 1 2)")
    ap.add_argument("--feature-items", type=int, default=200,
                    help="test instances for the feature metrics (fixed sample; default 200)")
    ap.add_argument("--table", metavar="DIR", nargs="?", const="runs/learning_speed",
                    help="print the markdown table of the runs under DIR (default "
                         "runs/learning_speed) instead of running one")
    ap.add_argument("overrides", nargs="*", help="TrainConfig key=value overrides (the lever)")
    a = ap.parse_args(argv)
    if a.table:
        files = sorted(Path(a.table).glob("*/learning_speed.json"), key=lambda p: p.stat().st_mtime)
        if not files:
            print(f"learning_speed: no */learning_speed.json under {a.table}", file=sys.stderr)
            return 2
        print(format_table([json.loads(f.read_text()) for f in files]), end="")
        return 0
    if not Path(a.dataset, "models", "models_info.json").exists() or not Path(a.refs, "refs.json").exists():
        print(f"learning_speed: needs a dataset ({a.dataset}) and its references ({a.refs}): "
              f"`just demo` (or `just synth` + `just render-refs`) makes the default ones",
              file=sys.stderr)
        return 2

    import torch

    from mrpe_dr import eval as ev
    from mrpe_dr.config import ConfigError, load_config
    from mrpe_dr.data import bop
    from mrpe_dr.demo import eval_argv
    from mrpe_dr.eval.features import evaluate_features
    from mrpe_dr.fsio import atomic_write_json
    from mrpe_dr.train import TrainConfig, Trainer

    out = Path(a.out or f"runs/learning_speed/{a.name}")
    train_out = out / "train"
    try:
        cfg = load_config(TrainConfig, a.config, [
            f"out={train_out}", f"data.dataset={a.dataset}", f"data.refs={a.refs}",
            f"optim.time_budget_min={a.minutes}", "optim.steps=10000000", "snapshot_every=0",
            "ckpt_every=50"] + a.overrides)
    except ConfigError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    t0 = time.time()
    trainer = Trainer(cfg)
    trainer.run()
    t_train = time.time() - t0
    ckpt = train_out / "last.pt"
    samples = trainer.step * cfg.optim.batch_size
    infos = bop.load_models_info(bop.models_info_path(a.dataset))
    asym = [o for o in asymmetric_ids(infos) if o in trainer.obj_ids]
    sym = [o for o in trainer.obj_ids if o not in asym]

    # a model of some of the dataset's objects is evaluated on those objects' targets only
    only = ([f"obj_ids=[{','.join(str(o) for o in trainer.obj_ids)}]"]
            if set(trainer.obj_ids) != set(infos) else [])

    t1 = time.time()
    rep, _ = evaluate_features(ckpt, a.dataset, "test", a.scenes, max_items=a.feature_items,
                               n_pictures=0, progress=False)
    poses = {}
    for s in a.scenes:
        ev_out = out / f"eval_s{s}"
        # a fresh evaluation each time: the checkpoint may have changed since a previous one
        if ev_out.exists():
            shutil.rmtree(ev_out)
        if ev.main(eval_argv(a.dataset, ckpt, ev_out, s, "n_overlays=0", "progress=false", *only)):
            print(f"learning_speed: evaluation of scene {s} failed", file=sys.stderr)
            return 1
        m = json.loads((ev_out / "metrics.json").read_text())
        med_out = out / f"eval_s{s}_medoid"
        if med_out.exists():
            shutil.rmtree(med_out)
        mm = None
        if (ev_out / "stages" / "medoid.csv").exists():
            if ev.main(["--config", "configs/eval.yaml", "--dataset", a.dataset, "--split", "test",
                        "--results", str(ev_out / "stages" / "medoid.csv"), "--out", str(med_out),
                        f"scene_ids=[{s}]", "vsd=false", "n_overlays=0", "progress=false", *only]) == 0:
                mm = json.loads((med_out / "metrics.json").read_text())
        poses[f"scene{s}"] = summarise(m, mm, asym, sym)
    t_eval = time.time() - t1

    res = {"name": a.name, "overrides": a.overrides, "config": a.config, "dataset": a.dataset,
           "minutes": a.minutes, "steps": trainer.step, "batch_size": cfg.optim.batch_size,
           "samples": samples, "train_time_s": round(trainer.train_time, 1),
           "samples_per_s": round(samples / max(trainer.train_time, 1e-9), 2),
           **_feature_summary(rep, asym), "poses": poses,
           "wall_train_s": round(t_train, 1), "wall_eval_s": round(t_eval, 1),
           "cpu": cpu_name(), "cores": os.cpu_count(), "torch_threads": torch.get_num_threads()}
    atomic_write_json(out / "learning_speed.json", res)
    s1 = poses.get(f"scene{a.scenes[0]}", {})
    pct = lambda v: "-" if v is None else f"{100 * v:.1f}"  # noqa: E731
    print(f"\n{a.name}: {trainer.step} steps, {res['samples_per_s']} samples/s ({res['cpu']}); "
          f"G_q coord err {res['coord_err_pct_d']} % d (asym {res['coord_err_pct_d_asym']}), "
          f"px<0.1d {res['px_within_0.1d']}, IoU {res['iou_modal']}; scene {a.scenes[0]} ADD(-S) 0.1d "
          f"refined {pct(s1.get('refined'))} (asym {pct(s1.get('refined_asym'))}, sym "
          f"{pct(s1.get('refined_sym'))}), medoid {pct(s1.get('medoid'))}")
    print(json.dumps(res))
    return 0


if __name__ == "__main__":
    sys.exit(main())
