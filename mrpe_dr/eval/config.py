"""The configuration of ``python -m mrpe_dr.eval``: :class:`EvalConfig`, :class:`EvalError`, the
``--help`` text and the metric keys."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

from ..data.bop.files import MM_PER_M
from ..geometry.encoding import GATE_AMPLITUDE
from ..render import Variant

MM = MM_PER_M
"""Millimetres per metre: the scorer's unit (BOP files) per the network's (metres)."""
METRIC_KEYS = ("add_s_0.02d", "add_s_0.05d", "add_s_0.1d", "add_s_auc", "ar_vsd", "ar_mssd",
               "ar_mspd", "ar", "num_targets", "num_estimates")


class EvalError(ValueError):
    """The evaluation cannot run as configured (the message says why and what to change)."""


@dataclass
class EvalConfig:
    """Evaluation on a BOP test split (model mode or results mode)."""

    dataset: str = ""
    """BOP dataset root (models/, <split>/, test_targets_bop19.json); required."""
    split: str = "test"
    """Split folder to evaluate."""
    out: str = ""
    """Output folder; required."""
    checkpoint: str = ""
    """Model mode: the training checkpoint to run (exclusive with 'results')."""
    results: str = ""
    """Results mode: a BOP19 results CSV to score (exclusive with 'checkpoint')."""
    detections: str = ""
    """BOP/COCO detections json; empty: ground-truth boxes (bbox_visib), see bbox_jitter."""
    method: Literal["mrpe", "pnp"] = "mrpe"
    """mrpe: the full method; pnp: PnP-RANSAC on the decoded G_q (coordinate-regression baseline)."""
    refs_dir: str = ""
    """References folder; empty: the checkpoint's refs_dir."""
    obj_ids: list[int] = field(default_factory=list)
    """Evaluate only these objects (targets of other objects are dropped); empty: all."""
    scene_ids: list[int] = field(default_factory=list)
    """Evaluate only these scenes; empty: all."""
    max_images: int = field(default=0, metadata={"min": 0})
    """Evaluate only the first N target images (sorted by scene, image); 0: all."""
    n_iters: int = field(default=4, metadata={"min": 0})
    """Single-reference refinement iterations at test time (paper: 2 saturate; up to 4)."""
    crop_scale: float = field(default=1.5, metadata={"min": 1.0})
    """Zoom-in crop side relative to max(w, h) of the box."""
    bbox_jitter: float = field(default=0.0, metadata={"min": 0.0, "max": 0.5})
    """GT boxes only: relative jitter of centre and size (0: exact bbox_visib)."""
    det_per_target: int = field(default=-1, metadata={"min": -1})
    """Detections kept per target object and image, best score first: -1: inst_count, 0: all."""
    seed: int = 0
    """Seed of the box jitter."""
    n_overlays: int = field(default=8, metadata={"min": 0})
    """Number of images with GT (green) / estimate (red) contour overlays."""
    vsd: bool = True
    """Compute AR_VSD (needs depth/; renders every estimate and GT: slow on big splits)."""
    vsd_delta: float = field(default=15.0, metadata={"min": 0.0})
    """VSD misalignment tolerance delta in mm (BOP: 15)."""
    max_sym_disc_step: float = field(default=0.01, metadata={"min": 1e-4})
    """Discretisation step of continuous symmetries for MSSD/MSPD (BOP: 0.01)."""
    pnp_reproj_px: float = field(default=1.0, metadata={"min": 0.0})
    """PnP baseline: RANSAC inlier threshold in pixels of the 64x64 crop."""
    pnp_iterations: int = field(default=150, metadata={"min": 1})
    """PnP baseline: RANSAC iterations."""
    pnp_min_amplitude: float = field(default=GATE_AMPLITUDE, metadata={"min": 0.0, "max": 1.0})
    """PnP baseline, PE features: decode a frequency only where its (sin, cos) amplitude is at
    least this (the chain stops at the first weaker one; 0: decode every frequency)."""
    resume: bool = True
    """Model mode: skip the images already in out/progress.jsonl (false: start over)."""
    device: str = "cpu"
    """Torch device of the network (cpu, cuda, cuda:N)."""
    variant: Variant = "llvm_ad_rgb"
    """Mitsuba variant of the renderer (llvm_ad_rgb on CPU, cuda_ad_rgb)."""
    warmup: bool = True
    """Model mode: one untimed estimate before the first image (JIT compilation, allocations)."""
    threads: int = field(default=0, metadata={"min": 0})
    """torch.set_num_threads for the network; 0: torch's default."""
    progress: bool = True
    """Show a progress bar."""

    def validate(self) -> None:
        import re

        if not re.fullmatch(r"cpu|cuda(:\d+)?", self.device):
            raise ValueError(f"key 'device': expected cpu, cuda or cuda:N, got {self.device!r}")
        if self.checkpoint and self.results:
            raise ValueError("keys 'checkpoint' and 'results' are exclusive: give a checkpoint "
                             "to run the model, or a results CSV to score")


ESTIMATOR_KEYS = ("device", "variant", "n_iters", "crop_scale", "method", "pnp_reproj_px",
                  "pnp_iterations", "pnp_min_amplitude")
"""The keys of :class:`EvalConfig` that configure the estimator itself (the rest say what to run
it on and what to write); ``mrpe_dr.predict`` uses them too, so it gives eval's poses."""


def estimator_kwargs(cfg: EvalConfig) -> dict:
    """The keyword arguments of :meth:`mrpe_dr.infer.estimator.PoseEstimator.from_checkpoint` that come
    from the config (:data:`ESTIMATOR_KEYS`)."""
    return {k: getattr(cfg, k) for k in ESTIMATOR_KEYS}


DESCRIPTION = """\
Pose estimation on a BOP test split with MRPE, BOP results CSV, metrics, timings, overlays.

model mode:    python -m mrpe_dr.eval --dataset DIR --split test --checkpoint CKPT --out OUT
                   [--detections FILE] [--method mrpe|pnp] [key=value ...]
results mode:  python -m mrpe_dr.eval --dataset DIR --split test --results FILE.csv --out OUT

Both write OUT/results.csv (BOP19; time = wall time of the image), OUT/metrics.json (BOP19
AR_VSD/AR_MSSD/AR_MSPD/AR, ADD(-S) at 0.02/0.05/0.1 d and its AUC, per object, per-stage ADD(-S),
timings per stage), OUT/report.md (readable tables), OUT/config.yaml (resolved config), overlay
PNGs (GT contour green, estimate red) in OUT/overlays/ and the contact sheet OUT/overlays.png.

Boxes: --detections FILE (BOP/COCO json list of {scene_id, image_id, category_id, score, bbox});
without it the ground-truth bbox_visib of the targets are used (bbox_jitter=0.1 perturbs them);
the report says which. A rerun with the same --out resumes (resume=false starts over).
The options --dataset ... --method set the config keys of the same name (they win over
key=value). Exit status: 0 done, 2 bad input (message on stderr).

examples:
  python -m mrpe_dr.eval --dataset data/synth --checkpoint runs/train/last.pt --out runs/eval/a
  python -m mrpe_dr.eval --dataset data/synth --checkpoint runs/train/last.pt --out runs/eval/b \\
      --method pnp n_overlays=4
  python -m mrpe_dr.eval --dataset data/synth --results other_method.csv --out runs/eval/c vsd=false
"""

