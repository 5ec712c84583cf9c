"""The torch Dataset of query crops: BOP split -> zoom-in crops, GT poses, crop intrinsics.

One item is one GT instance (scene, image, gt index) of a target object with
``visib_fract >= min_visib_fract``. Its zoom-in (DESIGN.md, method 1): the square crop of side
``crop_scale * max(w, h)`` around the box centre (``bbox_visib``, what a detector sees, or
``bbox_obj``), resized to ``input_size``; in training the centre is shifted by up to
``dzi_shift * (w, h)`` and the side scaled by ``1 + U(-dzi_scale, dzi_scale)`` (dynamic zoom-in).
The intrinsics of the crop at the network's feature size (``feat_size``, 64) are
``K = S T K_full`` from :func:`mrpe_dr.geometry.camera.crop_intrinsics`; the same crop box gives
both the ``input_size`` image and the ``feat_size`` modal mask, so they are pixel-aligned.

Randomness is a pure function of ``(seed, epoch, index)`` (``set_epoch``), so a resumed training
run sees exactly the same augmentations as an uninterrupted one.

GT geometric features (coords, amodal mask) are *not* produced here: the training step renders
them for the whole batch with one :class:`mrpe_dr.render.FeatureRenderer` call.
"""

from __future__ import annotations

from collections import OrderedDict
from pathlib import Path

import cv2
import numpy as np
import torch

from ..geometry.camera import crop_image, crop_intrinsics
from . import bop
from .augment import color_jitter, zoom_in_box
from .validate import nearest_rotation

__all__ = ["QueryCropDataset", "collate"]


