"""`just train`: the MRPE training program (CPU by default; torchrun for DistributedDataParallel).

    python -m mrpe_dr.train --config configs/train.yaml data.dataset=data/procedural ...
    torchrun --nproc_per_node 2 -m mrpe_dr.train --config configs/train.yaml ...

One step: a batch of zoom-in query crops (dynamic zoom-in + colour jitter in the dataset) ->
GT coordinates and amodal masks rendered for the whole batch with one Mitsuba
:class:`~mrpe_dr.render.FeatureRenderer` call at the 64x64 crop intrinsics -> occlusion
augmentation (paste another sample's object; modal mask shrinks, amodal kept) -> the MRPE forward
(extractor, multi-reference head + Algorithm 1 over the M offline references, medoid,
``n_iters_train`` single-reference iterations with F_m rendered by Mitsuba) -> loss (lambda
(L_G + L_E + L_M) + grid losses of every candidate and refined pose) -> AdamW, cosine schedule.

Reproducibility and resume: the data order is a pure function of ``(seed, epoch)`` and every
augmentation of ``(seed, epoch, index)`` or ``(seed, step)``, so ``resume`` from the atomic
checkpoint ``<out>/last.pt`` (model, optimizer, scheduler, step; written every ``ckpt_every``
steps, at the end, and on Ctrl-C or SIGTERM at the step it stopped at) continues exactly where an
uninterrupted run would be. Outputs in ``out``: ``config.yaml``, ``log.jsonl`` (one line per
logged step), ``loss.png``, ``last.pt`` and, with ``snapshot_every``, the weights at every that
many steps in ``snapshots/`` (for learning curves). ``run.json`` is the run's identity (the
config but for :data:`RESUMABLE_KEYS`, the digest of the dataset's annotations, the references'
index): resuming with another one is refused, and ``.run.lock`` keeps a second trainer out of the
folder (:mod:`mrpe_dr.runs`).

Scale-out: under ``torchrun`` (``WORLD_SIZE > 1``) the model is wrapped in
DistributedDataParallel (gloo on CPU, nccl on CUDA); each rank takes its own slice of every
global batch and renders its own F_m; rank 0 writes logs and checkpoints.

Modules: ``config`` (the configs), ``schedule`` (data order, learning rate and augmentation
seeds as functions of the step), ``trainer`` (:class:`Trainer`), ``optim`` (AdamW's groups,
fused kernel, gradient clipping), ``modes`` (frozen BatchNorm, a part in eval mode), ``log``
(``log.jsonl`` and ``loss.png``); this one has the command line (:func:`main`).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch.distributed as dist

from .. import runs
from ..config import ConfigError, add_config_args, load_config
from ..data import bop
from ..runs import cli_call
from .config import RESUMABLE_KEYS, AugConfig, DataConfig, OptimConfig, TrainConfig
from .schedule import EPOCH_SEED_STRIDE, OCCLUSION_SEED_STRIDE, StepSampler, lr_factor, lr_lambda
from .trainer import Trainer

__all__ = ["DataConfig", "AugConfig", "OptimConfig", "TrainConfig", "Trainer", "main",
           "StepSampler", "lr_factor", "lr_lambda", "RESUMABLE_KEYS", "EPOCH_SEED_STRIDE",
           "OCCLUSION_SEED_STRIDE"]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m mrpe_dr.train", description=__doc__.split("\n\n")[0])
    add_config_args(ap, TrainConfig, "configs/train.yaml")
    args = ap.parse_args(argv)
    from ..checkpoint import CheckpointError
    from ..refs.store import RefsError
    from ..synth.config import SynthError

    trainer = None

    def go():
        nonlocal trainer
        cfg = load_config(TrainConfig, args.config, args.overrides)
        trainer = Trainer(cfg)
        return trainer.run()

    rc, last = cli_call(go, (ConfigError, bop.BopError, RefsError, CheckpointError,
                             runs.RunError, SynthError), "train")
    if rc:
        return rc
    cfg = trainer.cfg
    if trainer.rank == 0:
        print(json.dumps({k: v for k, v in last.items() if not k.startswith("t_")}))
        print(f"checkpoint: {Path(cfg.out) / 'last.pt'}")
    if trainer.distributed:
        dist.destroy_process_group()
    return 0
