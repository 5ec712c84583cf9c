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
``total``; the feature losses are means over a batch's visible pixels, averaged over the
batches weighted by their instances). The last row of the report is the plain mean over the
objects present on both sides, so both sides weigh the same objects alike.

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

__all__ = ["spread_items", "split_losses", "mean_over_objects", "run", "format_report", "main"]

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


def split_losses(trainer, ds, scene_ids, per_object: int, batch: int, bar: bool = True) -> dict:
    """The mean loss parts of :meth:`~mrpe_dr.train.Trainer.batch_losses` per object over the
    instances of ``ds`` (a :class:`~mrpe_dr.data.dataset.QueryCropDataset` without augmentation;
    ``scene_ids``: only those scenes, None: all), up to ``per_object`` of each
    (:func:`spread_items`): ``{"split", "scene_ids", "n", "objects": {obj_id: {"n", "parts"}}}``.
    Each batch holds one object's crops; a part is the batch's value (``L_G`` and the other
    feature losses: the mean over the batch's visible pixels) weighted by the batch's
    instances. ``trainer.model`` should be in eval mode; ``ds.items`` is replaced by the chosen
    instances."""
    from ..data.bop import BopError
    from ..data.dataset import collate
    from ..train.log import progress_bar

    items = ds.items
    if scene_ids:
        keep = {int(s) for s in scene_ids}
        items = [it for it in items if it["scene_id"] in keep]
    chosen = spread_items(items, trainer.obj_ids, per_object)
    if not chosen:
        raise BopError(f"{ds.root / ds.split}: no instance of objects {trainer.obj_ids} in scenes "
                       f"{list(scene_ids) if scene_ids else 'all'} with visib_fract >= "
                       f"{trainer.cfg.data.min_visib_fract}")
    ds.items = [it for its in chosen.values() for it in its]
    pbar = progress_bar(len(ds.items), 0, 0, 0.0, f"losses {ds.split}") if bar else None
    objects, start = {}, 0
    for o, its in chosen.items():
        sums = {}
        for b0 in range(0, len(its), batch):
            idx = range(start + b0, start + min(b0 + batch, len(its)))
            parts = trainer.batch_losses(collate([ds[i] for i in idx]))
            for k, v in parts.items():
                sums[k] = sums.get(k, 0.0) + float(v) * len(idx)
            if pbar is not None:
                pbar.update(len(idx))
        start += len(its)
        objects[o] = {"n": len(its), "parts": {k: v / len(its) for k, v in sums.items()}}
    if pbar is not None:
        pbar.close()
    return {"split": ds.split, "scene_ids": list(scene_ids) if scene_ids else None,
            "n": len(ds.items), "objects": objects}


def mean_over_objects(side: dict, obj_ids) -> dict:
    """The plain mean over ``obj_ids`` of each loss part of ``side`` (a :func:`split_losses`
    result): the same objects with the same weights on both sides of the report, whatever
    their instance counts."""
    rows = [side["objects"][o]["parts"] for o in obj_ids]
    keys = set.intersection(*(set(r) for r in rows)) if rows else set()
    return {k: sum(r[k] for r in rows) / len(rows) for k in sorted(keys)}


