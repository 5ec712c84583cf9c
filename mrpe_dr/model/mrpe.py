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
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import torch
import torch.nn as nn
import torch.nn.functional as F

from ..geometry import (decode_positional_encoding, decode_positional_encoding_image, medoid_pose,
                        object_ray_directions, plain_update, positional_encoding,
                        positional_encoding_image, untangled_update)
from .extractor import FEATURE_SIZE, FEATURE_TYPES, ExtractorConfig, FeatureExtractor
from ..config import check_choices
from .precision import Precision, resolve_precision
from .heads import (PoseHead, PoseHeadConfig, multi_reference_channels, query_feature,
                    reference_feature, render_feature, single_reference_channels)

__all__ = ["MRPEConfig", "MRPE", "ReferenceBank", "encode_geometry", "decode_geometry",
           "needs_rays", "resize_to_features", "RenderFn"]

RenderFn = Callable[..., dict]
"""``render_fn(obj_ids, R, t, K, height, width) -> dict(coords, mask, mask_visib, ...)``."""


def encode_geometry(coords: torch.Tensor, mask: torch.Tensor, feature: str = "pe",
                    n_freqs: int = 5, rays: torch.Tensor | None = None,
                    color: torch.Tensor | None = None) -> torch.Tensor:
    """Geometric feature of a coordinate image: the target of G_q and the content of G_r, G_m.

    coords (...,3,H,W) normalized object coords, mask (...,1,H,W) -> (...,C_g,H,W), 0 on the
    background (``mask <= 0.5``):

    * ``'pe'``: ``positional_encoding_image(coords, mask, n_freqs)``, gamma_N(X,Y,Z), 6N channels;
    * ``'xyz'``: the coords themselves, 3 channels;
    * ``'xyz_ray'``: ``[coords, rays]``, 6 channels;
    * ``'pe_ray'``: gamma_N of the 6-vector ``(X, Y, Z, d)`` (layout of ``positional_encoding``
      with D = 6: per frequency 6 sines then 6 cosines), 12N channels;
    * ``'rgb'``: ``2 color - 1`` (the unlit surface colour in [0,1] mapped to [-1,1]), 3 channels.

    ``rays`` (...,3,H,W): the unit ray directions in the object frame
    (:func:`mrpe_dr.geometry.camera.object_ray_directions`), required by the ``*_ray`` types;
    ``color`` (...,3,H,W): the surface colour (:class:`mrpe_dr.render.SurfaceColors`), required
    by ``'rgb'``.
    """
    obj = mask > 0.5 if mask.dtype != torch.bool else mask
    zero = torch.zeros((), dtype=coords.dtype, device=coords.device)
    if feature == "pe":
        return positional_encoding_image(coords, mask, n_freqs, background=0.0)
    if feature == "xyz":
        return torch.where(obj, coords, zero)
    if feature in ("xyz_ray", "pe_ray"):
        if rays is None or rays.shape != coords.shape:
            raise ValueError(f"feature {feature!r} needs the ray directions (rays) of shape "
                             f"{tuple(coords.shape)}, got {None if rays is None else tuple(rays.shape)}")
        x = torch.cat((coords, rays.to(coords)), dim=-3)
        if feature == "pe_ray":
            x = positional_encoding(x.movedim(-3, -1), n_freqs).movedim(-1, -3)
        return torch.where(obj, x, zero)
    if feature == "rgb":
        if color is None or color.shape != coords.shape:
            raise ValueError(f"feature 'rgb' needs the surface colour (color) of shape "
                             f"{tuple(coords.shape)}, got {None if color is None else tuple(color.shape)}")
        return torch.where(obj, 2.0 * color.to(coords) - 1.0, zero)
    raise ValueError(f"unknown geometric feature {feature!r} (expected one of {list(FEATURE_TYPES)})")


