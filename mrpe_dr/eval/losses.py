"""Over-fitting or under-fitting? A checkpoint's training losses on training crops and on held-out
crops, side by side (a diagnostic beside ``eval``, ``eval.features`` and ``eval.refine``).

    python -m mrpe_dr.eval.losses --checkpoint runs/bench/train/last.pt \
        [--dataset data/bench] [--split test] [--scene-ids 1] [--per-object 32] [--out DIR]

The training log's losses are measured on the training crops while the weights move, in train
mode (BatchNorm on the batch's statistics) and with the training's augmentations: they cannot be
set beside a test number. Here both sides are measured the same way: for each object, up to
``--per-object`` ground-truth instances (``visib_fract >=`` the training's ``min_visib_fract``,
evenly spread over the object's instances) of the training split (the checkpoint's
``data.split``) and of the held-out ``--split`` are cropped around their ``bbox_visib`` (the
training's ``bbox_key``) without augmentation, and each batch goes through
:meth:`~mrpe_dr.train.Trainer.batch_losses`: the whole network in eval mode (BatchNorm's running
statistics, as at test) with the training's ``n_iters_train`` refinement iterations, the feature
target rendered by Mitsuba at the ground-truth pose, and the training loss's parts (``L_G``,
``L_E``, ``L_M``, the per-frequency ``L_G_f*``, ``pose_candidates``, ``pose_refined``,
``total``).

Reading: held-out losses well above the training ones (ratio > 1) say the network fits the
training crops and not the task (over-fitting: more or more varied data, augmentation, weight
decay); equal losses that stay high say it fits neither (under-fitting: capacity, optimisation).
On a synthetic bench whose test images come from the training's renderer the two sides differ
only in the scenes, so a gap there is over-fitting of the training instances.

Writes ``losses.json`` and ``losses.md`` into ``--out`` (default beside the checkpoint,
``losses_<split>``).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

__all__ = ["spread_items", "split_losses", "run", "format_report", "main"]

REPORT_KEYS = ("total", "L_G", "L_G_f0", "L_E", "L_M", "pose_candidates", "pose_refined")
"""The loss parts of the report's table (``losses.json`` has them all)."""


def spread_items(items: list[dict], obj_ids, per_object: int) -> dict[int, list[dict]]:
    """Per object of ``obj_ids``, up to ``per_object`` of its ``items`` evenly spread over their
    order (all of them when ``per_object <= 0`` or there are fewer); objects without items are
    left out."""
    out = {}
    for o in obj_ids:
        mine = [it for it in items if it["obj_id"] == o]
        if not mine:
            continue
        if 0 < per_object < len(mine):
            idx = np.unique(np.linspace(0, len(mine) - 1, per_object).round().astype(int))
            mine = [mine[i] for i in idx]
        out[int(o)] = mine
    return out


def split_losses(trainer, split: str, scene_ids, per_object: int, batch: int,
                 bar: bool = True) -> dict:
    """The mean loss parts of :meth:`~mrpe_dr.train.Trainer.batch_losses` over ``split``'s
    instances (``scene_ids``: only those scenes; None: all), per object and over all of them
    (weighted by instances): ``{"objects": {obj_id: {"n": .., "parts": {..}}}, "all": {..}}``.
    Each batch holds one object's crops; ``trainer.model`` should be in eval mode."""
    from ..data.dataset import QueryCropDataset, collate
    from ..train.log import progress_bar

    cfg = trainer.cfg
    ds = QueryCropDataset(cfg.data.dataset, split, trainer.obj_ids,
                          input_size=cfg.model.extractor.input_size,
                          min_visib_fract=cfg.data.min_visib_fract, bbox_key=cfg.data.bbox_key,
                          train=False)
    items = ds.items
    if scene_ids:
        keep = {int(s) for s in scene_ids}
        items = [it for it in items if it["scene_id"] in keep]
    chosen = spread_items(items, trainer.obj_ids, per_object)
    ds.items = [it for its in chosen.values() for it in its]
    n_total = len(ds.items)
    pbar = progress_bar(n_total, 0, 0, 0.0, f"losses {split}") if bar else None
    objects, start = {}, 0
    for o, its in chosen.items():
        sums, n = {}, 0
        for b0 in range(0, len(its), batch):
            idx = range(start + b0, start + min(b0 + batch, len(its)))
            parts = trainer.batch_losses(collate([ds[i] for i in idx]))
            for k, v in parts.items():
                sums[k] = sums.get(k, 0.0) + float(v) * len(idx)
            n += len(idx)
            if pbar is not None:
                pbar.update(len(idx))
        start += len(its)
        objects[o] = {"n": n, "parts": {k: v / n for k, v in sums.items()}}
    if pbar is not None:
        pbar.close()
    keys = next(iter(objects.values()))["parts"].keys() if objects else ()
    all_ = {k: sum(r["n"] * r["parts"][k] for r in objects.values()) / max(n_total, 1) for k in keys}
    return {"split": split, "scene_ids": list(scene_ids) if scene_ids else None, "n": n_total,
            "objects": objects, "all": all_}


