"""Train / eval modes of parts of the network: BatchNorm frozen inside a training run, and a part in
eval mode for a block (the frozen extractor of the heads tail) with every submodule's mode put
back after it."""

from __future__ import annotations

from contextlib import contextmanager

import torch

__all__ = ["freeze_batchnorm", "eval_mode"]


def freeze_batchnorm(model: torch.nn.Module) -> int:
    """Put every BatchNorm layer of ``model`` in eval mode (normalise with the running statistics
    and leave them as they are; the affine weights still train); the number of such layers.
    Call after ``model.train()``, which undoes it."""
    bns = [m for m in model.modules() if isinstance(m, torch.nn.modules.batchnorm._BatchNorm)]
    for m in bns:
        m.eval()
    return len(bns)


@contextmanager
def eval_mode(module: torch.nn.Module):
    """Within the block ``module`` is in eval mode; after it, every submodule has the mode it
    had before (``module.train()`` would undo a :func:`freeze_batchnorm`)."""
    modes = [(m, m.training) for m in module.modules()]
    module.eval()
    try:
        yield module
    finally:
        for m, mode in modes:
            m.training = mode