def decode_geometry(G: torch.Tensor, feature: str = "pe", n_freqs: int = 5,
                    min_amplitude: float = 0.0) -> torch.Tensor:
    """Normalized object coordinates (...,3,H,W) from a geometric feature image (...,C_g,H,W):
    the inverse of :func:`encode_geometry` on the object (coarse-to-fine phase unwrapping for the
    PE types, :func:`~mrpe_dr.geometry.encoding.decode_positional_encoding`, whose
    ``min_amplitude`` skips the frequencies predicted with less amplitude)."""
    if feature == "xyz":
        return G
    if feature == "xyz_ray":
        return G[..., :3, :, :]
    if feature == "pe":
        return decode_positional_encoding_image(G, n_freqs, min_amplitude)
    if feature == "pe_ray":
        x = decode_positional_encoding(G.movedim(-3, -1), n_freqs, dim=6,
                                       min_amplitude=min_amplitude).movedim(-1, -3)
        return x[..., :3, :, :]
    if feature == "rgb":
        raise ValueError("feature 'rgb' holds colours, not coordinates: nothing to decode (the PnP "
                         "baseline and the coordinate error need a coordinate feature)")
    raise ValueError(f"unknown geometric feature {feature!r} (expected one of {list(FEATURE_TYPES)})")


def needs_rays(feature: str) -> bool:
    """Whether a geometric feature type includes the ray direction d."""
    return feature.endswith("_ray")


def resize_to_features(image: torch.Tensor, size: int = FEATURE_SIZE) -> torch.Tensor:
    """(B,3,S,S) -> (B,3,size,size) by area averaging (identity when S == size)."""
    if image.shape[-1] == size and image.shape[-2] == size:
        return image
    return F.interpolate(image, size=(size, size), mode="area")


_BANK_FIELDS = ("R", "t", "K", "image", "coords", "mask_visib", "mask")
"""The per-reference tensors of a :class:`ReferenceBank`, in constructor order (after obj_ids)."""