def run(checkpoint, dataset=None, split: str = "test", scene_ids=None, refs=None,
        per_object: int = 32, batch: int = 16, device: str = "cpu", bar: bool = True) -> dict:
    """Both sides for ``checkpoint`` (a training checkpoint with its ``config``): the training
    split (the checkpoint's ``data.split``, all scenes) and the held-out ``split``
    (``scene_ids``); ``dataset`` / ``refs`` default to the checkpoint's."""
    from ..checkpoint import CheckpointError, load_checkpoint
    from ..config import from_dict
    from ..train import TrainConfig, Trainer

    ck = load_checkpoint(checkpoint, map_location=device)
    if not ck.get("config"):
        raise CheckpointError(f"{checkpoint}: no 'config' (the training configuration); "
                              f"expected a checkpoint written by `python -m mrpe_dr.train`")
    cfg = from_dict(TrainConfig, ck["config"], src=f"{checkpoint}: config")
    cfg.data.dataset = str(dataset or cfg.data.dataset)
    cfg.data.refs = str(refs or ck.get("refs_dir") or cfg.data.refs)
    cfg.data.online = False          # both sides are crops of written splits
    cfg.data.max_samples = 0
    cfg.data.num_workers = 0
    cfg.device, cfg.init_from, cfg.progress = device, "", False
    trainer = Trainer(cfg)
    if [int(o) for o in ck["obj_ids"]] != [int(o) for o in trainer.obj_ids]:
        raise CheckpointError(f"{checkpoint}: objects {ck['obj_ids']} differ from the dataset's "
                              f"{trainer.obj_ids} (pass the --dataset it was trained on)")
    trainer.model.load_state_dict(ck["model"])
    trainer.model.eval()
    train = split_losses(trainer, cfg.data.split, None, per_object, batch, bar)
    held = split_losses(trainer, split, scene_ids, per_object, batch, bar)
    return {"checkpoint": str(checkpoint), "step": int(ck.get("step", 0)),
            "dataset": cfg.data.dataset, "per_object": per_object,
            "n_iters": cfg.model.n_iters_train, "train": train, "held_out": held}


def _ratio(a: float, b: float) -> str:
    return f"{b / a:.2f}" if a > 0 else "-"


def format_report(rep: dict) -> str:
    """Markdown: per object and over all, each loss part on the training crops, the held-out
    crops and their ratio (held-out / training)."""
    tr, ho = rep["train"], rep["held_out"]
    scenes = f" scenes {ho['scene_ids']}" if ho["scene_ids"] else ""
    lines = [f"# Training losses on training and held-out crops: {rep['checkpoint']} "
             f"(step {rep['step']})", "",
             f"Eval mode, no augmentation, {rep['n_iters']} refinement iterations; up to "
             f"{rep['per_object']} instances per object. Each cell: training split "
             f"`{tr['split']}` / held-out `{ho['split']}`{scenes} (ratio held-out / training).",
             "", "| object | n | " + " | ".join(REPORT_KEYS) + " |",
             "|---|---|" + "---|" * len(REPORT_KEYS)]
    rows = [(str(o), tr["objects"].get(o), r) for o, r in ho["objects"].items()]
    rows.append(("all", {"n": tr["n"], "parts": tr["all"]}, {"n": ho["n"], "parts": ho["all"]}))
    for name, a, b in rows:
        if a is None:
            continue
        cells = []
        for k in REPORT_KEYS:
            if k in a["parts"] and k in b["parts"]:
                x, y = a["parts"][k], b["parts"][k]
                cells.append(f"{x:.3f} / {y:.3f} ({_ratio(x, y)})")
            else:
                cells.append("-")
        lines.append(f"| {name} | {a['n']} / {b['n']} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m mrpe_dr.eval.losses", formatter_class=argparse.RawDescriptionHelpFormatter,
        description="A checkpoint's training losses on training and on held-out crops, measured "
                    "the same way: does the network over-fit or under-fit?",
        epilog=__doc__.split("\n\n", 2)[2])
    p.add_argument("--checkpoint", required=True, help="training checkpoint (last.pt or a snapshot)")
    p.add_argument("--dataset", default=None, help="BOP dataset folder (default: the checkpoint's)")
    p.add_argument("--split", default="test", help="held-out split with ground truth (default test)")
    p.add_argument("--scene-ids", type=int, nargs="*", default=None,
                   help="held-out scenes (default all)")
    p.add_argument("--refs", default=None, help="references folder (default: the checkpoint's)")
    p.add_argument("--per-object", type=int, default=32,
                   help="instances per object and split (default 32; 0: all)")
    p.add_argument("--batch", type=int, default=16)
    p.add_argument("--device", default="cpu", help="cpu or cuda")
    p.add_argument("--out", default=None, help="output folder (default <checkpoint dir>/losses_<split>)")
    a = p.parse_args(argv)
    from ..checkpoint import CheckpointError
    from ..config import ConfigError
    from ..data.bop import BopError
    from ..fsio import atomic_write_json, atomic_write_text
    from ..refs.store import RefsError

    if a.batch < 1:
        p.error("--batch must be >= 1")
    try:
        rep = run(a.checkpoint, a.dataset, a.split, a.scene_ids, a.refs, a.per_object, a.batch,
                  a.device)
    except (CheckpointError, BopError, ConfigError, RefsError, FileNotFoundError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    out = Path(a.out) if a.out else Path(a.checkpoint).parent / f"losses_{a.split}"
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_json(out / "losses.json", rep)
    text = format_report(rep)
    atomic_write_text(out / "losses.md", text + "\n")
    print(text)
    print(f"\nwrote {out / 'losses.json'}, {out / 'losses.md'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