def run(checkpoint, dataset=None, split: str = "test", scene_ids=None, refs=None,
        per_object: int = 32, batch: int = 16, device: str = "cpu", bar: bool = True) -> dict:
    """Both sides for ``checkpoint`` (a training checkpoint with its ``config``): the training
    split (the checkpoint's ``data.split``, all scenes) and the held-out ``split``
    (``scene_ids``); ``dataset`` / ``refs`` default to the checkpoint's."""
    import os

    from ..checkpoint import CheckpointError, load_checkpoint
    from ..config import from_dict
    from ..data.dataset import QueryCropDataset
    from ..model import MRPEConfig
    from ..train import TrainConfig, Trainer

    ck = load_checkpoint(checkpoint, map_location="cpu")
    if not ck.get("config"):
        raise CheckpointError(f"{checkpoint}: no 'config' (the training configuration); "
                              f"expected a checkpoint written by `python -m mrpe_dr.train`")
    cfg = from_dict(TrainConfig, ck["config"], src=f"{checkpoint}: config")
    if cfg.data.online:
        raise CheckpointError(f"{checkpoint}: trained on crops rendered on the fly "
                              f"(data.online=true): there are no training crops to measure")
    # the network as the checkpoint built it (model_config carries the values of options added
    # after it was written, see checkpoint.PRE_OPTION_VALUES)
    cfg.model = from_dict(MRPEConfig, ck["model_config"], f"{checkpoint}: model_config")
    cfg.data.dataset = str(dataset or cfg.data.dataset)
    cfg.data.refs = str(refs or ck.get("refs_dir") or cfg.data.refs)
    cfg.data.num_workers = 0
    cfg.device, cfg.variant, cfg.init_from, cfg.progress = device, "", "", False
    trainer = Trainer(cfg)            # keeps data.max_samples: the crops the run trained on
    if [int(o) for o in ck["obj_ids"]] != [int(o) for o in trainer.obj_ids]:
        raise CheckpointError(f"{checkpoint}: objects {ck['obj_ids']} differ from the dataset's "
                              f"{trainer.obj_ids} (pass the --dataset it was trained on)")
    try:
        trainer.model.load_state_dict(ck["model"])
    except RuntimeError as e:
        raise CheckpointError(f"{checkpoint}: weights do not fit its model_config: "
                              f"{str(e)[:300]}") from None
    trainer.model.to(trainer.device).eval()
    # the loss weights of the checkpoint's step (loss.pe_curriculum follows the progress)
    trainer.step, trainer.train_time = int(ck.get("step", 0)), float(ck.get("train_time_s", 0.0))
    train_ds = trainer.dataset
    train_ds.train = False            # the training crops without their augmentation
    held_ds = QueryCropDataset(cfg.data.dataset, split, trainer.obj_ids,
                               input_size=cfg.model.extractor.input_size,
                               min_visib_fract=cfg.data.min_visib_fract,
                               bbox_key=cfg.data.bbox_key, train=False)
    train = split_losses(trainer, train_ds, None, per_object, batch, bar)
    held = split_losses(trainer, held_ds, scene_ids, per_object, batch, bar)
    common = [o for o in train["objects"] if o in held["objects"]]
    train["all"], held["all"] = mean_over_objects(train, common), mean_over_objects(held, common)
    return {"checkpoint": str(checkpoint), "step": trainer.step,
            "dataset": cfg.data.dataset, "dataset_resolved": os.path.abspath(cfg.data.dataset),
            "refs": cfg.data.refs, "per_object": per_object, "n_iters": cfg.model.n_iters_train,
            "common_objects": common, "train": train, "held_out": held}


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
             f"`{tr['split']}` / held-out `{ho['split']}`{scenes} (ratio held-out / training); "
             f"the last row is the plain mean over the objects of both sides.",
             "", "| object | n | " + " | ".join(REPORT_KEYS) + " |",
             "|---|---|" + "---|" * len(REPORT_KEYS)]
    rows = [(str(o), tr["objects"].get(o), r) for o, r in ho["objects"].items()]
    common = rep["common_objects"]
    rows.append((f"mean of {len(common)}", {"n": sum(tr["objects"][o]["n"] for o in common),
                                             "parts": tr["all"]},
                 {"n": sum(ho["objects"][o]["n"] for o in common), "parts": ho["all"]}))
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
    p.add_argument("--device", default="cpu", choices=("cpu", "cuda"), help="default cpu")
    p.add_argument("--out", default=None, help="output folder (default <checkpoint dir>/losses_<split>)")
    a = p.parse_args(argv)
    from ..checkpoint import CheckpointError
    from ..config import ConfigError
    from ..data.bop import BopError
    from ..fsio import atomic_write_json, atomic_write_text
    from ..refs.store import RefsError

    if a.batch < 1:
        p.error("--batch must be >= 1")
    if a.per_object < 0:
        p.error("--per-object must be >= 0 (0: all instances)")
    out = Path(a.out) if a.out else Path(a.checkpoint).parent / f"losses_{a.split}"
    try:
        rep = run(a.checkpoint, a.dataset, a.split, a.scene_ids, a.refs, a.per_object, a.batch,
                  a.device)
        out.mkdir(parents=True, exist_ok=True)
        atomic_write_json(out / "losses.json", rep)
        text = format_report(rep)
        atomic_write_text(out / "losses.md", text + "\n")
    except (CheckpointError, BopError, ConfigError, RefsError, OSError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(text)
    print(f"\nwrote {out / 'losses.json'}, {out / 'losses.md'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
