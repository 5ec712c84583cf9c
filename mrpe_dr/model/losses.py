"""MRPE training objective (paper, "Objective Function"; DESIGN point 7).

    L = lambda (L_G + L_E + L_M) + sum_i L_P(candidate i) + sum_k L_P(refined pose k),  lambda = 20

Feature terms (all at 64x64):

* ``L_G`` = masked L1 of ``G_q`` against the ground-truth ``G_gt``; the mask is the ground-truth
  **modal** mask. Normalisation: sum over the batch of ``|G_q - G_gt|`` on masked pixels divided by
  (number of masked pixels in the batch x channels), i.e. the mean absolute error per supervised
  pixel and channel (a batch without a visible pixel gives 0).
* ``L_E`` = the same masked L1 of ``E_q`` against ``|G_q - G_gt|`` computed elementwise (per
  channel) with ``G_q`` detached (the error target must not pull ``G_q``).
* ``L_M`` = mean L1 over all pixels of the modal mask plus that of the amodal mask (probabilities
  against {0,1} targets).

Pose terms: the DProST grid loss (:func:`mrpe_dr.geometry.grid_loss`, 4x4x2 grid on the rays of
the 64x64 crop ``K_q``, in diameter units, plus ``| |t_gt| - |t| |`` / diameter), summed over the
M candidates and over the refined poses, averaged over the batch.

Symmetric objects: pass ``sym_R`` (B,S,3,3) and optionally ``sym_t`` (B,S,3) metres, the object
symmetry transforms ``x -> R_s x + t_s`` of each sample (BOP ``get_symmetry_transformations``
with continuous symmetries discretised; include the identity; pad a shorter set by repeating the
identity). Every pose is then compared with each symmetric ground truth
``(R_gt R_s, R_gt t_s + t_gt)`` and the smallest grid loss is kept (min over S, per pose).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from ..geometry import grid_loss, symmetric_poses
from .extractor import FEATURE_SIZE

__all__ = ["LossConfig", "masked_l1", "feature_losses", "feature_objective", "pose_loss",
           "mrpe_loss", "MRPELoss", "pe_frequency_weights", "pe_channel_weights", "per_frequency_l1"]


@dataclass
class LossConfig:
    """Weights of the MRPE objective."""

    lambda_feat: float = 20.0
    """lambda, weight of L_G + L_E + L_M (paper: 20)."""
    w_candidates: float = 1.0
    """Weight of the summed grid losses of the M multi-reference candidates."""
    w_refined: float = 1.0
    """Weight of the summed grid losses of the refined poses."""
    grid_n_xy: int = 4
    """Grid lattice per side (paper: 4)."""
    grid_n_z: int = 2
    """Grid points per ray (paper: 2)."""
    pe_freq_weights: tuple[float, ...] | None = None
    """Feature 'pe': weight of each frequency 2^0..2^(N-1) in L_G and L_E (N values); None: all 1
    (the paper)."""
    sym_canonical: bool = False
    """Symmetric objects: supervise L_G with the coordinates rendered at the canonical member of
    the ground-truth pose's symmetry class (the one closest to the camera axes,
    :func:`mrpe_dr.geometry.canonical_symmetric_pose`), a function of the image; False: at the
    ground-truth pose itself (the paper, which leaves the ambiguity to E_q)."""
    pe_curriculum: float = 0.0
    """Feature 'pe': coarse-to-fine curriculum, the share of training over which the frequencies
    2^1..2^(N-1) are ramped in one after the other (2^0 from the start; see
    :func:`pe_frequency_weights`); 0: off (the paper)."""

    def __post_init__(self) -> None:
        if self.pe_freq_weights is not None:
            self.pe_freq_weights = tuple(float(w) for w in self.pe_freq_weights)

    def validate(self) -> None:
        if self.lambda_feat < 0 or self.w_candidates < 0 or self.w_refined < 0:
            raise ValueError("keys 'lambda_feat', 'w_candidates', 'w_refined' must be >= 0")
        if self.pe_freq_weights is not None and (min(self.pe_freq_weights, default=0) < 0
                                                 or sum(self.pe_freq_weights) <= 0):
            raise ValueError("key 'pe_freq_weights': need non-negative weights, not all 0")
        if not 0.0 <= self.pe_curriculum <= 1.0:
            raise ValueError(f"key 'pe_curriculum': expected a share in [0, 1], got {self.pe_curriculum}")
        if self.grid_n_xy < 1 or self.grid_n_z < 1:
            raise ValueError("keys 'grid_n_xy', 'grid_n_z' must be >= 1")


def masked_l1(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor,
              weight: torch.Tensor | None = None) -> torch.Tensor:
    """Mean |pred - target| over masked pixels and channels: (B,C,H,W),(B,C,H,W),(B,1,H,W) -> ().

    ``sum(mask * |pred - target|) / (C * sum(mask))`` (0 when the mask is empty). With channel
    weights ``weight`` (C,): ``sum(mask * w_c |pred - target|) / (sum(w) * sum(mask))``, the
    weighted mean (equal to the plain one for equal weights).
    """
    m = mask.to(pred.dtype)
    d = (pred - target).abs()
    if weight is None:
        return (m * d).sum() / (m.sum() * pred.shape[1]).clamp_min(1.0)
    w = weight.to(pred).reshape(1, -1, 1, 1)
    return (m * d * w).sum() / (m.sum() * w.sum()).clamp_min(1e-12)


def pe_frequency_weights(n_freqs: int, progress: float = 1.0, curriculum: float = 0.0,
                         base=None) -> torch.Tensor:
    """Weights (n_freqs,) of the PE frequencies 2^0..2^(N-1) at a share ``progress`` of training.

    Without a curriculum (``curriculum = 0``) they are ``base`` (default all 1). With one,
    frequency 2^k (k >= 1) is ramped in linearly over its own slot of the first ``curriculum``
    share of training: ``w_k = base_k * clamp(p (N - 1) / curriculum - (k - 1), 0, 1)``, so 2^1
    goes 0 -> 1 while ``p`` goes 0 -> curriculum / (N - 1), then 2^2, ...; every weight is full
    from ``p = curriculum`` on; 2^0 is always full (coarse-to-fine PE, as in BARF / Nerfies).
    """
    b = torch.ones(n_freqs) if base is None else torch.as_tensor(base, dtype=torch.float32)
    if b.shape != (n_freqs,):
        raise ValueError(f"pe_freq_weights: need {n_freqs} values (one per frequency), got {tuple(b.shape)}")
    if curriculum <= 0 or n_freqs == 1:
        return b.clone().float()
    k = torch.arange(n_freqs, dtype=torch.float32)
    ramp = (float(progress) * (n_freqs - 1) / curriculum - (k - 1)).clamp(0.0, 1.0)
    ramp[0] = 1.0
    return (b * ramp).float()


def pe_channel_weights(freq_weights: torch.Tensor, dim: int = 3) -> torch.Tensor:
    """Per-channel weights (2 dim N,) of a PE image from per-frequency ones (N,), in the channel
    layout of :func:`mrpe_dr.geometry.positional_encoding` (2 dim channels per frequency)."""
    return freq_weights.repeat_interleave(2 * dim)


def _frequency_abs_sums(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor, n_freqs: int,
                        who: str) -> tuple[torch.Tensor, torch.Tensor]:
    """Masked absolute errors summed per crop and PE frequency (B, n_freqs), and per crop the
    number of masked pixel-channels of one frequency (B,): the two halves of every PE L1 here."""
    B, C = pred.shape[:2]
    if C % n_freqs:
        raise ValueError(f"{who}: {C} channels are not {n_freqs} frequencies")
    m = mask.to(pred.dtype)
    d = (m * (pred - target).abs()).sum(dim=(2, 3)).view(B, n_freqs, -1).sum(dim=2)
    return d, m.sum(dim=(1, 2, 3)) * (C // n_freqs)


def per_frequency_l1(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor,
                     n_freqs: int) -> torch.Tensor:
    """Unweighted masked L1 per PE frequency: (B,C,H,W), (B,C,H,W), (B,1,H,W) -> (n_freqs,).

    The channels are frequency-major (C/N per frequency, the layout of
    :func:`mrpe_dr.geometry.positional_encoding`); entry k is :func:`masked_l1` over the channels
    of 2^k, so the mean of the entries is the unweighted L_G whatever ``pe_freq_weights`` says.
    """
    d, n = _frequency_abs_sums(pred, target, mask, n_freqs, "per_frequency_l1")
    return d.sum(dim=0) / n.sum().clamp_min(1.0)


def instance_frequency_l1(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor,
                          n_freqs: int) -> torch.Tensor:
    """Masked L1 per crop and PE frequency: (B,C,H,W), (B,C,H,W), (B,1,H,W) -> (B, n_freqs).

    Entry (b, k) is crop b's mean over its own masked pixels and the C/N channels of 2^k (0 for a
    crop without a masked pixel): what eval-features averages over an object's crops (an
    instance-weighted mean), where :func:`per_frequency_l1` weighs every pixel of the batch alike.
    """
    d, n = _frequency_abs_sums(pred, target, mask, n_freqs, "instance_frequency_l1")
    return d / n[:, None].clamp_min(1.0)


def feature_losses(G: torch.Tensor, E: torch.Tensor, mask_visib: torch.Tensor, mask: torch.Tensor,
                   G_gt: torch.Tensor, mask_visib_gt: torch.Tensor, mask_gt: torch.Tensor,
                   G_weight: torch.Tensor | None = None):
    """``(L_G, L_E, L_M)`` (three scalars) from predictions and 64x64 targets.

    G, E, G_gt (B,C_g,64,64); mask_visib, mask (B,1,64,64) probabilities; mask_visib_gt, mask_gt
    (B,1,64,64) in {0,1} (modal, amodal); ``G_weight`` (C_g,) optional channel weights of L_G and
    L_E (:func:`masked_l1`).
    """
    L_G = masked_l1(G, G_gt, mask_visib_gt, G_weight)
    L_E = masked_l1(E, (G.detach() - G_gt).abs(), mask_visib_gt, G_weight)
    L_M = (mask_visib - mask_visib_gt.to(mask_visib)).abs().mean() + \
        (mask - mask_gt.to(mask)).abs().mean()
    return L_G, L_E, L_M


def pose_loss(R: torch.Tensor, t: torch.Tensor, R_gt: torch.Tensor, t_gt: torch.Tensor,
              K: torch.Tensor, diameter, crop_size: float = FEATURE_SIZE,
              sym_R: torch.Tensor | None = None, sym_t: torch.Tensor | None = None,
              n_xy: int = 4, n_z: int = 2) -> torch.Tensor:
    """Grid loss of poses against the (closest symmetric) ground truth.

    R (B,*P,3,3), t (B,*P,3) with any extra pose dims P (e.g. M candidates); R_gt (B,3,3),
    t_gt (B,3), K (B,3,3) crop intrinsics, diameter float or (B,) metres; sym_R (B,S,3,3),
    sym_t (B,S,3) optional. Returns (B,*P).
    """
    B = R.shape[0]
    extra = R.dim() - 3
    if sym_R is None:
        sym_R = torch.eye(3, dtype=R.dtype, device=R.device).expand(B, 1, 3, 3)
    if sym_t is None:
        sym_t = torch.zeros(sym_R.shape[:-1], dtype=R.dtype, device=R.device)
    R_gts, t_gts = symmetric_poses(R_gt, t_gt, sym_R, sym_t)  # (B,S,3,3), (B,S,3)

    def per_pose(x, tail):  # (B, ...) -> (B, 1.. (extra), S or 1, *tail)
        return x.reshape(B, *([1] * extra), -1, *tail)

    diam = torch.as_tensor(diameter, dtype=R.dtype, device=R.device)
    if diam.dim() == 1:
        diam = diam.reshape(B, *([1] * (extra + 1)))
    L = grid_loss(R[..., None, :, :], t[..., None, :], per_pose(R_gts, (3, 3)), per_pose(t_gts, (3,)),
                  per_pose(K, (3, 3)), crop_size, diam, n_xy, n_z)  # (B,*P,S)
    return L.min(dim=-1).values


def mrpe_loss(out: dict, target: dict, cfg: LossConfig | None = None,
              sym_R: torch.Tensor | None = None, sym_t: torch.Tensor | None = None):
    """Total loss and its parts.

    Args:
        out: the :class:`~mrpe_dr.model.mrpe.MRPE` output dict (G, E, mask_visib, mask, R_c, t_c,
            refined).
        target: ``G`` (B,C_g,64,64) (``MRPE.encode(coords_gt, mask_gt)``), ``mask_visib``,
            ``mask`` (B,1,64,64), ``R`` (B,3,3), ``t`` (B,3) metres, ``K`` (B,3,3) of the 64x64
            crop, ``diameter`` (B,) metres; optionally ``G_weight`` (C_g,), channel weights of L_G
            and L_E (the PE frequency weights / curriculum).
        sym_R, sym_t: optional symmetry transforms, see the module docstring.
    Returns:
        ``(total (), parts)`` with parts a dict of floats: L_G, L_E, L_M, feat (= lambda x sum),
        pose_candidates, pose_refined, and one ``pose_refined_k`` per iteration, total.
    """
    cfg = cfg or LossConfig()
    feat, (L_G, L_E, L_M) = _weighted_feature_losses(out, target, cfg)
    kw = dict(diameter=target["diameter"], crop_size=FEATURE_SIZE, sym_R=sym_R, sym_t=sym_t,
              n_xy=cfg.grid_n_xy, n_z=cfg.grid_n_z)
    L_c = pose_loss(out["R_c"], out["t_c"], target["R"], target["t"], target["K"], **kw)
    pose_c = L_c.sum(dim=1).mean()
    parts = {}
    pose_r = feat.new_zeros(())
    for k, (R_k, t_k) in enumerate(out["refined"]):
        L_k = pose_loss(R_k, t_k, target["R"], target["t"], target["K"], **kw).mean()
        parts[f"pose_refined_{k + 1}"] = float(L_k.detach())
        pose_r = pose_r + L_k
    total = feat + cfg.w_candidates * pose_c + cfg.w_refined * pose_r
    parts.update(L_G=float(L_G.detach()), L_E=float(L_E.detach()), L_M=float(L_M.detach()),
                 feat=float(feat.detach()), pose_candidates=float(pose_c.detach()),
                 pose_refined=float(pose_r.detach()), total=float(total.detach()))
    return total, parts


def _weighted_feature_losses(ext: dict, target: dict, cfg: LossConfig):
    """``(lambda (L_G + L_E + L_M), (L_G, L_E, L_M))`` of the extractor's output ``ext``."""
    L_G, L_E, L_M = feature_losses(ext["G"], ext["E"], ext["mask_visib"], ext["mask"], target["G"],
                                   target["mask_visib"], target["mask"], target.get("G_weight"))
    return cfg.lambda_feat * (L_G + L_E + L_M), (L_G, L_E, L_M)


