"""Does ``torch.compile`` speed up the CPU-default extractor's training step? (issue 15, throughput)

    python bench/compile_extractor.py [--mode default|reduce-overhead|max-autotune] [--steps 12]

The CPU-default extractor (9 classes, 128x128 input), batch 16, under the training's compute
settings (bf16 autocast where the CPU has it, else fp32; channels_last), one step = forward, an L1
on G plus the E and mask outputs, backward, AdamW. Eager and ``torch.compile`` run in the same
process on the same inputs; prints the median s/step of each (after 2 warm-up steps), the first
compiled step (the compile time) and the ratio eager / compiled (> 1: compiling pays).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import torch

from mrpe_dr.model.extractor import ExtractorConfig, FeatureExtractor
from mrpe_dr.model.precision import resolve_precision


def _model(precision: str) -> FeatureExtractor:
    torch.manual_seed(0)
    m = FeatureExtractor(ExtractorConfig(n_objects=9))
    m.to(memory_format=torch.channels_last)
    m.channels_last, m.precision = True, precision
    return m


def _time(model, fwd, x, obj, target, steps: int) -> tuple[float, float]:
    """(first step s, median s/step of steps 3..n)."""
    opt = torch.optim.AdamW(model.parameters(), 1e-3)
    ts = []
    for _ in range(steps):
        t0 = time.perf_counter()
        out = fwd(x, obj)
        loss = (out["G"] - target).abs().mean() + out["E"].mean() + out["mask"].mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        ts.append(time.perf_counter() - t0)
    return ts[0], statistics.median(ts[2:])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    ap.add_argument("--mode", default="default", help="torch.compile mode (default: inductor's default)")
    ap.add_argument("--steps", type=int, default=12, help="steps per variant (the first 2 are warm-up)")
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0: leave as is)")
    a = ap.parse_args(argv)
    if a.steps < 3:
        ap.error("--steps must be >= 3 (two warm-up steps, then the timed ones)")
    if a.threads:
        torch.set_num_threads(a.threads)
    precision = resolve_precision("auto", torch.device("cpu"))
    g = torch.Generator().manual_seed(0)
    x = torch.rand(16, 3, 128, 128, generator=g)
    obj = torch.randint(0, 9, (16,), generator=g)
    target = torch.rand(16, 30, 64, 64, generator=g) * 2 - 1
    m = _model(precision)
    _, eager = _time(m, m, x, obj, target, a.steps)
    m2 = _model(precision)
    compiled = torch.compile(m2, mode=None if a.mode == "default" else a.mode)
    first, comp = _time(m2, compiled, x, obj, target, a.steps)
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from learning_speed import cpu_name

    print(f"cpu: {cpu_name()}, torch threads {torch.get_num_threads()}, "
          f"precision {precision}")
    print(f"eager    median {eager:.4f} s/step")
    print(f"compiled median {comp:.4f} s/step (first step {first:.1f} s, mode {a.mode})")
    print(f"ratio eager/compiled {eager / comp:.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