@dataclass
class ReferenceBank:
    """Offline references, M per object, stacked over the O objects of a dataset.

    Row ``i`` belongs to object ``obj_ids[i]`` (BOP id); a sample's ``obj_index`` is that row.
    All images are at the 64x64 feature resolution and ``K`` is the intrinsics of that 64x64 crop.
    """

    obj_ids: torch.Tensor
    """(O,) long: BOP object id of each row."""
    R: torch.Tensor
    """(O,M,3,3) reference rotations (object -> camera)."""
    t: torch.Tensor
    """(O,M,3) reference translations, metres."""
    K: torch.Tensor
    """(O,M,3,3) intrinsics of the 64x64 reference crops."""
    image: torch.Tensor
    """(O,M,3,64,64) reference crops I_r, float in [0,1]."""
    coords: torch.Tensor
    """(O,M,3,64,64) rendered normalized object coordinates (0 on background)."""
    mask_visib: torch.Tensor
    """(O,M,1,64,64) modal masks M_r-."""
    mask: torch.Tensor
    """(O,M,1,64,64) amodal masks M_r+ (G_r is encoded inside it)."""
    color: torch.Tensor | None = None
    """(O,M,3,64,64) surface colours of the references (only for feature 'rgb'), or None."""

    def __post_init__(self) -> None:
        self.obj_ids = torch.as_tensor(self.obj_ids, dtype=torch.long)
        O = self.obj_ids.shape[0]
        if self.R.dim() != 4:
            raise ValueError(f"ReferenceBank.R must be (O,M,3,3), got {tuple(self.R.shape)}")
        M = self.R.shape[1]
        want = {"R": (O, M, 3, 3), "t": (O, M, 3), "K": (O, M, 3, 3)}
        for k, shp in want.items():
            if tuple(getattr(self, k).shape) != shp:
                raise ValueError(f"ReferenceBank.{k} must be {shp}, got {tuple(getattr(self, k).shape)}")
        for k, c in (("image", 3), ("coords", 3), ("mask_visib", 1), ("mask", 1), ("color", 3)):
            if getattr(self, k) is None:
                continue
            s = tuple(getattr(self, k).shape)
            if len(s) != 5 or s[:3] != (O, M, c) or s[3:] != (FEATURE_SIZE, FEATURE_SIZE):
                raise ValueError(f"ReferenceBank.{k} must be (O,M,{c},{FEATURE_SIZE},{FEATURE_SIZE}) "
                                 f"= {(O, M, c, FEATURE_SIZE, FEATURE_SIZE)}, got {s}")

    @property
    def n_refs(self) -> int:
        """M, references per object."""
        return self.R.shape[1]

    def index_of(self, obj_id: int) -> int:
        """Row of BOP object ``obj_id``."""
        hits = (self.obj_ids == int(obj_id)).nonzero()
        if hits.numel() == 0:
            raise KeyError(f"object {obj_id} has no references (bank holds {self.obj_ids.tolist()})")
        return int(hits[0, 0])

    def to(self, device=None, dtype: torch.dtype | None = None) -> "ReferenceBank":
        """Copy on ``device`` with the float tensors cast to ``dtype`` (ids stay long)."""
        def cv(x):
            return x.to(device=device, dtype=dtype if dtype is not None else x.dtype)
        return ReferenceBank(self.obj_ids.to(device), *(cv(getattr(self, k)) for k in _BANK_FIELDS),
                             color=None if self.color is None else cv(self.color))

    def select(self, rows: torch.Tensor, obj_ids: torch.Tensor | None = None) -> "ReferenceBank":
        """The bank with rows ``rows`` (long (O',)) in that order, relabelled ``obj_ids``."""
        ids = self.obj_ids[rows] if obj_ids is None else torch.as_tensor(obj_ids, dtype=torch.long)
        return ReferenceBank(ids, *(getattr(self, k)[rows] for k in _BANK_FIELDS),
                             color=None if self.color is None else self.color[rows])

    def with_colors(self, colors) -> "ReferenceBank":
        """The bank with ``color`` looked up from the coordinates (``colors``: a
        :class:`mrpe_dr.render.SurfaceColors`), for feature 'rgb'."""
        O, M = self.R.shape[:2]
        ids = self.obj_ids[:, None].expand(O, M).reshape(-1)
        col = colors.lookup(ids, self.coords.flatten(0, 1), self.mask.flatten(0, 1))
        return ReferenceBank(self.obj_ids, self.R, self.t, self.K, self.image, self.coords,
                             self.mask_visib, self.mask, color=col.view(O, M, 3, *col.shape[-2:]).to(self.coords))

    @classmethod
    def from_objects(cls, per_object: dict[int, dict[str, torch.Tensor]]) -> "ReferenceBank":
        """Stack ``{obj_id: {R, t, K, image, coords, mask_visib, mask}}`` (each with leading M),
        rows in ascending obj_id order."""
        ids = sorted(per_object)
        return cls(torch.tensor(ids, dtype=torch.long),
                   *(torch.stack([torch.as_tensor(per_object[i][k]).float() for i in ids]) for k in _BANK_FIELDS))

    def features(self, obj_index: torch.Tensor, feature: str = "pe", n_freqs: int = 5) -> torch.Tensor:
        """``F_r`` of the samples' objects: obj_index (B,) -> (B,M,C_g+5,64,64).

        The references are constant, so ``F_r`` of every row is encoded once per (feature, N)
        and kept (O*M*(C_g+5)*64*64 floats, ~20 MB for 9 objects, M = 4, N = 5); a call only
        gathers the rows. The bank's tensors must not be changed in place after the first call
        (``to``/``select``/``with_colors`` return new banks with their own cache)."""
        cache = self.__dict__.setdefault("_features_cache", {})
        key = (feature, int(n_freqs))
        if key not in cache:
            rows = torch.arange(self.obj_ids.shape[0], device=self.R.device)
            cache[key] = self._encode_features(rows, feature, n_freqs)
        return cache[key][obj_index.to(self.R.device)]

    def _encode_features(self, obj_index: torch.Tensor, feature: str, n_freqs: int) -> torch.Tensor:
        coords = self.coords[obj_index]
        rays = None
        if needs_rays(feature):
            rays = object_ray_directions(self.R[obj_index], self.K[obj_index], *coords.shape[-2:])
        color = None
        if feature == "rgb":
            if self.color is None:
                raise ValueError("ReferenceBank.features: feature 'rgb' needs the references' "
                                 "colours (ReferenceBank.with_colors)")
            color = self.color[obj_index]
        G = encode_geometry(coords, self.mask[obj_index], feature, n_freqs, rays, color)
        return reference_feature(G, self.image[obj_index], self.mask_visib[obj_index],
                                 self.mask[obj_index])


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

    def query(self, image: torch.Tensor, obj_index: torch.Tensor) -> tuple[dict, torch.Tensor]:
        """Stage 1: the extractor's outputs (dict ``G, E, mask_visib, mask``) and
        ``F_q = [G_q, E_q, I_q, M_q-, M_q+]`` (B, 2C_g+5, 64, 64) of crops (B,3,S,S)."""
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
                n_iters: int | None = None) -> dict:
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
        ext, F_q = self.query(image, obj_index)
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
