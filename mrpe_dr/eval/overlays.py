"""Overlay pictures: GT (green) and estimate (red) silhouette contours, and their contact sheet."""

from __future__ import annotations

from collections import defaultdict
from pathlib import Path

import numpy as np

from ..data import bop
from ..data.validate import nearest_rotation
from .config import MM
from .data import _im_targets, _is_rotation, _rows_mm, _valid_gt_ids


def _sample_images(images, n):
    if n <= 0 or not images:
        return []
    idx = np.unique(np.round(np.linspace(0, len(images) - 1, min(n, len(images)))).astype(int))
    return [images[k] for k in idx]


def _overlays(cfg, split, rows, renderer, out: Path, notes: list) -> list[Path]:
    from .. import viz
    from ..metrics.matching import preselect_estimates

    ims = _sample_images(split["images"], cfg.n_overlays)
    if (out / "overlays").is_dir():  # pictures of an earlier run would mix with these
        for p in (out / "overlays").glob("*.png"):
            p.unlink()
    if not ims:
        return []
    pre = preselect_estimates(_rows_mm(rows), split["targets"], -1)
    by_im = defaultdict(list)
    for (s, i, o), lst in pre.items():
        for _, e in lst:
            by_im[(s, i)].append(e)
    im_targets = _im_targets(split["targets"])
    rend_ids = set(renderer.obj_ids)
    paths, tiles, labels = [], [], []
    for s, i in ims:
        try:
            rgb = bop.load_image(bop.rgb_path(cfg.dataset, cfg.split, s, i))
        except (bop.BopError, OSError, ValueError) as e:
            notes.append(f"overlay scene {s} im {i}: image not read ({e})")
            continue
        H, W = rgb.shape[:2]
        K = split["cams"][(s, i)]["K"]
        gts = split["gts"][(s, i)]
        gt_list = [gts[g] for g in _valid_gt_ids(gts, im_targets[(s, i)])
                   if gts[g]["obj_id"] in rend_ids]
        est_list = [e for e in by_im.get((s, i), []) if e["obj_id"] in rend_ids
                    and _is_rotation(e["R"])]
        items = [(g["obj_id"], nearest_rotation(g["R"]), g["t"], "gt") for g in gt_list]
        items += [(e["obj_id"], nearest_rotation(e["R"]), e["t"] / MM, "est") for e in est_list]
        img = rgb.copy()
        if items:
            r = renderer.render([o for o, *_ in items], np.stack([it[1] for it in items]),
                                np.stack([it[2] for it in items]), K, H, W)
            masks = r["mask"][:, 0].numpy() > 0.5
            for (o, _, _, kind), m in zip(items, masks):
                col = (0, 255, 0) if kind == "gt" else (255, 0, 0)
                viz.draw_mask_contour(img, m, col, 1)
            for (o, _, _, kind), m in zip(items, masks):
                if not m.any():
                    continue
                ys, xs = np.nonzero(m)
                col = (0, 255, 0) if kind == "gt" else (255, 60, 60)
                org = (int(xs.min()), max(10, int(ys.min()) - 2)) if kind == "gt" else \
                    (int(xs.max()) - 8, min(H - 3, int(ys.max()) + 11))
                viz.put_label(img, str(o), org=org, color=col, scale=0.4)
        p = viz.save_png(out / "overlays" / f"{s:06d}_{i:06d}.png", img)
        paths.append(p)
        tiles.append(img)
        labels.append(f"s{s} im{i}: {len(gt_list)} gt, {len(est_list)} est")
    if tiles:
        import cv2

        th = min(240, max(t.shape[0] for t in tiles))
        tw = int(round(th * tiles[0].shape[1] / tiles[0].shape[0]))
        tiles = [cv2.resize(t, (tw, th), interpolation=cv2.INTER_AREA) for t in tiles]
        viz.save_png(out / "overlays.png", viz.contact_sheet(tiles, labels=labels))
    return paths

