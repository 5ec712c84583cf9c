"""BOP images: masks (bool), depth (uint16 PNG <-> metres) and RGB (RGB order in memory)."""

from __future__ import annotations

import os

import cv2
import numpy as np

from ...fsio import atomic_write_bytes
from .errors import BopError, _is_number
from .files import MM_PER_M, _read_bytes


# ----------------------------------------------------------------------------------------------
# images: masks, depth, rgb
# ----------------------------------------------------------------------------------------------

def decode_image_file(path, flags):
    """The image at ``path`` decoded by ``cv2.imdecode`` with ``flags``; a :class:`BopError`
    for an empty or undecodable file."""
    data = _read_bytes(path, "image file")
    if not data:
        raise BopError("empty image file (0 bytes; expected a PNG/JPEG file)", path)
    try:
        im = cv2.imdecode(np.frombuffer(data, np.uint8), flags)
    except cv2.error:
        im = None
    if im is None:
        raise BopError("could not decode image (expected a PNG/JPEG file)", path)
    return im


def _imwrite(path, im) -> None:
    ext = os.path.splitext(os.fspath(path))[1].lower()
    if ext not in (".png", ".jpg", ".jpeg"):
        raise BopError(f"unsupported image extension {ext!r} (expected .png, .jpg or .jpeg)", path)
    params = [cv2.IMWRITE_JPEG_QUALITY, 95] if ext != ".png" else [cv2.IMWRITE_PNG_COMPRESSION, 3]
    ok, buf = cv2.imencode(ext, im, params)
    if not ok:
        raise BopError("could not encode image", path)
    atomic_write_bytes(path, buf.tobytes())


def load_mask(path) -> np.ndarray:
    """Mask PNG -> bool (H, W) (``png > 0``)."""
    m = decode_image_file(path, cv2.IMREAD_UNCHANGED)
    if m.ndim == 3:
        m = m[..., 0] if m.shape[2] in (1, 3, 4) else m
    if m.ndim != 2:
        raise BopError(f"mask: expected a single-channel image, got shape {m.shape}", path)
    return m > 0


def save_mask(path, mask) -> None:
    """bool / 0-1 (H, W) mask -> 8-bit PNG with 0 / 255."""
    m = np.asarray(mask)
    if m.ndim != 2:
        raise BopError(f"field 'mask': expected an (H, W) array, got shape {m.shape}", path, "mask")
    _imwrite(path, np.where(m > 0, 255, 0).astype(np.uint8))


def load_depth(path, depth_scale: float) -> np.ndarray:
    """BOP depth PNG (uint16, ``depth_mm = png * depth_scale``) -> float32 (H, W) metres (camera
    z; 0 where there is no measurement)."""
    if not (_is_number(depth_scale) and depth_scale > 0):
        raise BopError(f"field 'depth_scale': expected a positive number, got {depth_scale!r}",
                       path, "depth_scale")
    d = decode_image_file(path, cv2.IMREAD_UNCHANGED)
    if d.ndim != 2 or d.dtype not in (np.uint16, np.uint8):
        raise BopError(f"depth: expected a single-channel 16-bit PNG, got {d.dtype} {d.shape}",
                       path)
    return (d.astype(np.float64) * (float(depth_scale) / MM_PER_M)).astype(np.float32)


def save_depth(path, depth_m, depth_scale: float) -> None:
    """float (H, W) metres -> uint16 PNG with ``png = round(depth_mm / depth_scale)``; values must
    be finite, >= 0 and fit in 16 bits."""
    if not os.fspath(path).lower().endswith(".png"):
        raise BopError("depth images must be PNG", path)
    if not (_is_number(depth_scale) and depth_scale > 0):
        raise BopError(f"field 'depth_scale': expected a positive number, got {depth_scale!r}",
                       path, "depth_scale")
    d = np.asarray(depth_m, np.float64)
    if d.ndim != 2:
        raise BopError(f"field 'depth': expected an (H, W) array, got shape {d.shape}", path,
                       "depth")
    if not np.all(np.isfinite(d)) or (d.size and d.min() < 0):
        raise BopError("field 'depth': expected finite, non-negative values (0 = no depth)",
                       path, "depth")
    q = np.round(d * MM_PER_M / float(depth_scale))
    if q.size and q.max() > 65535:
        raise BopError(f"field 'depth': max {d.max():.3f} m overflows uint16 with depth_scale "
                       f"{depth_scale} (max {65535 * depth_scale / MM_PER_M:.3f} m)", path, "depth")
    _imwrite(path, q.astype(np.uint16))


def load_image(path) -> np.ndarray:
    """Colour image (png/jpg) -> uint8 (H, W, 3) RGB (grey images are replicated to 3 channels)."""
    im = decode_image_file(path, cv2.IMREAD_COLOR)
    return cv2.cvtColor(im, cv2.COLOR_BGR2RGB)


def save_image(path, rgb) -> None:
    """uint8 (H, W, 3) RGB (or (H, W) grey) -> png/jpg by extension (jpg quality 95)."""
    im = np.asarray(rgb)
    if im.dtype != np.uint8 or not (im.ndim == 2 or (im.ndim == 3 and im.shape[2] == 3)):
        raise BopError(f"field 'rgb': expected uint8 (H, W, 3), got {im.dtype} {im.shape}", path,
                       "rgb")
    _imwrite(path, cv2.cvtColor(im, cv2.COLOR_RGB2BGR) if im.ndim == 3 else im)
