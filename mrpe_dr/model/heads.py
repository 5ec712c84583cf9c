"""Pose heads (paper, "Pose Refinement"): 3 conv, 2 FC, FC branches for 6D rotation and v_xyz.

A head sees the concatenation of the query feature and a reference feature at 64x64:

* multi-reference head: ``concat(F_q, F_r)`` with ``F_q = [G_q, E_q, I_q, M_q-, M_q+]``
  (``2 C_g + 5`` = 12N+5 channels for PE) and ``F_r = [G_r, I_r, M_r-, M_r+]`` (``C_g + 5`` =
  6N+5): ``multi_reference_channels(C_g) = 3 C_g + 10``;
* single-reference head: ``concat(F_q, F_m)`` with ``F_m = [G_m, M_m-, M_m+]`` (``C_g + 2``, no
  image): ``single_reference_channels(C_g) = 3 C_g + 7``.

Architecture: three 3x3 stride-2 convs (64 -> 32 -> 16 -> 8 px), each GroupNorm + ReLU; flatten;
two FC, each followed by ``fc_activation`` (LeakyReLU(0.1) by default, ReLU as before); two FC
branches, ``v_rot`` (6) and ``v_xyz`` (3).

Why not ReLU in the FC layers (the paper does not name the activation): the first FC has a
fan-in of 128 x 8 x 8 = 8192 non-negative inputs (CPU widths; 16384 with the paper's), so one
AdamW step (every weight moves by ~lr in the sign of its gradient) shifts a unit's pre-activation
by up to lr x sum(x), the same way for every sample; at lr 1e-3 a few such steps push a unit
below zero for all inputs, and a ReLU unit then never gets a gradient again. Measured (bench-one,
CPU recipe): all 256 first-FC units of the single-reference head dead by step 500, so refinement
returned a constant update for every input; the multi-reference head kept 28 of 256. A leaky
unit keeps a gradient (and Adam's normalised step does not care that it is 10x smaller), so it
can come back.

The branches' last layers are zero-initialised and ``v_rot = IDENTITY_6D + branch``, so at
initialisation every head predicts exactly the identity rotation and ``v_xyz = 0`` ("no
update"): the MRPE candidates then equal the references transferred by Algorithm 1 and
refinement leaves the pose unchanged. (Zero output weights mean the layers below get no gradient
on the very first step; the output layers do, so training moves off the zero point at once, as
with zero-initialised residual branches.)
"""

from __future__ import annotations

import typing
from dataclasses import dataclass
from typing import Literal

import torch
import torch.nn as nn
import torch.nn.functional as F

from ..config import check_choices
from ..geometry import IDENTITY_6D
from .extractor import FEATURE_SIZE
from .precision import compute_scope

FcActivation = Literal["leaky_relu", "relu"]
"""Type of :attr:`PoseHeadConfig.fc_activation`."""
FC_ACTIVATIONS = typing.get_args(FcActivation)
"""Its choices."""
LEAKY_SLOPE = 0.1
"""Negative slope of the 'leaky_relu' FC activation."""

__all__ = ["FC_ACTIVATIONS", "PoseHeadConfig", "PoseHead", "multi_reference_channels",
           "single_reference_channels", "query_feature", "reference_feature", "render_feature"]


@dataclass
class PoseHeadConfig:
    """Pose head widths (both heads use the same ones)."""

    conv_widths: tuple[int, ...] = (64, 128, 128)
    """Channels of the three 3x3 stride-2 convs (64 -> 32 -> 16 -> 8 px)."""
    fc_dims: tuple[int, ...] = (256, 256)
    """Widths of the two shared FC layers."""
    groups: int = 8
    """GroupNorm groups after each conv (must divide every conv width)."""
    fc_activation: FcActivation = "leaky_relu"
    """Activation after each of the two FC layers: 'leaky_relu' (slope 0.1; units cannot die)
    or 'relu' (what every checkpoint before this option used)."""

    def __post_init__(self) -> None:
        self.conv_widths = tuple(int(x) for x in self.conv_widths)
        self.fc_dims = tuple(int(x) for x in self.fc_dims)

    def validate(self) -> None:
        if len(self.conv_widths) != 3 or min(self.conv_widths) < 1:
            raise ValueError("key 'conv_widths': need 3 positive values")
        if len(self.fc_dims) != 2 or min(self.fc_dims) < 1:
            raise ValueError("key 'fc_dims': need 2 positive values")
        check_choices(self)
        if self.groups < 1 or any(c % self.groups for c in self.conv_widths):
            raise ValueError(f"key 'groups': {self.groups} must divide every conv width {self.conv_widths}")

    @classmethod
    def paper(cls) -> "PoseHeadConfig":
        """Wider heads for the GPU configs."""
        return cls(conv_widths=(128, 256, 256), fc_dims=(512, 256), groups=16)


