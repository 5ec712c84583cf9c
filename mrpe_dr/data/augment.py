"""Augmentations of the training crops.

Per crop (numpy, in the data loader: :class:`mrpe_dr.data.dataset.QueryCropDataset` and
:mod:`mrpe_dr.synth.online`): the dynamic zoom-in (:func:`zoom_in_box`: the crop's centre and size
jittered around the box) and :func:`color_jitter`. Both draw from the ``numpy`` generator they are
given, so a crop is a pure function of its seed.

Per batch (pure torch, in the training step): occlusion augmentation (paper, "simple occlusion
augmentation"; DESIGN.md method 8): the masked object pixels of another sample of the same batch
are pasted over the query, shifted by a random offset. The *modal* mask of the query loses the
pasted pixels (and with it the pixels where the geometric losses are supervised); the *amodal*
mask is not touched: the object is still there, only hidden.

Shifts are whole feature pixels (``input_size / feat_size`` input pixels each), so the occluder
at feature resolution is exactly the other sample's feature-resolution modal mask shifted by the
same amount, and the image paste and the mask update agree.
"""

from __future__ import annotations

import numpy as np
import torch

from ..geometry.camera import crop_box_from_bbox

__all__ = ["color_jitter", "zoom_in_box", "shift_image", "occlusion_paste"]


def color_jitter(img: np.ndarray, rng: np.random.Generator, strength: float = 1.0) -> np.ndarray:
    """Random brightness, contrast, per-channel gain, saturation and gamma.

    Args:
        img: (H, W, 3) float32 in [0, 1].
    Returns:
        (H, W, 3) float32 in [0, 1].
    """
    s = strength
    out = img * rng.uniform(1 - 0.3 * s, 1 + 0.3 * s)                       # brightness
    mean = out.mean()
    out = (out - mean) * rng.uniform(1 - 0.3 * s, 1 + 0.3 * s) + mean       # contrast
    out = out * rng.uniform(1 - 0.1 * s, 1 + 0.1 * s, size=3)               # colour balance
    grey = out.mean(axis=2, keepdims=True)
    out = grey + (out - grey) * rng.uniform(1 - 0.4 * s, 1 + 0.4 * s)       # saturation
    out = np.clip(out, 0.0, 1.0) ** rng.uniform(1 - 0.2 * s, 1 + 0.2 * s)   # gamma
    return np.clip(out, 0.0, 1.0).astype(np.float32)


def zoom_in_box(bbox_xywh, crop_scale: float, rng: np.random.Generator | None = None,
                shift: float = 0.0, scale: float = 0.0) -> np.ndarray:
    """Square zoom-in crop (x0, y0, side, side) of a box (x, y, w, h); with ``rng`` the dynamic
    zoom-in: the centre moves by ``U(-shift, shift) * (w, h)`` and the size scales by
    ``1 + U(-scale, scale)`` (three draws, in that order, whatever the ranges)."""
    x, y, w, h = (float(v) for v in bbox_xywh)
    if rng is not None:
        x += rng.uniform(-shift, shift) * w
        y += rng.uniform(-shift, shift) * h
        s = 1.0 + rng.uniform(-scale, scale)
        x, y, w, h = x + 0.5 * w * (1 - s), y + 0.5 * h * (1 - s), w * s, h * s
    return crop_box_from_bbox(np.array([x, y, w, h]), crop_scale)


def shift_image(x: torch.Tensor, dx: int, dy: int) -> torch.Tensor:
    """Translate (C, H, W) by integer (dx, dy) pixels (right, down), zero-filling."""
    out = torch.zeros_like(x)
    H, W = x.shape[-2:]
    ys, yd = (slice(0, H - dy), slice(dy, H)) if dy >= 0 else (slice(-dy, H), slice(0, H + dy))
    xs, xd = (slice(0, W - dx), slice(dx, W)) if dx >= 0 else (slice(-dx, W), slice(0, W + dx))
    if H - abs(dy) > 0 and W - abs(dx) > 0:
        out[..., yd, xd] = x[..., ys, xs]
    return out


def occlusion_paste(image: torch.Tensor, mask_in: torch.Tensor, mask_feat: torch.Tensor,
                    generator: torch.Generator, prob: float = 0.5, max_shift: float = 0.35):
    """Paste another sample's object over each query with probability ``prob``.

    Args:
        image: (B, 3, S, S) query crops.
        mask_in: (B, 1, S, S) modal masks at input resolution (which pixels to paste).
        mask_feat: (B, 1, f, f) modal masks at feature resolution, S a multiple of f.
        generator: torch RNG (seeded by the caller for reproducible runs).
        prob: chance that a sample gets an occluder.
        max_shift: largest shift, as a fraction of the crop side.
    Returns:
        image (B, 3, S, S), new modal mask (B, 1, f, f), occluder mask (B, 1, f, f) at feature
        resolution (1 where the paste landed).
    """
    B, _, S, _ = image.shape
    f = mask_feat.shape[-1]
    if S % f:
        raise ValueError(f"input size {S} must be a multiple of the feature size {f}")
    r = S // f
    out_img, out_mask = image.clone(), mask_feat.clone()
    occ = torch.zeros_like(mask_feat)
    if B < 2:
        return out_img, out_mask, occ
    for i in range(B):
        u = torch.rand(3, generator=generator)
        if u[0] >= prob:
            continue
        j = (i + 1 + int(torch.randint(0, B - 1, (1,), generator=generator))) % B  # j != i
        m = int(max_shift * f)
        dxf = int(torch.randint(-m, m + 1, (1,), generator=generator))
        dyf = int(torch.randint(-m, m + 1, (1,), generator=generator))
        m_in = shift_image(mask_in[j], dxf * r, dyf * r) > 0.5
        src = shift_image(image[j], dxf * r, dyf * r)
        out_img[i] = torch.where(m_in, src, out_img[i])
        o = (shift_image(mask_feat[j], dxf, dyf) > 0.5).to(mask_feat.dtype)
        occ[i] = o
        out_mask[i] = out_mask[i] * (1 - o)
    return out_img, out_mask, occ
