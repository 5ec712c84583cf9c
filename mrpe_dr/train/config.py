"""The configs of `just train` (:mod:`mrpe_dr.train`): one dataclass per part, one docstring line
under each field; yaml in ``configs/`` plus ``key=value`` overrides make them (:mod:`mrpe_dr.config`)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal, Optional

from ..model import MRPEConfig
from ..model.losses import LossConfig
from ..render import Variant

__all__ = ["DataConfig", "AugConfig", "OptimConfig", "TrainConfig", "RESUMABLE_KEYS"]


@dataclass
class DataConfig:
    """Where the training data and the offline references are."""

    dataset: str = "data/procedural"
    """BOP dataset folder (models/, train split)."""
    split: str = "train_pbr"
    """Training split."""
    refs: str = ""
    """Offline references folder (`just render-refs` output); empty: <dataset>/refs."""
    obj_ids: Optional[tuple[int, ...]] = None
    """Objects to train on; None: all objects of models_info.json."""
    min_visib_fract: float = 0.2
    """Skip training instances less visible than this."""
    bbox_key: Literal["bbox_visib", "bbox_obj"] = "bbox_visib"
    """Box the zoom-in is built from (bbox_visib: what a detector sees)."""
    num_workers: int = field(default=1, metadata={"min": 0})
    """DataLoader worker processes (0: load in the main process; workers are spawned)."""
    image_cache_mb: float = field(default=2048.0, metadata={"min": 0.0})
    """Decoded training images kept in memory by the data loader (MB, per worker; 0: decode every
    time). A 640x480 image is 0.9 MB: the demo's 500 images fit in 460 MB."""
    max_samples: int = field(default=0, metadata={"min": 0})
    """Use only the first N training instances (0: all); for overfitting checks."""
    online: bool = False
    """Render every training crop on the fly in a fresh scene drawn from the dataset's
    synth_config.yaml (mrpe_dr.synth.online; needs a `just synth` dataset); False: crops of the
    offline split."""
    online_spp: int = field(default=0, metadata={"min": 0})
    """Online rendering: samples per pixel of a crop (0: the dataset's render.spp)."""
    online_threads: int = field(default=0, metadata={"min": 0})
    """Online rendering: Dr.Jit threads in the process that renders (0: Dr.Jit's default)."""


@dataclass
class AugConfig:
    """Augmentations; each can be switched off for the ablations."""

    occlusion: bool = True
    """Occlusion augmentation: paste another batch sample's object over the query."""
    occlusion_prob: float = field(default=0.5, metadata={"min": 0.0, "max": 1.0})
    """Chance that a sample gets an occluder."""
    dzi: bool = True
    """Dynamic zoom-in: jitter the crop centre and scale."""
    dzi_shift: float = 0.15
    """Largest centre shift, fraction of the box size."""
    dzi_scale: float = 0.15
    """Largest relative change of the crop size."""
    color: bool = True
    """Colour jitter (brightness, contrast, gains, saturation, gamma)."""
    color_strength: float = 1.0
    """Colour jitter strength."""


