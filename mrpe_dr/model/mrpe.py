"""The MRPE network: feature extraction -> multi-reference refinement -> voting -> refinement.

``MRPE(cfg)(image, obj_index, K_q, refs, render_fn, n_iters=None)`` with

* ``image`` (B,3,S,S) float in [0,1]: the zoomed-in query crops (S = ``cfg.extractor.input_size``);
* ``obj_index`` (B,) long: row of each sample's object in ``refs`` (and in the AdaIN embedding);
* ``K_q`` (B,3,3): intrinsics of the query crop resized to **64x64** (the feature grid);
* ``refs``: a :class:`ReferenceBank` (M offline references per object, 64x64, their K at 64x64);
* ``render_fn(obj_ids (B,) long BOP ids, R (B,3,3), t (B,3), K (B,3,3), 64, 64) -> dict`` with at
  least ``coords`` (B,3,64,64), ``mask`` (B,1,64,64) amodal and ``mask_visib`` (B,1,64,64) modal:
  ``FeatureRenderer.render`` (Mitsuba). Needed only when ``n_iters > 0``.

Stages (paper, Method; DESIGN points 3-6):

1. extractor -> ``G_q, E_q, M_q-, M_q+`` at 64x64; ``I_q`` = the crop resized to 64x64 with area
   averaging (``F.interpolate(mode='area')``, = cv2 INTER_AREA for integer factors);
   ``F_q = [G_q, E_q, I_q, M_q-, M_q+]``.
2. multi-reference head on ``concat(F_q, F_r^i)`` for the M references, batched as B*M;
   ``F_r = [G_r, I_r, M_r-, M_r+]`` with ``G_r = encode_geometry(coords_r, mask_r)`` (amodal mask).
3. Algorithm 1 (:func:`mrpe_dr.geometry.untangled_update`, crop size 64): candidates
   ``R_c`` (B,M,3,3), ``t_c`` (B,M,3); the rotation update is applied in the allocentric frame.
4. medoid rotation and medoid translation, independently (:func:`mrpe_dr.geometry.medoid_pose`).
5. ``n_iters`` single-reference iterations: render ``F_m = [G_m, M_m-, M_m+]`` at the current pose
   with ``K_q`` at 64x64, second head on ``concat(F_q, F_m)``, plain CosyPose update
   (:func:`mrpe_dr.geometry.plain_update`, same K). The renderer is not differentiable here, and,
   as in DeepIM / CosyPose, the input pose of every iteration is **detached**: the loss on an
   iteration's output trains that iteration's prediction (and the extractor through ``F_q``), not
   the earlier stages through the pose. ``n_iters`` defaults to ``cfg.n_iters_train`` in train
   mode and ``cfg.n_iters_test`` in eval mode.

Returned dict: ``G, E, mask_visib, mask`` (extractor, 64x64); ``F_q`` (the query feature);
``v_rot_c`` (B,M,6),
``v_xyz_c`` (B,M,3); ``R_c, t_c`` (candidates); ``R_m, t_m, idx_R, idx_t`` (medoid, indices of
the chosen candidates); ``refined``: list of ``(R_k (B,3,3), t_k (B,3))``, one per iteration;
``R, t``: the final pose (the last refined one, the medoid when ``n_iters = 0``).
``forward(..., ext=...)`` takes stage 1's outputs from the caller instead of the extractor (the
ground-truth feature of the diagnostic :mod:`mrpe_dr.eval.refine`; the frozen extractor's of the
trainer's ``optim.heads_tail``).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import torch
import torch.nn as nn

from ..config import check_choices
from ..geometry import medoid_pose, object_ray_directions, plain_update, untangled_update
from .bank import ReferenceBank
from .extractor import FEATURE_SIZE, ExtractorConfig, FeatureExtractor
from .features import decode_geometry, encode_geometry, needs_rays, resize_to_features
from .heads import (PoseHead, PoseHeadConfig, multi_reference_channels, query_feature,
                    render_feature, single_reference_channels)
from .precision import Precision, resolve_precision

__all__ = ["MRPEConfig", "MRPE", "ReferenceBank", "encode_geometry", "decode_geometry",
           "needs_rays", "resize_to_features", "RenderFn"]

RenderFn = Callable[..., dict]
"""``render_fn(obj_ids, R, t, K, height, width) -> dict(coords, mask, mask_visib, ...)``."""


@dataclass
class MRPEConfig:
    """The MRPE network: extractor + two pose heads + number of refinement iterations."""

    extractor: ExtractorConfig = field(default_factory=ExtractorConfig)
    """Feature extractor (backbone, input size, PE frequencies, AdaIN)."""
    head: PoseHeadConfig = field(default_factory=PoseHeadConfig)
    """Widths of the multi-reference and single-reference pose heads (separate weights)."""
    n_iters_train: int = 2
    """Single-reference refinement iterations in train mode (paper: 2)."""
    n_iters_test: int = 4
    """Single-reference refinement iterations in eval mode (paper: 2 saturate; default 4, the
    paper's test-time setting)."""
    precision: Precision = "fp32"
    """Compute precision of the extractor and heads: 'fp32', 'bf16' (autocast mixed precision)
    or 'auto' (bf16 where the CPU/GPU runs it in hardware); see mrpe_dr.model.precision."""
    channels_last: bool = False
    """NHWC memory order for the convolutions (faster with oneDNN on CPU); same results."""
    heads_detach_features: bool = False
    """The pose heads read F_q detached, so only L_G, L_E, L_M train the extractor (the pose
    losses train the heads alone); False: the pose losses reach the extractor too (the paper)."""

    def validate(self) -> None:
        self.extractor.validate()
        self.head.validate()
        check_choices(self)
        if self.n_iters_train < 0 or self.n_iters_test < 0:
            raise ValueError("keys 'n_iters_train', 'n_iters_test' must be >= 0")


class MRPE(nn.Module):
    """The whole network; see the module docstring for inputs, stages and outputs."""

    def __init__(self, cfg: MRPEConfig | None = None):
        super().__init__()
        cfg = cfg or MRPEConfig()
        cfg.validate()
        self.cfg = cfg
        g = cfg.extractor.geo_channels
        self.extractor = FeatureExtractor(cfg.extractor)
        self.multi_head = PoseHead(multi_reference_channels(g), cfg.head)
        self.single_head = PoseHead(single_reference_channels(g), cfg.head)
        if cfg.channels_last:
            self.to(memory_format=torch.channels_last)
        self._compute_device: str | None = None
        self.set_compute_device(torch.device("cpu"))

    def set_compute_device(self, device: torch.device) -> str:
        """Resolve ``cfg.precision`` for ``device`` and hand it (and ``channels_last``) to the
        extractor and the heads; returns the resolved precision. Called by ``forward``."""
        if self._compute_device != device.type:
            p = resolve_precision(self.cfg.precision, device)
            for m in (self.extractor, self.multi_head, self.single_head):
                m.precision, m.channels_last = p, self.cfg.channels_last
            self._compute_device = device.type
        return self.extractor.precision

    def encode(self, coords: torch.Tensor, mask: torch.Tensor, R: torch.Tensor | None = None,
               K: torch.Tensor | None = None, color: torch.Tensor | None = None) -> torch.Tensor:
        """:func:`encode_geometry` with this model's feature type and N; the ``*_ray`` types need
        the pose rotation ``R`` (B,3,3) and intrinsics ``K`` (B,3,3) of the coordinate image,
        ``'rgb'`` the surface colour (B,3,H,W) (the render function's ``color``)."""
        e = self.cfg.extractor
        rays = None
        if needs_rays(e.feature):
            if R is None or K is None:
                raise ValueError(f"MRPE.encode: feature {e.feature!r} needs R and K")
            rays = object_ray_directions(R.to(coords), K.to(coords), *coords.shape[-2:])
        return encode_geometry(coords, mask, e.feature, e.n_freqs, rays, color)

    def decode(self, G: torch.Tensor) -> torch.Tensor:
        """:func:`decode_geometry` with this model's feature type and N."""
        e = self.cfg.extractor
        return decode_geometry(G, e.feature, e.n_freqs)

    def query(self, image: torch.Tensor, obj_index: torch.Tensor,
              ext: dict | None = None) -> tuple[dict, torch.Tensor]:
        """Stage 1: the extractor's outputs (dict ``G, E, mask_visib, mask``) and
        ``F_q = [G_q, E_q, I_q, M_q-, M_q+]`` (B, 2C_g+5, 64, 64) of crops (B,3,S,S).
        ``ext``: those outputs given instead of the extractor's (the trainer's heads tail; the
        ground-truth feature of the diagnostic :mod:`mrpe_dr.eval.refine`)."""
        if ext is None:
            ext = self.extractor(image, obj_index)
        F_q = query_feature(ext["G"], ext["E"], resize_to_features(image, FEATURE_SIZE),
                            ext["mask_visib"], ext["mask"])
        return ext, F_q

    def refine(self, F_q: torch.Tensor, obj_ids: torch.Tensor, R: torch.Tensor, t: torch.Tensor,
               K_q: torch.Tensor, render_fn: RenderFn, n_iters: int,
               F_q_prepared: torch.Tensor | None = None) -> list:
        """Stage 5: ``n_iters`` single-reference iterations from the pose ``R`` (B,3,3), ``t``
        (B,3) of objects ``obj_ids`` (B,) (BOP ids): render ``F_m`` at the current pose with
        ``K_q`` (B,3,3) at 64x64, the second head on ``concat(F_q, F_m)``, plain update.
        Returns the list of ``(R_k, t_k)``, one per iteration; the input pose of every iteration
        is detached (see the module docstring). ``F_q_prepared``: ``F_q`` already cast by
        ``PoseHead.prepare`` (saves a copy when the caller has it)."""
        S = FEATURE_SIZE
        refined = []
        R_cur, t_cur = R, t
        # conv(concat(F_q, F_m)) = conv_q(F_q) + conv_m(F_m): the query's share once for all
        # iterations (PoseHead.forward_pairs with M = 1)
        yq = self.single_head.query_conv(F_q if F_q_prepared is None else F_q_prepared) if n_iters else None
        for _ in range(n_iters):
            R_in, t_in = R_cur.detach(), t_cur.detach()
            with torch.no_grad():
                r = render_fn(obj_ids, R_in, t_in, K_q.detach(), S, S)
            # own copies: the renderer may hand out views of its own buffers, and F_m is saved
            # by autograd for the backward pass
            coords = r["coords"].to(F_q, copy=True)
            mask, mask_visib = r["mask"].to(F_q, copy=True), r["mask_visib"].to(F_q, copy=True)
            color = None
            if self.cfg.extractor.feature == "rgb":
                if "color" not in r:
                    raise ValueError("MRPE.forward: feature 'rgb' needs a render_fn that returns "
                                     "'color' (wrap it with mrpe_dr.render.SurfaceColors)")
                color = r["color"].to(F_q, copy=True)
            F_m = render_feature(self.encode(coords, mask, R_in, K_q, color), mask_visib, mask)
            dv_rot, dv_xyz = self.single_head(F_q, F_m[:, None], yq=yq)
            R_cur, t_cur = plain_update(dv_rot, dv_xyz, R_in, t_in, K_q, S)
            refined.append((R_cur, t_cur))
        return refined

    def forward(self, image: torch.Tensor, obj_index: torch.Tensor, K_q: torch.Tensor,
                refs: ReferenceBank, render_fn: RenderFn | None = None,
                n_iters: int | None = None, ext: dict | None = None) -> dict:
        if n_iters is None:
            n_iters = self.cfg.n_iters_train if self.training else self.cfg.n_iters_test
        if n_iters > 0 and render_fn is None:
            raise ValueError("MRPE.forward: render_fn is required for n_iters > 0")
        B = image.shape[0]
        S = FEATURE_SIZE
        if K_q.shape != (B, 3, 3):
            raise ValueError(f"K_q must be (B,3,3) = {(B, 3, 3)}, got {tuple(K_q.shape)}")
        obj_index = obj_index.to(device=image.device, dtype=torch.long)
        self.set_compute_device(image.device)
        ext, F_q = self.query(image, obj_index, ext)
        F_heads = F_q.detach() if self.cfg.heads_detach_features else F_q

        # --- multi-reference refinement (batched over B*M) + Algorithm 1
        refs_idx = obj_index.to(refs.R.device)
        R_r = refs.R[refs_idx].to(image)  # (B,M,3,3)
        t_r = refs.t[refs_idx].to(image)
        K_r = refs.K[refs_idx].to(image)
        M = R_r.shape[1]
        # F_r of the batch's distinct objects only; = multi_head(concat(F_q, F_r^i)) for each
        # sample and reference i, without copying F_q M times nor convolving a reference twice
        rows, r_index = torch.unique(refs_idx, return_inverse=True)
        F_r = refs.features(rows, self.cfg.extractor.feature, self.cfg.extractor.n_freqs).to(image)
        F_qc = self.multi_head.prepare(F_heads)  # one cast for both heads (same precision, format)
        v_rot, v_xyz = self.multi_head(F_qc, F_r, r_index=r_index)
        v_rot, v_xyz = v_rot.view(B, M, 6), v_xyz.view(B, M, 3)
        R_c, t_c = untangled_update(v_rot, v_xyz, R_r, t_r, K_r, K_q[:, None], S)

        # --- reliable pose voting
        R_m, t_m, idx_R, idx_t = medoid_pose(R_c, t_c)

        # --- single-reference refinement (pose detached between iterations)
        obj_ids = refs.obj_ids[refs_idx.cpu()]
        refined = self.refine(F_heads, obj_ids, R_m, t_m, K_q, render_fn, n_iters, F_qc) if n_iters else []
        R_cur, t_cur = refined[-1] if refined else (R_m, t_m)

        out = dict(ext)
        out.update(F_q=F_q, v_rot_c=v_rot, v_xyz_c=v_xyz, R_c=R_c, t_c=t_c, R_m=R_m, t_m=t_m, idx_R=idx_R,
                   idx_t=idx_t, refined=refined, R=R_cur, t=t_cur)
        return out
