"""`just demo`: the whole product on the embedded procedural objects, on a laptop CPU.

    python -m mrpe_dr.demo [--data data/demo] [--out runs/demo]
                           [--train-minutes M | --train-steps N] [--from-scratch] [key=value ...]

1. ``synth``: a BOP dataset of the procedural objects (``configs/demo/synth.yaml``: train_pbr +
   an LM-like and an LM-O-like test scene, 640x480, Mitsuba path tracer);
2. ``render-refs``: M=4 offline references per object (FPS over the training rotations);
3. ``train``: the CPU default network with the demo schedule (``configs/demo/train.yaml``): a
   budget of 15 minutes of training (``optim.time_budget_min``; the cosine runs over that time,
   so the demo fits in ~30 minutes on a slow CPU as on a fast one, a fast one just does more
   steps), ``optim.steps`` an upper bound; ``--train-minutes M`` changes the budget,
   ``--train-steps N`` trains exactly N steps on the step schedule instead;
4. ``eval``: MRPE and the PnP baseline on the LM-like scene and on the LM-O-like scene, with
   ground-truth boxes;
5. prints the metrics table and where ``report.md`` and the overlay pictures are.

With a shipped model (``mrpe_dr/weights/procedural9.pt``, :mod:`mrpe_dr.weights`; issue 29),
steps 3-5 become: write the shipped model as a checkpoint (``<out>/shipped/shipped.pt``, its
references the demo's), evaluate it on the two test scenes, **fine-tune** it on the demo's
training images for the demo's training budget (``init_from``; ``<out>/finetune``, the config
``<out>/finetune.yaml``: the demo's training config with the shipped model's network), evaluate
the fine-tuned model on the same scenes and print both side by side. ``--from-scratch`` keeps
the path above (random init, ``<out>/train``); without a shipped model the demo says so and
takes it. With other ``--synth-config`` / ``--train-config`` than the demo's (the ``bench-*``
recipes, which measure training) it always trains from random init. Trailing ``key=value``
arguments override the training config (``python -m mrpe_dr.train --help`` lists the keys), e.g.
``just bench-lm --out runs/bench_tail model.extractor.per_object=tail``.

Every stage resumes: rerunning the demo after an interruption (Ctrl-C: exit status 130)
continues where it stopped (the synthesizer skips finished images, references are reused when up
to date, training resumes from the checkpoint it writes when interrupted, evaluation skips
finished images).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

__all__ = ["eval_argv", "train_argv", "finetune_argv", "main", "INTERRUPTED"]

DEMO_SYNTH_CONFIG = "configs/demo/synth.yaml"
DEMO_TRAIN_CONFIG = "configs/demo/train.yaml"

INTERRUPTED = (130, -2)
"""Exit statuses of a stage stopped by Ctrl-C: 130 (the programs' own, ``cli_call``) and -2 (a
child process killed by SIGINT, as ``subprocess`` reports it)."""


def eval_argv(dataset, checkpoint, out, scene: int, *extra: str, vsd: bool = False,
              split: str = "test", config="configs/eval.yaml") -> list[str]:
    """Arguments of ``python -m mrpe_dr.eval`` for the demo's evaluation of one test scene:
    ground-truth boxes, VSD off unless ``vsd``; ``extra`` are more
    ``key=value`` overrides (e.g. ``method=pnp``). Shared by the demo, the ablations and the
    learning curves, so that their numbers are comparable."""
    return ["--config", str(config), "--dataset", str(dataset), "--split", split,
            "--checkpoint", str(checkpoint), "--out", str(out), f"scene_ids=[{int(scene)}]",
            f"vsd={'true' if vsd else 'false'}", *extra]


def train_argv(config, data, out, steps: int = 0, minutes: float = 0.0,
               overrides: tuple[str, ...] = ()) -> list[str]:
    """Arguments of ``python -m mrpe_dr.train`` for the demo: the config's time budget, or
    ``minutes`` of budget (``steps`` stays the config's upper bound), or exactly ``steps`` steps
    on the step schedule (the time budget off); then the user's ``key=value`` ``overrides``
    (last, so they win)."""
    argv = ["--config", str(config), f"out={Path(out) / 'train'}", f"data.dataset={data}",
            f"data.refs={Path(out) / 'refs'}"]
    if steps:
        argv += [f"optim.steps={int(steps)}", "optim.time_budget_min=0"]
    elif minutes:
        argv += [f"optim.time_budget_min={float(minutes)}"]
    return argv + list(overrides)


def _stage(name: str, fn, argv: list[str]) -> float:
    """Run one stage ``fn(argv) -> exit status``; returns its wall time (s). A failure ends the
    demo with a message; Ctrl-C (KeyboardInterrupt, or a status in :data:`INTERRUPTED`) ends it
    with status 130 and says that rerunning resumes."""
    print(f"\n=== {name}: {' '.join(argv)}", flush=True)
    t0 = time.time()
    try:
        rc = fn(argv)
    except KeyboardInterrupt:
        rc = INTERRUPTED[0]
    if rc in INTERRUPTED:
        print(f"\ndemo: stage '{name}' was interrupted; rerun `just demo` (same arguments) to "
              f"resume from there (finished work is kept)", file=sys.stderr, flush=True)
        raise SystemExit(130)
    if rc:
        raise SystemExit(f"demo: stage '{name}' failed (exit code {rc}); fix the error above and "
                         f"rerun `just demo` to continue from here")
    dt = time.time() - t0
    print(f"=== {name}: done in {dt / 60:.1f} min", flush=True)
    return dt


def _row(name: str, m: dict) -> str:
    f = lambda k: "-" if m.get(k) is None else f"{100 * m[k]:.1f}"
    return (f"| {name} | {f('add_s_0.02d')} | {f('add_s_0.05d')} | {f('add_s_0.1d')} | "
            f"{f('add_s_auc')} | {f('ar')} | {f('ar_vsd')} | {f('ar_mssd')} | {f('ar_mspd')} | "
            f"{1000 * m.get('time_per_object_s', float('nan')):.0f} |")


def finetune_argv(config, data, out, init_from, steps: int = 0, minutes: float = 0.0,
                  overrides: tuple[str, ...] = ()) -> list[str]:
    """Arguments of ``python -m mrpe_dr.train`` for the demo's fine-tuning of the shipped model:
    as :func:`train_argv` (the same budget and references), into ``<out>/finetune``, starting from
    the weights of ``init_from``."""
    argv = [f"out={Path(out) / 'finetune'}" if a.startswith("out=") else a
            for a in train_argv(config, data, out, steps, minutes, overrides)]
    return argv + [f"init_from={init_from}"]


def _shipped_checkpoint(out: Path, from_scratch: bool) -> Path | None:
    """The shipped model as a checkpoint file ``<out>/shipped/shipped.pt`` (references: the
    demo's, ``<out>/refs``), written once per shipped file; None (after one line saying why)
    for the from-scratch path. A shipped model that its checks refuse ends the demo."""
    if from_scratch:
        return None
    from . import weights

    if not weights.has_shipped():
        print(f"demo: no shipped model in this version ({weights.shipped_path()} is absent): "
              f"training from random init (as --from-scratch)", flush=True)
        return None
    try:
        ck = weights.load_shipped()
    except weights.ShippedModelError as e:
        raise SystemExit(f"demo: {e}\ndemo: run `just demo --from-scratch` to train from random "
                         f"init instead")
    path, stamp = out / "shipped" / "shipped.pt", out / "shipped" / "source.json"
    src = {"sha256": ck["shipped"]["sha256"], "refs_dir": str(out / "refs")}
    if not (path.is_file() and stamp.is_file() and json.loads(stamp.read_text()) == src):
        from .fsio import atomic_write_text

        weights.write_checkpoint(ck, path, out / "refs")
        atomic_write_text(stamp, json.dumps(src))
    side = ck["shipped"]
    print(f"demo: shipped model {ck['_path']} ({side.get('train_minutes', '?')} training minutes "
          f"on {side.get('cpu', '?')}, commit {str(side.get('git_commit'))[:12]}) -> {path}",
          flush=True)
    return path


def _finetune_config(train_config, shipped_ckpt: Path, out: Path) -> Path:
    """``<out>/finetune.yaml``: the demo's training config with the shipped model's network
    (``model``), so that ``init_from`` fits."""
    import yaml

    from .checkpoint import load_checkpoint

    cfg = yaml.safe_load(Path(train_config).read_text()) or {}
    cfg["model"] = json.loads(json.dumps(load_checkpoint(shipped_ckpt)["model_config"]))
    from .fsio import atomic_write_text

    p = out / "finetune.yaml"
    atomic_write_text(p, f"# written by `just demo`: {train_config} with the network of the shipped "
                         f"model (init_from)\n" + yaml.safe_dump(cfg, sort_keys=False))
    return p


def _table(rows, out: Path) -> None:
    print("\n| run | ADD(-S) 0.02d | 0.05d | 0.1d | AUC | AR | AR_VSD | AR_MSSD | AR_MSPD | ms/object |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for name, sub in rows:
        print(_row(name, json.loads((out / sub / "metrics.json").read_text())))


def _from_shipped(a, data: Path, out: Path, shipped: Path, times: dict, ev, train) -> tuple:
    """Evaluate the shipped model, fine-tune it, evaluate the fine-tuned one; print both."""
    scenes = [("LM-like", 1, "lm"), ("LM-O-like", 2, "lmo")]
    for label, scene, key in scenes:
        times[f"eval_shipped_{key}"] = _stage(
            f"eval (shipped model, {label})", ev.main,
            eval_argv(data, shipped, out / f"eval_shipped_{key}", scene, vsd=a.vsd))
    cfg = _finetune_config(a.train_config, shipped, out)
    times["finetune"] = _stage("fine-tune (from the shipped model)", train.main,
                               finetune_argv(cfg, data, out, shipped, a.train_steps, a.train_minutes,
                                             tuple(a.overrides)))
    tuned = out / "finetune" / "last.pt"
    for label, scene, key in scenes:
        times[f"eval_finetuned_{key}"] = _stage(
            f"eval (fine-tuned, {label})", ev.main,
            eval_argv(data, tuned, out / f"eval_finetuned_{key}", scene, vsd=a.vsd))
    rows = [(f"{who}, {label}", f"eval_{sub}_{key}") for label, _, key in scenes
            for who, sub in (("shipped model", "shipped"), ("fine-tuned", "finetuned"))]
    _table(rows, out)
    for label, _, key in scenes:
        s = json.loads((out / f"eval_shipped_{key}" / "metrics.json").read_text())
        f = json.loads((out / f"eval_finetuned_{key}" / "metrics.json").read_text())
        if s.get("add_s_0.1d") is not None and f.get("add_s_0.1d") is not None:
            print(f"ADD(-S) 0.1d {label}: shipped {100 * s['add_s_0.1d']:.1f}, fine-tuned "
                  f"{100 * f['add_s_0.1d']:.1f} ({100 * (f['add_s_0.1d'] - s['add_s_0.1d']):+.1f})")
    from . import weights

    print(f"shipped model: how it was trained and its own test numbers: {weights.sidecar_path()}")
    return [sub for _, sub in rows], out / "finetune"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m mrpe_dr.demo", description=__doc__.split("\n\n")[0],
                                 epilog=__doc__.split("\n\n", 1)[1],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", default="data/demo", help="dataset folder (default data/demo)")
    ap.add_argument("--out", default="runs/demo", help="refs, checkpoint and reports (default runs/demo)")
    ap.add_argument("--synth-config", default=DEMO_SYNTH_CONFIG)
    ap.add_argument("--train-config", default=DEMO_TRAIN_CONFIG,
                    help="with another --synth-config or --train-config than the demo's (the "
                         "bench-* recipes) the run trains from random init, as --from-scratch")
    budget = ap.add_mutually_exclusive_group()
    budget.add_argument("--train-minutes", type=float, default=0.0,
                        help="training budget in minutes (default: the config's, 15)")
    budget.add_argument("--train-steps", type=int, default=0,
                        help="train exactly this many steps instead (step schedule, no budget)")
    ap.add_argument("--vsd", action="store_true", help="also compute AR_VSD (slower)")
    ap.add_argument("--from-scratch", action="store_true",
                    help="train from random init even when a shipped model exists")
    ap.add_argument("overrides", nargs="*", metavar="key=value",
                    help="overrides of the training config, e.g. model.extractor.per_object=tail "
                         "(keys: python -m mrpe_dr.train --help)")
    a = ap.parse_args(argv)
    if a.train_steps < 0 or a.train_minutes < 0:
        ap.error("--train-steps and --train-minutes must be positive")
    bad = [o for o in a.overrides if "=" not in o or o.startswith("=")]
    if bad:
        ap.error(f"expected key=value training overrides, got {bad}")

    from . import eval as ev
    from . import train
    from .refs.__main__ import main as refs_main
    from .synth.__main__ import main as synth_main

    data, out = Path(a.data), Path(a.out)
    # the benchmark recipes (bench-lm, bench-one, ...) run this program with their own configs:
    # they measure training, so they train from random init
    own = (a.synth_config, a.train_config) != (DEMO_SYNTH_CONFIG, DEMO_TRAIN_CONFIG)
    shipped = _shipped_checkpoint(out, a.from_scratch or own)  # before the long stages
    times = {}
    times["synth"] = _stage("synth", synth_main, ["--config", a.synth_config, f"out_dir={data}"])
    times["refs"] = _stage("render-refs", refs_main, ["--config", "configs/refs.yaml", f"dataset={data}",
                                                       f"out={out / 'refs'}"])
    if shipped is not None:
        subs, train_dir = _from_shipped(a, data, out, shipped, times, ev, train)
    else:
        subs, train_dir = _from_scratch(a, data, out, times, ev, train)
    print("\nwall time: " + ", ".join(f"{k} {v / 60:.1f} min" for k, v in times.items())
          + f"; total {sum(times.values()) / 60:.1f} min")
    for sub in subs:
        print(f"report: {out / sub / 'report.md'}   overlays: {out / sub / 'overlays.png'}")
    print(f"training curves: {train_dir / 'loss.png'}")
    return 0


def _from_scratch(a, data: Path, out: Path, times: dict, ev, train) -> tuple:
    """Train from random init, evaluate MRPE and the PnP baseline; print the table."""
    tr = train_argv(a.train_config, data, out, a.train_steps, a.train_minutes, tuple(a.overrides))
    times["train"] = _stage("train", train.main, tr)
    ckpt = out / "train" / "last.pt"
    runs = [("MRPE, LM-like", "eval_lm", 1, []),
            ("MRPE, LM-O-like", "eval_lmo", 2, []),
            ("PnP baseline, LM-like", "eval_lm_pnp", 1, ["method=pnp"]),
            ("PnP baseline, LM-O-like", "eval_lmo_pnp", 2, ["method=pnp"])]
    for name, sub, scene, extra in runs:
        times[sub] = _stage(f"eval ({name})", ev.main,
                            eval_argv(data, ckpt, out / sub, scene, *extra, vsd=a.vsd))
    _table([(name, sub) for name, sub, _, _ in runs], out)
    m = json.loads((out / "eval_lm" / "metrics.json").read_text())
    if m.get("stages"):
        print("\nstages (ADD(-S) 0.1d, LM-like): " + ", ".join(f"{k} {100 * v:.1f}" for k, v in m["stages"].items()))
    return [sub for _, sub, _, _ in runs], out / "train"


if __name__ == "__main__":
    sys.exit(main())
