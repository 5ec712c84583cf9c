"""Where does a training step's time go? torch.profiler + FLOP count of the real training step.

    python bench/profile_step.py [--dataset data/demo --refs runs/demo/refs]
        [--config configs/demo/train.yaml] [--steps 3] [--rows 25] [key=value ...]
    just profile-step

Builds the real :class:`mrpe_dr.train.Trainer` (the same data, renderer, model and loss as
``just train``), runs ``--warmup`` steps, then:

1. counts the floating-point operations of one whole step (forward + backward, every torch op;
   :class:`torch.utils.flop_counter.FlopCounterMode`, which counts convolutions, matmuls and
   their gradients: 2 FLOPs per multiply-add) per module, and divides by the batch size;
2. profiles ``--steps`` steps with :mod:`torch.profiler` and prints the ops with the largest self
   CPU time, and the step time from the trainer's own clock;
3. reports the GFLOP/s reached (counted FLOPs / median step time).

The last line is one JSON object (``s_per_step``, ``samples_per_s``, ``gflop_per_sample``,
``gflop_per_s``, ``top_ops``). Run it with the machine otherwise idle.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import mrpe_dr  # noqa: E402,F401


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter,
                                 epilog=__doc__.split("\n\n", 1)[1])
    ap.add_argument("--config", default="configs/demo/train.yaml")
    ap.add_argument("--dataset", default="data/demo")
    ap.add_argument("--refs", default="runs/demo/refs")
    ap.add_argument("--warmup", type=int, default=3)
    ap.add_argument("--steps", type=int, default=3, help="profiled steps (default 3)")
    ap.add_argument("--rows", type=int, default=25, help="ops listed (default 25)")
    ap.add_argument("overrides", nargs="*", help="TrainConfig key=value overrides")
    a = ap.parse_args(argv)
    if not Path(a.dataset, "models", "models_info.json").exists() or not Path(a.refs, "refs.json").exists():
        print(f"profile_step: needs a dataset ({a.dataset}) and its references ({a.refs}); make "
              f"them with `just demo` (or `just synth` + `just render-refs`)", file=sys.stderr)
        return 2
    import torch
    from torch.profiler import ProfilerActivity, profile
    from torch.utils.flop_counter import FlopCounterMode

    from mrpe_dr.config import load_config
    from mrpe_dr.train import TrainConfig, Trainer
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from learning_speed import cpu_name

    out = tempfile.mkdtemp(prefix="profile_step_")
    cfg = load_config(TrainConfig, a.config, [f"out={out}", f"data.dataset={a.dataset}",
                                              f"data.refs={a.refs}", "progress=false", "resume=false",
                                              "optim.steps=1000000", "ckpt_every=1000000"] + a.overrides)
    tr = Trainer(cfg)
    tr.model.train()
    it = iter(tr.loader(0))
    for _ in range(a.warmup):
        tr.train_step(next(it))
        tr.step += 1
    # 1. FLOPs of one step
    batch = next(it)
    fc = FlopCounterMode(display=False, depth=2)
    with fc:
        tr.train_step(batch)
    tr.step += 1
    flops = fc.get_total_flops()
    per_module = {k: v for k, v in fc.get_flop_counts().items() if k.count(".") <= 1}
    # 2. profile
    times = []
    with profile(activities=[ProfilerActivity.CPU], record_shapes=False) as prof:
        for _ in range(a.steps):
            b = next(it)
            t0 = time.perf_counter()
            tr.train_step(b)
            times.append(time.perf_counter() - t0)
            tr.step += 1
    # plain steps, without the profiler's overhead, for the throughput
    plain = []
    for _ in range(max(3, a.steps)):
        t0 = time.perf_counter()
        b = next(it)
        tr.train_step(b)
        plain.append(time.perf_counter() - t0)
        tr.step += 1
    step = statistics.median(plain)
    bs = cfg.optim.batch_size
    ka = prof.key_averages()
    rows = sorted(ka, key=lambda e: e.self_cpu_time_total, reverse=True)[:a.rows]
    total_self = sum(e.self_cpu_time_total for e in ka) or 1.0
    print(f"machine: {cpu_name()}, {os.cpu_count()} cores, torch threads {torch.get_num_threads()}")
    print(f"config: {a.config} {' '.join(a.overrides)}; batch {bs}, input "
          f"{cfg.model.extractor.input_size}, M={tr.refs.n_refs}, n_iters_train={cfg.model.n_iters_train}")
    print(f"\nFLOPs of one step (forward + backward), per sample: {flops / bs / 1e9:.2f} GFLOP")
    for k, v in sorted(per_module.items(), key=lambda kv: -sum(kv[1].values())):
        tot = sum(v.values())
        if tot:
            print(f"  {k:<32} {tot / bs / 1e9:7.3f} GFLOP/sample  {tot / flops:6.1%}")
    print(f"\ntop ops by self CPU time ({a.steps} profiled steps)")
    print(f"{'op':<48} {'self ms/step':>12} {'share':>7} {'calls/step':>10}")
    top = []
    for e in rows:
        ms = e.self_cpu_time_total / 1000.0 / a.steps
        print(f"{e.key[:48]:<48} {ms:12.1f} {e.self_cpu_time_total / total_self:7.1%} "
              f"{e.count / a.steps:10.0f}")
        top.append({"op": e.key, "self_ms_per_step": round(ms, 2),
                    "share": round(e.self_cpu_time_total / total_self, 4)})
    gflops = flops / step / 1e9
    print(f"\nstep {step:.3f} s (median of {len(plain)} unprofiled steps), {bs / step:.1f} samples/s, "
          f"{gflops:.1f} GFLOP/s reached")
    print(json.dumps({"s_per_step": round(step, 4), "samples_per_s": round(bs / step, 2),
                      "gflop_per_sample": round(flops / bs / 1e9, 3), "gflop_per_s": round(gflops, 1),
                      "batch_size": bs, "cpu": cpu_name(), "top_ops": top[:10]}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
