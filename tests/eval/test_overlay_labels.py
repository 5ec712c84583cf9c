"""Labels of the overlay pictures (issue 29): one legible draw per label, not two that read as
"1gtt,1estt" (a thick outline pass whose glyph advance drifts away from the text)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from eval_testlib import gt_rows
from mrpe_dr import eval as ev
from mrpe_dr import viz
from mrpe_dr.data import bop

LABEL = "s1 im0: 1 gt, 1 est"


def _near_ink(text, org, shape, scale=0.4) -> np.ndarray:
    """Pixels within 1 px of the glyphs of one ``text`` draw (bool (H, W))."""
    ink = viz.text_mask(text, org, shape, scale) > 0
    return cv2.dilate(ink.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0


@pytest.mark.parametrize("grey", [False, True])
def test_put_label_changes_only_the_pixels_of_one_draw(grey):
    img = np.full((40, 200, 3), 120, np.uint8)
    img = img[..., 0].copy() if grey else img
    viz.put_label(img, LABEL, org=(3, 20), color=(255, 255, 255))
    changed = (img != 120) if grey else (img != 120).any(-1)
    near = _near_ink(LABEL, (3, 20), img.shape)
    assert changed.any() and not (changed & ~near).any()  # a drifting second pass fails here
    full = viz.text_mask(LABEL, (3, 20), img.shape) == 1.0
    assert full.any() and (img[full] == 255).all()  # the glyphs in the label's colour...
    halo = img[near & (viz.text_mask(LABEL, (3, 20), img.shape) == 0)]
    assert (halo <= 120).all() and halo.mean() < 60  # ...on a dark halo


def test_put_label_on_a_view_and_at_the_border():
    sheet = np.full((50, 220, 3), 90, np.uint8)
    tile = np.full((30, 200, 3), 90, np.uint8)
    alone = viz.put_label(tile.copy(), LABEL)
    viz.put_label(sheet[5:35, 10:210], LABEL)  # a non-contiguous view, as contact_sheet draws
    assert np.array_equal(sheet[5:35, 10:210], alone)
    edge = viz.put_label(np.zeros((8, 8, 3), np.uint8), LABEL, org=(-30, 40))  # off the image
    assert not edge.any()


def test_contact_sheet_draws_each_label_once(monkeypatch):
    tiles = [np.full((60, 80, 3), 100 + 20 * k, np.uint8) for k in range(3)]
    calls = []
    orig = viz.put_label
    monkeypatch.setattr(viz, "put_label", lambda img, text, *a, **k: calls.append(text) or
                        orig(img, text, *a, **k))
    sheet = viz.contact_sheet(tiles, cols=3, labels=["a", "b", "c"])
    assert calls == ["a", "b", "c"]
    monkeypatch.undo()
    for k, t in enumerate(tiles):  # each tile of the sheet is the tile with its label drawn once
        x = 2 + k * (80 + 2)
        assert np.array_equal(sheet[2:62, x:x + 80], viz.put_label(t.copy(), "abc"[k]))


def test_eval_overlay_sheet_has_one_label_per_tile(tiny_ds, tmp_path, monkeypatch):
    """The eval's overlays.png: every tile carries its label drawn once over the picture of
    overlays/ (scaled as the sheet scales it), and nothing else is drawn twice."""
    root = tiny_ds["root"]
    csv = tmp_path / "gt.csv"
    bop.save_results_csv(csv, gt_rows(root))
    calls = []
    orig = viz.put_label

    def counting(img, text, *a, **k):
        calls.append((text, tuple(k.get("org", a[0] if a else (3, 12)))))
        return orig(img, text, *a, **k)
    monkeypatch.setattr(viz, "put_label", counting)
    out = tmp_path / "out"
    assert ev.main(["--dataset", str(root), "--results", str(csv), "--out", str(out),
                    "vsd=false", "n_overlays=2"]) == 0
    monkeypatch.undo()
    pngs = sorted((out / "overlays").glob("*.png"))
    assert len(pngs) == 2
    tile_labels = [t for t, _ in calls if t.startswith("s")]
    assert len(tile_labels) == 2 == len(set(tile_labels)), calls
    assert len(calls) == len(set(calls)), calls  # no label drawn twice at the same place
    sheet = bop.load_image(out / "overlays.png")
    first = bop.load_image(pngs[0])
    th = min(240, first.shape[0])
    tw = int(round(th * first.shape[1] / first.shape[0]))
    tile = cv2.resize(first, (tw, th), interpolation=cv2.INTER_AREA)
    assert np.array_equal(sheet[2:2 + th, 2:2 + tw], viz.put_label(tile, tile_labels[0]))