@dataclass
class OptimConfig:
    """AdamW with linear warm-up and cosine annealing (paper: lr 2e-4)."""

    lr: float = 2e-4
    """Peak learning rate."""
    weight_decay: float = 1e-4
    """AdamW weight decay."""
    steps: int = field(default=3000, metadata={"min": 1})
    """Training steps."""
    batch_size: int = field(default=16, metadata={"min": 1})
    """Samples per step and rank."""
    warmup_steps: int = field(default=100, metadata={"min": 0})
    """Linear warm-up steps."""
    min_lr_ratio: float = 0.01
    """Final learning rate of the cosine, relative to lr."""
    grad_clip: float = 10.0
    """Clip the gradient norm to this (0: off)."""
    grad_clip_per_part: bool = False
    """Clip the extractor's and the pose heads' gradient norms to `grad_clip` each on its own
    instead of together. On bench-lm the heads' median norm is ~34 against the extractor's ~7:
    clipped together, the heads set the extractor's factor from step to step (median 0.29).
    With `model.heads_detach_features` the extractor then trains exactly as on the feature
    losses alone (docs/results.md, fifteenth step). The log has both norms."""
    heads_lr_mult: float = field(default=1.0, metadata={"min": 1e-6})
    """The pose heads' learning rate as a multiple of `lr` (their own AdamW parameter group; the
    warm-up and cosine scale both groups alike). 1: one group, as the paper. On the bench at 3000
    steps the multi-reference head, not the feature, holds the asymmetric poses at 0 %: with the
    ground-truth feature its rotations are as random (docs/results.md, seventeenth step)."""
    fused: bool = True
    """AdamW's fused kernel (torch's ``fused=True``: one vectorised pass per tensor instead of a
    dozen element-wise ops): the same update up to float rounding; on 2 CPU cores 11 instead of
    29 ms per bench-lm step (~1 % of the step). False: torch's default implementation. A
    resumed run may change it."""
    extractor_warmup: float = field(default=0.0, metadata={"min": 0.0, "max": 1.0})
    """Share of training (of `steps`, or of the time budget) that trains the extractor alone on
    the feature losses lambda (L_G + L_E + L_M) before the joint training; the pose heads are
    not run then (cheaper steps). 0: joint training from the start (the paper)."""
    heads_tail: float = field(default=0.0, metadata={"min": 0.0, "max": 1.0})
    """Share of training at the end (of `steps`, or of the time budget) that trains the pose
    heads alone on a frozen extractor: it runs in eval mode (BatchNorm statistics kept) without
    gradient, so a step skips the extractor's backward pass and update. Where the feature has
    stopped improving and the heads have not (bench-lm, docs/results.md, eighteenth step), the
    rest of the budget buys more head steps; at the end of one schedule they run at its low
    rates, warm-started (`init_from`, `heads_tail=1`) at a fresh one. 0: off, joint training to
    the end (the paper)."""
    time_budget_min: float = field(default=0.0, metadata={"min": 0.0})
    """Train for this many minutes of step wall time (kept across resumes) and run the warm-up +
    cosine schedule over that time instead of over `steps` (which stays an upper bound); 0: off.
    For comparisons at equal wall-clock (bench/learning_speed.py)."""

    def validate(self) -> None:
        if self.extractor_warmup + self.heads_tail > 1.0:
            raise ValueError(f"optim.extractor_warmup ({self.extractor_warmup}) + optim.heads_tail "
                             f"({self.heads_tail}) must be <= 1: the extractor-alone start and the "
                             "heads-alone end may not overlap")


@dataclass
class TrainConfig:
    """`just train`."""

    out: str = "runs/train"
    """Output folder (config.yaml, log.jsonl, loss.png, last.pt)."""
    data: DataConfig = field(default_factory=DataConfig)
    """Training data."""
    model: MRPEConfig = field(default_factory=MRPEConfig)
    """The network (model.extractor.n_objects is set from the data)."""
    loss: LossConfig = field(default_factory=LossConfig)
    """Loss weights."""
    aug: AugConfig = field(default_factory=AugConfig)
    """Augmentations."""
    optim: OptimConfig = field(default_factory=OptimConfig)
    """Optimiser and schedule."""
    seed: int = 0
    """Seed of the initialisation, data order and augmentations."""
    device: Literal["cpu", "cuda"] = "cpu"
    """Torch device; cuda also selects Mitsuba's cuda_ad_rgb variant unless `variant` is set."""
    variant: Literal["", Variant] = ""
    """Mitsuba variant; empty: llvm_ad_rgb on cpu, cuda_ad_rgb on cuda."""
    threads: int = field(default=0, metadata={"min": 0})
    """torch.set_num_threads (0: torch's default)."""
    sym_step: float = 0.05
    """Discretisation step (rad) of continuous symmetries for the symmetric grid loss."""
    log_every: int = field(default=10, metadata={"min": 1})
    """Steps between log lines."""
    ckpt_every: int = field(default=100, metadata={"min": 1})
    """Steps between checkpoints."""
    snapshot_every: int = field(default=0, metadata={"min": 0})
    """Also keep the weights (no optimiser state) every this many steps as
    <out>/snapshots/step_NNNNNN.pt, for learning curves (bench/learning_curve.py); 0: off."""
    resume: bool = True
    """Continue from <out>/last.pt when it exists."""
    init_from: str = ""
    """Start from the model weights of this checkpoint (optimiser and schedule fresh; a shared
    extractor is expanded into the per-object parts of ``model.extractor.per_object``, each a copy
    of the layers it replaces); ignored when resuming from <out>/last.pt. Empty: random init."""
    freeze_bn: bool = False
    """BatchNorm layers normalise with their running statistics and keep them (eval mode) while
    their affine weights train: for warm-starts, and for per-object parts (``per_object=
    'extractor'``) whose BatchNorm sees only an object's ~2 rows of a batch. False: batch
    statistics (the paper)."""
    progress: bool = True
    """Show a progress bar."""


RESUMABLE_KEYS = ("out", "resume", "progress", "threads", "device", "variant", "log_every",
                  "ckpt_every", "snapshot_every", "optim.steps", "optim.time_budget_min",
                  "optim.fused", "data.num_workers", "data.image_cache_mb")
"""Config keys that a resumed run may change (the rest is the run's identity, in run.json)."""
