"""`just demo`: the whole product on the embedded procedural objects, on a laptop CPU.

    python -m mrpe_dr.demo [--data data/demo] [--out runs/demo]
                           [--train-minutes M | --train-steps N]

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

__all__ = ["eval_argv", "train_argv", "main", "INTERRUPTED"]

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


def train_argv(config, data, out, steps: int = 0, minutes: float = 0.0) -> list[str]:
    """Arguments of ``python -m mrpe_dr.train`` for the demo: the config's time budget, or
    ``minutes`` of budget (``steps`` stays the config's upper bound), or exactly ``steps`` steps
    on the step schedule (the time budget off)."""
    argv = ["--config", str(config), f"out={Path(out) / 'train'}", f"data.dataset={data}",
            f"data.refs={Path(out) / 'refs'}"]
    if steps:
        argv += [f"optim.steps={int(steps)}", "optim.time_budget_min=0"]
    elif minutes:
        argv += [f"optim.time_budget_min={float(minutes)}"]
    return argv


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


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m mrpe_dr.demo", description=__doc__.split("\n\n")[0],
                                 epilog=__doc__.split("\n\n", 1)[1],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", default="data/demo", help="dataset folder (default data/demo)")
    ap.add_argument("--out", default="runs/demo", help="refs, checkpoint and reports (default runs/demo)")
    ap.add_argument("--synth-config", default="configs/demo/synth.yaml")
    ap.add_argument("--train-config", default="configs/demo/train.yaml")
    budget = ap.add_mutually_exclusive_group()
    budget.add_argument("--train-minutes", type=float, default=0.0,
                        help="training budget in minutes (default: the config's, 15)")
    budget.add_argument("--train-steps", type=int, default=0,
                        help="train exactly this many steps instead (step schedule, no budget)")
    ap.add_argument("--vsd", action="store_true", help="also compute AR_VSD (slower)")
    a = ap.parse_args(argv)
    if a.train_steps < 0 or a.train_minutes < 0:
        ap.error("--train-steps and --train-minutes must be positive")

    from . import eval as ev
    from . import train
    from .refs.__main__ import main as refs_main
    from .synth.__main__ import main as synth_main

    data, out = Path(a.data), Path(a.out)
    times = {}
    times["synth"] = _stage("synth", synth_main, ["--config", a.synth_config, f"out_dir={data}"])
    times["refs"] = _stage("render-refs", refs_main, ["--config", "configs/refs.yaml", f"dataset={data}",
                                                       f"out={out / 'refs'}"])
    tr = train_argv(a.train_config, data, out, a.train_steps, a.train_minutes)
    times["train"] = _stage("train", train.main, tr)
    ckpt = out / "train" / "last.pt"
    runs = [("MRPE, LM-like", "eval_lm", 1, []),
            ("MRPE, LM-O-like", "eval_lmo", 2, []),
            ("PnP baseline, LM-like", "eval_lm_pnp", 1, ["method=pnp"]),
            ("PnP baseline, LM-O-like", "eval_lmo_pnp", 2, ["method=pnp"])]
    for name, sub, scene, extra in runs:
        times[sub] = _stage(f"eval ({name})", ev.main,
                            eval_argv(data, ckpt, out / sub, scene, *extra, vsd=a.vsd))
    print("\n| run | ADD(-S) 0.02d | 0.05d | 0.1d | AUC | AR | AR_VSD | AR_MSSD | AR_MSPD | ms/object |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for name, sub, _, _ in runs:
        m = json.loads((out / sub / "metrics.json").read_text())
        print(_row(name, m))
    m = json.loads((out / "eval_lm" / "metrics.json").read_text())
    if m.get("stages"):
        print("\nstages (ADD(-S) 0.1d, LM-like): " + ", ".join(f"{k} {100 * v:.1f}" for k, v in m["stages"].items()))
    print("\nwall time: " + ", ".join(f"{k} {v / 60:.1f} min" for k, v in times.items())
          + f"; total {sum(times.values()) / 60:.1f} min")
    for _, sub, _, _ in runs:
        print(f"report: {out / sub / 'report.md'}   overlays: {out / sub / 'overlays.png'}")
    print(f"training curves: {out / 'train' / 'loss.png'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
