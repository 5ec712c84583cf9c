"""AdamW's update of the whole network: torch's default implementation against its fused kernel.

    python bench/optimizer_step.py [--config configs/bench/train_long.yaml] [--steps 25]

The network of ``--config`` (the pose heads and the extractor, 9 object classes) gets random
gradients; three AdamW copies (the default for-loop, ``foreach``, and ``fused`` as
``optim.fused`` sets it) update their own copy of the weights in turn, in the same process.
Prints the median ms per update of each (after 3 warm-up updates), the ratio default / fused,
and the largest weight difference between fused and default after all updates (float rounding
only). Run it with the machine otherwise idle.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from mrpe_dr.config import load_config  # noqa: E402
from mrpe_dr.model.mrpe import MRPE  # noqa: E402
from mrpe_dr.runs import cpu_name  # noqa: E402
from mrpe_dr.train import TrainConfig  # noqa: E402
from mrpe_dr.train.optim import set_adamw_fused  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    ap.add_argument("--config", default=str(ROOT / "configs/bench/train_long.yaml"),
                    help="training config whose network is updated (default: the long run's)")
    ap.add_argument("--steps", type=int, default=25, help="updates per variant (3 of them warm-up)")
    a = ap.parse_args(argv)
    if a.steps < 4:
        ap.error("--steps must be >= 4 (three warm-up updates, then the timed ones)")
    cfg = load_config(TrainConfig, a.config, [])
    cfg.model.extractor.n_objects = 9
    variants = {}
    for name in ("default", "foreach", "fused"):
        torch.manual_seed(0)
        model = MRPE(cfg.model)
        g = torch.Generator().manual_seed(1)
        for p in model.parameters():  # empty_like: the parameter's strides (channels_last
            # convs), as autograd gives them; the fused kernel reads a grad of other strides wrongly
            p.grad = torch.empty_like(p).normal_(generator=g) * 1e-3
        opt = torch.optim.AdamW(model.parameters(), lr=cfg.optim.lr, weight_decay=cfg.optim.weight_decay,
                                foreach=True if name == "foreach" else None)
        if name != "foreach":
            set_adamw_fused(opt, name == "fused")  # what the trainer does with optim.fused
        variants[name] = (model, opt)
    times = {k: [] for k in variants}
    for _ in range(a.steps):
        for k, (_, opt) in variants.items():
            t0 = time.perf_counter()
            opt.step()
            times[k].append(time.perf_counter() - t0)
    params = list(variants["default"][0].parameters())
    print(f"cpu: {cpu_name()}, torch threads {torch.get_num_threads()}; {a.config}: "
          f"{sum(p.numel() for p in params) / 1e6:.2f} M parameters in {len(params)} tensors")
    med = {k: statistics.median(v[3:]) for k, v in times.items()}
    for k, m in med.items():
        print(f"{k:<8} median {m * 1000:7.1f} ms per update")
    print(f"ratio default / fused {med['default'] / med['fused']:.2f}")
    w = {k: torch.cat([p.detach().flatten() for p in m.parameters()]) for k, (m, _) in variants.items()}
    print(f"after {a.steps} updates: max |fused - default| {float((w['fused'] - w['default']).abs().max()):.2e}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