def feature_objective(ext: dict, target: dict, cfg: LossConfig | None = None):
    """The feature part ``lambda (L_G + L_E + L_M)`` of :func:`mrpe_loss` alone, for training the
    extractor by itself (:func:`feature_losses` gives the three terms).

    ``ext``: the extractor's output (G, E, mask_visib, mask); ``target``: as for :func:`mrpe_loss`
    (only G, mask_visib, mask and the optional G_weight are used). Returns ``(total (), parts)``
    with the keys of :func:`mrpe_loss` (the pose parts 0).
    """
    cfg = cfg or LossConfig()
    feat, (L_G, L_E, L_M) = _weighted_feature_losses(ext, target, cfg)
    parts = dict(L_G=float(L_G.detach()), L_E=float(L_E.detach()), L_M=float(L_M.detach()),
                 feat=float(feat.detach()), pose_candidates=0.0, pose_refined=0.0,
                 total=float(feat.detach()))
    return feat, parts


class MRPELoss:
    """``MRPELoss(cfg)(out, target, sym_R=None, sym_t=None) -> (total, parts)``; see :func:`mrpe_loss`."""

    def __init__(self, cfg: LossConfig | None = None):
        self.cfg = cfg or LossConfig()
        self.cfg.validate()

    def __call__(self, out: dict, target: dict, sym_R=None, sym_t=None):
        return mrpe_loss(out, target, self.cfg, sym_R, sym_t)

    def features_only(self, ext: dict, target: dict):
        """:func:`feature_objective` with this loss's weights."""
        return feature_objective(ext, target, self.cfg)
