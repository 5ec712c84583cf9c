"""What a training step sees, as pure functions of the seed and the step: the data order
(:class:`StepSampler`), the learning rate (:func:`lr_factor`: linear warm-up, then a cosine over
the steps or over the time budget) and the seeds of the per-step augmentations. A run resumed at
step ``s`` sees exactly what an uninterrupted one would."""

from __future__ import annotations

import math

import torch

from .config import OptimConfig

__all__ = ["EPOCH_SEED_STRIDE", "OCCLUSION_SEED_STRIDE", "StepSampler", "lr_factor", "lr_lambda",
           "occlusion_generator"]


EPOCH_SEED_STRIDE = 100003
"""The data order of epoch ``e`` is the permutation seeded by ``seed * EPOCH_SEED_STRIDE + e``."""
OCCLUSION_SEED_STRIDE = 1000003
"""The occlusion paste of step ``s`` on rank ``r`` of ``world`` is seeded by
``seed * OCCLUSION_SEED_STRIDE + s * world + r``."""


def occlusion_generator(seed: int, step: int, world: int = 1, rank: int = 0) -> torch.Generator:
    """The generator of the occlusion paste of ``step`` on ``rank`` of ``world``."""
    return torch.Generator().manual_seed(seed * OCCLUSION_SEED_STRIDE + step * world + rank)


class StepSampler(torch.utils.data.Sampler):
    """Batches of ``(index, epoch)`` for steps ``start..steps-1``; rank ``r`` of ``world`` takes
    its slice of each global batch. The permutation of an epoch is seeded by ``(seed, epoch)``."""

    def __init__(self, n: int, batch: int, steps: int, start: int = 0, seed: int = 0,
                 rank: int = 0, world: int = 1):
        self.n, self.batch, self.steps, self.start = n, batch, steps, start
        self.seed, self.rank, self.world = seed, rank, world
        self.per_epoch = max(1, n // (batch * world))

    def __len__(self) -> int:
        return max(0, self.steps - self.start)

    def __iter__(self):
        perm, cur = None, -1
        for s in range(self.start, self.steps):
            epoch, b = divmod(s, self.per_epoch)
            if epoch != cur:
                g = torch.Generator().manual_seed(self.seed * EPOCH_SEED_STRIDE + epoch)
                perm, cur = torch.randperm(self.n, generator=g), epoch
            base = (b * self.world + self.rank) * self.batch
            idx = perm[(base + torch.arange(self.batch)) % self.n]
            yield [(int(i), epoch) for i in idx]


def lr_factor(cfg: OptimConfig, step: int, time_frac: float | None = None) -> float:
    """Learning rate / ``cfg.lr`` at ``step``: linear warm-up over ``warmup_steps``, then a cosine
    from 1 to ``min_lr_ratio``; its progress is the step's share of ``steps - warmup_steps``, or,
    when ``time_frac`` (the elapsed share of the time budget, in [0, 1]) is given, that share."""
    if step < cfg.warmup_steps:
        return (step + 1) / (cfg.warmup_steps + 1)
    if time_frac is None:
        p = min(1.0, (step - cfg.warmup_steps) / max(1, cfg.steps - cfg.warmup_steps))
    else:
        p = min(1.0, max(0.0, float(time_frac)))
    return cfg.min_lr_ratio + (1 - cfg.min_lr_ratio) * 0.5 * (1 + math.cos(math.pi * p))


def lr_lambda(cfg: OptimConfig):
    """``step -> lr_factor(cfg, step)`` for ``LambdaLR`` (the step-based schedule)."""
    return lambda step: lr_factor(cfg, step)
