"""Pictures: loss-curve plots, pose overlays and contact sheets (numpy + cv2, no matplotlib).

Images are RGB uint8 (H, W, 3) in memory; ``save_png`` converts to cv2's BGR on disk and writes
atomically.
"""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np

from .fsio import atomic_write_bytes

__all__ = ["save_png", "plot_curves", "draw_mask_contour", "contact_sheet", "put_label", "text_mask",
           "PALETTE"]

PALETTE = np.array([[230, 25, 75], [60, 180, 75], [255, 225, 25], [0, 130, 200], [245, 130, 48],
                    [145, 30, 180], [70, 240, 240], [240, 50, 230], [210, 245, 60], [250, 190, 212],
                    [0, 128, 128], [220, 190, 255], [170, 110, 40], [255, 250, 200], [128, 0, 0],
                    [170, 255, 195], [128, 128, 0], [255, 215, 180], [0, 0, 128], [128, 128, 128],
                    [255, 255, 255]], dtype=np.uint8)


def save_png(path, rgb: np.ndarray) -> Path:
    """Write an RGB (or grey) uint8 image as PNG atomically."""
    img = rgb if rgb.ndim == 2 else cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2BGR)
    ok, buf = cv2.imencode(".png", img)
    if not ok:
        raise RuntimeError(f"could not encode {path}")
    return atomic_write_bytes(path, buf.tobytes())


def text_mask(text: str, org=(3, 12), shape=(16, 64), scale: float = 0.4) -> np.ndarray:
    """Coverage (H, W) float32 in [0, 1] of ``text`` drawn once, 1 px strokes, antialiased, with
    its baseline starting at ``org`` (x, y) in an image of ``shape`` (H, W)."""
    m = np.zeros(shape[:2], np.uint8)
    cv2.putText(m, text, (int(org[0]), int(org[1])), cv2.FONT_HERSHEY_SIMPLEX, scale, 255, 1,
                cv2.LINE_AA)
    return m.astype(np.float32) / 255.0


def put_label(img: np.ndarray, text: str, org=(3, 12), color=(255, 255, 255), scale: float = 0.4):
    """Draw ``text`` legibly on an RGB (H, W, 3) or grey (H, W) uint8 image, in place (a view of
    a bigger image too): the glyphs of one draw, in ``color``, on a 1 px dark halo of the same
    glyphs. (Not a second, thicker ``cv2.putText``: its glyph advance grows with the thickness,
    so the outline drifts right along the string and the label reads as two.)"""
    (tw, th), base = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, scale, 1)
    x0, y0 = max(0, int(org[0]) - 2), max(0, int(org[1]) - th - 2)
    x1, y1 = min(img.shape[1], int(org[0]) + tw + 3), min(img.shape[0], int(org[1]) + base + 3)
    if x1 <= x0 or y1 <= y0:
        return img
    ink = text_mask(text, (int(org[0]) - x0, int(org[1]) - y0), (y1 - y0, x1 - x0), scale)
    halo = cv2.dilate(ink, np.ones((3, 3), np.uint8))
    if img.ndim == 3:
        ink, halo = ink[..., None], halo[..., None]
        col = np.asarray(color, np.float32)[: img.shape[2]]
    else:
        col = np.float32(np.mean(color))
    roi = img[y0:y1, x0:x1].astype(np.float32) * (1.0 - halo)  # dark halo
    roi = roi * (1.0 - ink) + col * ink
    img[y0:y1, x0:x1] = np.clip(np.rint(roi), 0, 255).astype(img.dtype)
    return img


