"""The offline references as the network reads them: :class:`ReferenceBank`, M per object.

Built from a ``render-refs`` folder with :meth:`ReferenceBank.from_refs` (or from tensors with
:meth:`ReferenceBank.from_objects`); :meth:`ReferenceBank.features` gives ``F_r`` of a batch.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from ..geometry import object_ray_directions
from .extractor import FEATURE_SIZE
from .features import encode_geometry, needs_rays
from .heads import reference_feature

__all__ = ["ReferenceBank"]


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

    @classmethod
    def from_refs(cls, refs_dir, obj_ids, colors=None) -> "ReferenceBank":
        """The references of ``obj_ids`` in a ``render-refs`` folder
        (:func:`mrpe_dr.refs.store.load_refs`, RefsError on a bad folder), with the surface
        colours of ``colors`` (a :class:`mrpe_dr.render.SurfaceColors`) for feature 'rgb'."""
        from ..refs.store import load_refs

        bank = cls.from_objects(load_refs(refs_dir, [int(o) for o in obj_ids]))
        return bank.with_colors(colors) if colors is not None else bank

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