def multi_reference_channels(geo_channels: int) -> int:
    """Input channels of the multi-reference head: (2C_g + 5) + (C_g + 5)."""
    return 3 * geo_channels + 10


def single_reference_channels(geo_channels: int) -> int:
    """Input channels of the single-reference head: (2C_g + 5) + (C_g + 2)."""
    return 3 * geo_channels + 7


def query_feature(G: torch.Tensor, E: torch.Tensor, image64: torch.Tensor, mask_visib: torch.Tensor,
                  mask: torch.Tensor) -> torch.Tensor:
    """``F_q = [G_q, E_q, I_q, M_q-, M_q+]``: (B,C_g,..),(B,C_g,..),(B,3,..),(B,1,..),(B,1,..) -> (B,2C_g+5,H,W)."""
    return torch.cat((G, E, image64, mask_visib, mask), dim=1)


def reference_feature(G: torch.Tensor, image64: torch.Tensor, mask_visib: torch.Tensor,
                      mask: torch.Tensor) -> torch.Tensor:
    """``F_r = [G_r, I_r, M_r-, M_r+]`` -> (..., C_g+5, H, W) (channel dim -3)."""
    return torch.cat((G, image64, mask_visib, mask), dim=-3)


def render_feature(G: torch.Tensor, mask_visib: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """``F_m = [G_m, M_m-, M_m+]`` -> (B, C_g+2, H, W)."""
    return torch.cat((G, mask_visib, mask), dim=1)


class PoseHead(nn.Module):
    """``forward(x (B, in_channels, 64, 64)) -> (v_rot (B,6), v_xyz (B,3))``; identity at init."""

    def __init__(self, in_channels: int, cfg: PoseHeadConfig | None = None,
                 feature_size: int = FEATURE_SIZE):
        super().__init__()
        cfg = cfg or PoseHeadConfig()
        cfg.validate()
        self.cfg = cfg
        self.in_channels = in_channels
        self.feature_size = feature_size
        layers: list[nn.Module] = []
        c = in_channels
        for w in cfg.conv_widths:
            layers += [nn.Conv2d(c, w, 3, stride=2, padding=1, bias=False), nn.GroupNorm(cfg.groups, w),
                       nn.ReLU(inplace=True)]
            c = w
        self.convs = nn.Sequential(*layers)
        side = feature_size
        for _ in cfg.conv_widths:
            side = (side + 1) // 2
        f1, f2 = cfg.fc_dims

        def act() -> nn.Module:
            if cfg.fc_activation == "relu":
                return nn.ReLU(inplace=True)
            return nn.LeakyReLU(LEAKY_SLOPE, inplace=True)

        self.fc = nn.Sequential(nn.Flatten(), nn.Linear(c * side * side, f1), act(),
                                nn.Linear(f1, f2), act())
        self.rot = nn.Linear(f2, 6)
        self.xyz = nn.Linear(f2, 3)
        for lin in (self.rot, self.xyz):
            nn.init.zeros_(lin.weight)
            nn.init.zeros_(lin.bias)
        self.register_buffer("identity_6d", torch.tensor(IDENTITY_6D), persistent=False)

    precision: str = "fp32"
    """Resolved compute precision, 'fp32' or 'bf16' (:mod:`mrpe_dr.model.precision`; set by MRPE)."""
    channels_last: bool = False
    """Run the convolutions in NHWC memory order (set by MRPE, with the weights converted)."""

    def forward(self, x: torch.Tensor, refs: torch.Tensor | None = None,
                r_index: torch.Tensor | None = None,
                yq: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """``x`` (B, in_channels, 64, 64) -> (v_rot (B,6), v_xyz (B,3)); with ``refs``
        (B,M,C_r,64,64) (or distinct ones and ``r_index``), ``x`` is the query part only and the
        result is :meth:`forward_pairs` ``(x, refs, r_index, yq)``."""
        if refs is not None:
            return self.forward_pairs(x, refs, r_index, yq)
        if x.shape[1] != self.in_channels or x.shape[-1] != self.feature_size \
                or x.shape[-2] != self.feature_size:
            raise ValueError(f"PoseHead expects (B,{self.in_channels},{self.feature_size},"
                             f"{self.feature_size}), got {tuple(x.shape)}")
        with compute_scope(self.precision, x.device):
            return self._out(self.fc(self.convs(self.prepare(x))))

    def prepare(self, x: torch.Tensor) -> torch.Tensor:
        """``x`` in the compute dtype and memory format of the convolutions, in one copy (none
        when it is already there): bfloat16 under ``precision='bf16'`` (what autocast would
        cast it to anyway), NHWC with ``channels_last``. Prepare a tensor that several calls
        consume once, and hand them the result."""
        dtype = torch.bfloat16 if self.precision == "bf16" and x.is_floating_point() else x.dtype
        fmt = torch.channels_last if self.channels_last and x.dim() == 4 else torch.preserve_format
        return x.to(dtype=dtype, memory_format=fmt)

    def query_conv(self, q: torch.Tensor) -> torch.Tensor:
        """The query channels' share of the first conv: ``conv_q(q)``, q (B,C_q,H,W) ->
        (B,C_1,H/2,W/2) in the compute precision; :meth:`forward_pairs` takes it as ``yq`` when
        the same query meets several reference parts (the refinement iterations)."""
        conv0 = self.convs[0]
        with compute_scope(self.precision, q.device):
            return F.conv2d(self.prepare(q), conv0.weight[:, :q.shape[1]], stride=conv0.stride,
                            padding=conv0.padding)

    def forward_pairs(self, q: torch.Tensor, r: torch.Tensor, r_index: torch.Tensor | None = None,
                      yq: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """``forward(concat(q, r_i))`` for every pair of a query and its M references, without
        building the concatenation: q (B,C_q,H,W), r (B,M,C_r,H,W) -> v_rot (B*M,6),
        v_xyz (B*M,3), rows in (b, i) order.

        The first conv is linear and bias-free, so ``conv([q, r_i]) = conv_q(q) + conv_r(r_i)``
        with its weight split by input channel: ``conv_q(q)`` runs once per query instead of M
        times, and the (B*M, C_q+C_r, 64, 64) concatenation is never copied. Same result as
        ``forward`` up to float rounding.

        ``r_index`` (B,) long: ``r`` is (U,M,C_r,H,W) and query ``b`` pairs with the references
        ``r[r_index[b]]`` (samples of the same object share them): ``conv_r`` then runs once per
        distinct reference, U*M times instead of B*M. ``yq``: :meth:`query_conv` ``(q)``,
        computed by the caller once for several calls with the same ``q``."""
        B = q.shape[0]
        M = r.shape[1]
        cq = q.shape[1]
        if r_index is not None and tuple(r_index.shape) != (B,):
            raise ValueError(f"PoseHead.forward_pairs: r_index must be ({B},), got {tuple(r_index.shape)}")
        if cq + r.shape[2] != self.in_channels or (r_index is None and r.shape[0] != B):
            raise ValueError(f"PoseHead.forward_pairs: q {tuple(q.shape)} and r {tuple(r.shape)} "
                             f"do not make (B*M,{self.in_channels},...) pairs")
        conv0 = self.convs[0]
        with compute_scope(self.precision, q.device):
            if yq is None:
                yq = self.query_conv(q)
            yr = F.conv2d(self.prepare(r.flatten(0, 1)), conv0.weight[:, cq:], stride=conv0.stride,
                          padding=conv0.padding).unflatten(0, (r.shape[0], M))
            if r_index is not None:
                yr = yr[r_index.to(yr.device)]
            y = (yr + yq[:, None]).flatten(0, 1)
            return self._out(self.fc(self.convs[1:](y)))

    def _out(self, h: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        rot, xyz = self.rot(h).float(), self.xyz(h).float()
        return self.identity_6d.to(rot.dtype) + rot, xyz