def plot_curves(series: dict[str, tuple[list, list]], title: str = "", width: int = 900,
                height: int = 420, log_y: bool = True) -> np.ndarray:
    """Line plot of named (x, y) series on one axis; returns an RGB image.

    Args:
        series: name -> (xs, ys).
        log_y: logarithmic y axis (losses).
    """
    img = np.full((height, width, 3), 255, np.uint8)
    L, R, T, B = 70, 160, 30, 40
    pts = [(np.asarray(x, float), np.asarray(y, float)) for x, y in series.values()]
    pts = [(x[np.isfinite(y)], y[np.isfinite(y)]) for x, y in pts]
    xs = np.concatenate([x for x, _ in pts if len(x)] or [np.zeros(1)])
    ys = np.concatenate([y for _, y in pts if len(y)] or [np.ones(1)])
    if log_y:
        ys = ys[ys > 0] if (ys > 0).any() else np.ones(1)
    tf = (lambda v: np.log10(np.maximum(v, 1e-12))) if log_y else (lambda v: v)
    x0, x1 = float(xs.min()), float(xs.max()) if xs.max() > xs.min() else float(xs.min()) + 1
    y0, y1 = float(tf(ys).min()), float(tf(ys).max())
    if y1 - y0 < 1e-9:
        y0, y1 = y0 - 0.5, y1 + 0.5
    to_px = lambda x, y: (int(L + (x - x0) / (x1 - x0) * (width - L - R)),
                          int(height - B - (tf(y) - y0) / (y1 - y0) * (height - T - B)))
    cv2.rectangle(img, (L, T), (width - R, height - B), (0, 0, 0), 1)
    for k in range(5):
        yv = y0 + (y1 - y0) * k / 4
        py = int(height - B - k / 4 * (height - T - B))
        cv2.line(img, (L, py), (width - R, py), (225, 225, 225), 1)
        lab = f"{10 ** yv:.3g}" if log_y else f"{yv:.3g}"
        cv2.putText(img, lab, (5, py + 4), cv2.FONT_HERSHEY_SIMPLEX, 0.35, (0, 0, 0), 1, cv2.LINE_AA)
    for k in range(5):
        xv = x0 + (x1 - x0) * k / 4
        px = int(L + k / 4 * (width - L - R))
        cv2.putText(img, f"{xv:.0f}", (px - 10, height - B + 15), cv2.FONT_HERSHEY_SIMPLEX, 0.35,
                    (0, 0, 0), 1, cv2.LINE_AA)
    for n, ((name, _), (x, y)) in enumerate(zip(series.items(), pts)):
        col = tuple(int(c) for c in PALETTE[n % len(PALETTE)][::-1][::-1])
        if len(x) > 1:
            poly = np.array([to_px(a, b) for a, b in zip(x, y) if not log_y or b > 0], np.int32)
            if len(poly) > 1:
                cv2.polylines(img, [poly], False, col, 1, cv2.LINE_AA)
        cv2.line(img, (width - R + 10, T + 15 + 16 * n), (width - R + 30, T + 15 + 16 * n), col, 2)
        cv2.putText(img, name, (width - R + 35, T + 19 + 16 * n), cv2.FONT_HERSHEY_SIMPLEX, 0.4,
                    (0, 0, 0), 1, cv2.LINE_AA)
    if title:
        cv2.putText(img, title, (L, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    return img


def draw_mask_contour(img: np.ndarray, mask: np.ndarray, color, thickness: int = 1) -> np.ndarray:
    """Draw the outer contours of a boolean mask on an RGB image (in place)."""
    cnts, _ = cv2.findContours(mask.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    cv2.drawContours(img, cnts, -1, tuple(int(c) for c in color), thickness, cv2.LINE_AA)
    return img


def contact_sheet(tiles: list[np.ndarray], cols: int | None = None, pad: int = 2,
                  labels: list[str] | None = None) -> np.ndarray:
    """Grid of equally sized RGB/grey tiles (grey ones are expanded) with optional labels."""
    if not tiles:
        raise ValueError("contact_sheet needs at least one tile")
    tiles = [np.repeat(t[..., None], 3, 2) if t.ndim == 2 else t for t in tiles]
    h, w = tiles[0].shape[:2]
    cols = cols or int(math.ceil(math.sqrt(len(tiles))))
    rows = int(math.ceil(len(tiles) / cols))
    sheet = np.full((rows * (h + pad) + pad, cols * (w + pad) + pad, 3), 40, np.uint8)
    for k, t in enumerate(tiles):
        r, c = divmod(k, cols)
        y, x = pad + r * (h + pad), pad + c * (w + pad)
        sheet[y:y + h, x:x + w] = t
        if labels and k < len(labels) and labels[k]:
            put_label(sheet[y:y + h, x:x + w], labels[k])
    return sheet