class QueryCropDataset(torch.utils.data.Dataset):
    """Zoom-in query crops of a BOP split.

    Args:
        root: BOP dataset folder (``models/``, ``<split>/``).
        split: e.g. ``train_pbr`` or ``test``.
        obj_ids: objects to keep (their order defines ``obj_index``); None = all of models_info.
        input_size: side of the network input crop.
        feat_size: side of the feature maps (the crop intrinsics ``K`` are for this size).
        min_visib_fract: skip instances less visible than this.
        crop_scale: crop side relative to ``max(w, h)`` of the box.
        bbox_key: ``bbox_visib`` (detector-like) or ``bbox_obj``.
        train: enable dynamic zoom-in and colour jitter.
        dzi_shift, dzi_scale: dynamic zoom-in ranges (fractions of the box size).
        color_jitter: colour jitter strength (0 = off).
        seed: base seed of the augmentations.
        targets_only: keep only the instances listed in ``test_targets_bop19.json``.
        cache_mb: keep up to this many MB of decoded RGB images in memory (per process), so an
            image is decoded once per run, not once per instance and epoch (0: no cache).
    """

    def __init__(self, root, split: str, obj_ids=None, input_size: int = 128, feat_size: int = 64,
                 min_visib_fract: float = 0.1, crop_scale: float = 1.5, bbox_key: str = "bbox_visib",
                 train: bool = True, dzi_shift: float = 0.15, dzi_scale: float = 0.15,
                 color_jitter: float = 1.0, seed: int = 0, targets_only: bool = False,
                 cache_mb: float = 0.0):
        self.root = Path(root)
        self.split = split
        infos = bop.load_models_info(bop.models_info_path(self.root))
        self.obj_ids = sorted(infos) if obj_ids is None else [int(o) for o in obj_ids]
        missing = [o for o in self.obj_ids if o not in infos]
        if missing:
            raise bop.BopError(f"{bop.models_info_path(self.root)}: no model for "
                               f"obj_id {missing[0]} (have {sorted(infos)})")
        self.obj_index = {o: i for i, o in enumerate(self.obj_ids)}
        if bbox_key not in ("bbox_visib", "bbox_obj"):
            raise ValueError(f"bbox_key must be 'bbox_visib' or 'bbox_obj', got {bbox_key!r}")
        items = bop.load_split_index(self.root, split)
        keep = [it for it in items if it["obj_id"] in self.obj_index
                and it["visib_fract"] >= min_visib_fract and it[bbox_key][2] > 0 and it[bbox_key][3] > 0]
        if targets_only:
            tpath = bop.test_targets_path(self.root)
            targets = {(t["scene_id"], t["im_id"], t["obj_id"]) for t in bop.load_test_targets(tpath)}
            keep = [it for it in keep if (it["scene_id"], it["im_id"], it["obj_id"]) in targets]
        if not keep:
            raise bop.BopError(f"{bop.split_dir(self.root, split)}: no instance of objects {self.obj_ids} "
                               f"with visib_fract >= {min_visib_fract}")
        # images and masks at another size than the camera's would train on garbage (masks
        # at the wrong size gave L_G = L_E = 0): a clear error naming the file, up front
        from .validate import check_split_image_sizes

        check_split_image_sizes(self.root, split, [(p, w) for it in keep for p, w in (
            (it["rgb_path"], "rgb"), (it["mask_visib_path"], "mask_visib"))], require=True)
        self.items = keep
        self.input_size, self.feat_size = int(input_size), int(feat_size)
        self.crop_scale, self.bbox_key = crop_scale, bbox_key
        self.train, self.dzi_shift, self.dzi_scale = train, dzi_shift, dzi_scale
        self.color_jitter, self.seed, self.epoch = color_jitter, seed, 0
        self.cache_mb = float(cache_mb)

    def __len__(self) -> int:
        return len(self.items)

    def set_epoch(self, epoch: int) -> None:
        """Select the augmentation stream (deterministic per (seed, epoch, index))."""
        self.epoch = int(epoch)

    def crop_box(self, it: dict, rng: np.random.Generator | None) -> np.ndarray:
        """Square crop (x0, y0, side, side) for an instance, with dynamic zoom-in if ``rng``."""
        return zoom_in_box(it[self.bbox_key], self.crop_scale, rng, self.dzi_shift, self.dzi_scale)

    def _rgb(self, scene_id: int, im_id: int) -> np.ndarray:
        """The decoded RGB image (H,W,3) uint8, from the cache of ``cache_mb`` decoded images
        (least recently used out first; one cache per worker process) or from the file."""
        key = (int(scene_id), int(im_id))
        cache = self.__dict__.setdefault("_cache", OrderedDict())
        if key in cache:
            cache.move_to_end(key)
            return cache[key]
        img = bop.load_image(bop.rgb_path(self.root, self.split, *key))
        budget = int(self.cache_mb * 2 ** 20)
        if img.nbytes <= budget:
            cache[key] = img
            self._cache_bytes = getattr(self, "_cache_bytes", 0) + img.nbytes
            while self._cache_bytes > budget:
                _, old = cache.popitem(last=False)
                self._cache_bytes -= old.nbytes
        return img

    def __getitem__(self, idx) -> dict:
        """``idx``: an index, or ``(index, epoch)`` (what the training sampler passes, so workers
        need no shared epoch state)."""
        epoch = self.epoch
        if isinstance(idx, (tuple, list)):
            idx, epoch = int(idx[0]), int(idx[1])
        it = self.items[idx]
        rng = np.random.default_rng([self.seed, epoch, idx]) if self.train else None
        img = self._rgb(it["scene_id"], it["im_id"]).astype(np.float32) / 255.0
        mpath = bop.mask_visib_path(self.root, self.split, it["scene_id"], it["im_id"], it["gt_idx"])
        mvis = bop.load_mask(mpath).astype(np.float32)
        box = self.crop_box(it, rng)
        crop = crop_image(img, box, self.input_size, cv2.INTER_LINEAR)
        if rng is not None and self.color_jitter > 0:
            crop = color_jitter(crop, rng, self.color_jitter)
        m_in = crop_image(mvis, box, self.input_size, cv2.INTER_NEAREST)
        m_feat = crop_image(mvis, box, self.feat_size, cv2.INTER_NEAREST)
        K = np.asarray(it["K"], dtype=np.float64)
        return {
            "image": torch.from_numpy(np.ascontiguousarray(crop.transpose(2, 0, 1))),
            "mask_visib_in": torch.from_numpy(m_in[None].astype(np.float32)),
            "mask_visib": torch.from_numpy(m_feat[None].astype(np.float32)),
            "K": torch.from_numpy(crop_intrinsics(K, box, self.feat_size)).float(),
            "K_full": torch.from_numpy(K).float(),
            "crop_box": torch.from_numpy(np.asarray(box, dtype=np.float32)),
            # the official BOP GT is orthonormal to ~1e-2; the rigid renderer needs a rotation
            "R": torch.from_numpy(np.asarray(nearest_rotation(it["R"]), dtype=np.float32)),
            "t": torch.from_numpy(np.asarray(it["t"], dtype=np.float32)),
            "obj_id": torch.tensor(it["obj_id"]),
            "obj_index": torch.tensor(self.obj_index[it["obj_id"]]),
            "scene_id": torch.tensor(it["scene_id"]),
            "im_id": torch.tensor(it["im_id"]),
            "gt_idx": torch.tensor(it["gt_idx"]),
        }


def collate(batch: list[dict]) -> dict:
    """Stack a list of items (all tensors of equal shapes)."""
    return {k: torch.stack([b[k] for b in batch]) for k in batch[0]}
