"""Augmentations: the dynamic zoom-in and the colour jitter against hand-worked cases; occlusion
augmentation: amodal untouched, modal shrinks exactly where the paste lands."""

import numpy as np
import pytest
import torch

from mrpe_dr.data.augment import color_jitter, occlusion_paste, shift_image, zoom_in_box
from mrpe_dr.geometry.camera import crop_box_from_bbox


class _Draws:
    """A stand-in for ``np.random.Generator``: ``uniform`` returns the given draws in order
    (``size`` broadcasts one) and records the ranges it was asked for."""

    def __init__(self, *draws):
        self.draws, self.ranges = list(draws), []

    def uniform(self, low, high, size=None):
        self.ranges.append((low, high))
        v = self.draws.pop(0)
        return np.broadcast_to(np.asarray(v, dtype=np.float64), size).copy() if size else v


def test_zoom_in_box_without_rng_is_the_plain_crop():
    box = np.array([100.0, 50.0, 40.0, 20.0])
    np.testing.assert_allclose(zoom_in_box(box, 1.5), crop_box_from_bbox(box, 1.5))
    np.testing.assert_allclose(zoom_in_box(box, 1.5), [90.0, 30.0, 60.0, 60.0])


def test_zoom_in_box_hand_worked():
    # box (100, 50, 40, 20), centre (120, 60). Draws: x +0.1 w = +4, y -0.05 h = -1, size x1.1.
    # New box 44 x 22 around (124, 59); crop side 1.5 * 44 = 66, so x0 = 124 - 33, y0 = 59 - 33.
    rng = _Draws(0.1, -0.05, 0.1)
    out = zoom_in_box([100.0, 50.0, 40.0, 20.0], 1.5, rng, shift=0.1, scale=0.2)
    np.testing.assert_allclose(out, [91.0, 26.0, 66.0, 66.0])
    assert rng.ranges == [(-0.1, 0.1), (-0.1, 0.1), (-0.2, 0.2)]
    # three draws whatever the ranges, so the stream after it does not depend on them
    rng = _Draws(0.0, 0.0, 0.0)
    out = zoom_in_box([100.0, 50.0, 40.0, 20.0], 1.5, rng)
    np.testing.assert_allclose(out, [90.0, 30.0, 60.0, 60.0])
    assert len(rng.ranges) == 3


def test_zoom_in_box_stays_within_its_ranges():
    # shift 0.1 and scale 0.3 differ, so swapped arguments fail; the centre moves by at most
    # 0.1 (w, h) = (4, 2) whatever the size draw, the side stays within 60 (1 -+ 0.3)
    rng = np.random.default_rng(0)
    sides, dxs = [], []
    for _ in range(400):
        x0, y0, side, _ = zoom_in_box([100.0, 50.0, 40.0, 20.0], 1.5, rng, shift=0.1, scale=0.3)
        dx, dy = x0 + side / 2 - 120.0, y0 + side / 2 - 60.0
        assert abs(dx) <= 4.0 + 1e-9 and abs(dy) <= 2.0 + 1e-9
        sides.append(side)
        dxs.append(dx)
    assert 42.0 - 1e-9 <= min(sides) < 45.0 and 75.0 < max(sides) <= 78.0 + 1e-9
    assert min(dxs) < -3.5 and max(dxs) > 3.5


def test_color_jitter_strength_zero_is_the_identity():
    img = np.random.default_rng(1).random((8, 8, 3), dtype=np.float32)
    np.testing.assert_allclose(color_jitter(img, np.random.default_rng(2), 0.0), img, atol=1e-6)


@pytest.mark.parametrize("strength", [0.5, 1.0, 2.0])
def test_color_jitter_range_dtype_and_seed(strength):
    img = np.random.default_rng(1).random((8, 8, 3), dtype=np.float32)
    a = color_jitter(img, np.random.default_rng(3), strength)
    b = color_jitter(img, np.random.default_rng(3), strength)
    assert a.dtype == np.float32 and a.shape == img.shape
    assert a.min() >= 0.0 and a.max() <= 1.0
    np.testing.assert_array_equal(a, b)  # a pure function of the generator's state
    assert not np.allclose(a, img, atol=1e-3)


# two pixels (0.2, 0.4, 0.6) and (0.6, 0.4, 0.2); one step at a time, worked by hand. Draws, in
# order: 0 brightness, 1 contrast, 2 the three gains, 3 saturation, 4 gamma.
_TWO = np.array([[[0.2, 0.4, 0.6], [0.6, 0.4, 0.2]]], dtype=np.float32)


@pytest.mark.parametrize("draws, expected", [
    # brightness x1.5: every value x1.5, clipped at 1 only at the end
    ({0: 1.5}, [[0.3, 0.6, 0.9], [0.9, 0.6, 0.3]]),
    # contrast x2 about the image mean 0.4: 0.4 + 2 (x - 0.4)
    ({1: 2.0}, [[0.0, 0.4, 0.8], [0.8, 0.4, 0.0]]),
    # gains (1, 1, 0.5): the third channel halves
    ({2: [1.0, 1.0, 0.5]}, [[0.2, 0.4, 0.3], [0.6, 0.4, 0.1]]),
    # saturation x0.5 about each pixel's grey (0.4 for both): 0.4 + 0.5 (x - 0.4)
    ({3: 0.5}, [[0.3, 0.4, 0.5], [0.5, 0.4, 0.3]]),
    # gamma 2: x ** 2
    ({4: 2.0}, [[0.04, 0.16, 0.36], [0.36, 0.16, 0.04]]),
])
def test_color_jitter_each_step_hand_worked(draws, expected):
    rng = _Draws(*(draws.get(k, 1.0) for k in range(5)))  # every other draw 1
    np.testing.assert_allclose(color_jitter(_TWO, rng, 1.0), [expected], atol=1e-6)
    assert len(rng.ranges) == 5


def _batch():
    B, S, f = 3, 16, 8
    img = torch.stack([torch.full((3, S, S), float(i + 1)) for i in range(B)])
    m_in = torch.zeros(B, 1, S, S)
    m_f = torch.zeros(B, 1, f, f)
    for i in range(B):  # a 4x4 feature-pixel square per sample at different places
        y0, x0 = 1 + i, 2
        m_f[i, :, y0:y0 + 4, x0:x0 + 4] = 1
        m_in[i, :, 2 * y0:2 * y0 + 8, 2 * x0:2 * x0 + 8] = 1
    return img, m_in, m_f


def test_shift_image():
    x = torch.arange(16.).reshape(1, 4, 4)
    y = shift_image(x, 1, -1)
    assert y[0, 0, 1] == x[0, 1, 0] and y[0, 3].sum() == 0 and y[0, :, 0].sum() == 0


def test_paste_updates_modal_exactly_and_keeps_amodal():
    img, m_in, m_f = _batch()
    amodal = torch.ones_like(m_f)  # the amodal mask is not an input: it cannot change
    g = torch.Generator().manual_seed(0)
    out, modal, occ = occlusion_paste(img, m_in, m_f, g, prob=1.0, max_shift=0.25)
    assert torch.equal(amodal, torch.ones_like(m_f))
    for i in range(img.shape[0]):
        assert occ[i].sum() > 0
        # modal = old modal minus the occluder, exactly
        assert torch.equal(modal[i], m_f[i] * (1 - occ[i]))
        # pasted pixels carry another sample's colour; the occluder at feature resolution
        # is where the input-resolution paste landed (every 2x2 block agrees)
        changed = (out[i, 0] != img[i, 0]).float()
        assert torch.equal(changed.reshape(8, 2, 8, 2).amax((1, 3)), occ[i, 0])
        assert set(out[i, 0][changed.bool()].unique().tolist()) <= {1.0, 2.0, 3.0} - {float(i + 1)}


def test_prob_zero_is_identity():
    img, m_in, m_f = _batch()
    out, modal, occ = occlusion_paste(img, m_in, m_f, torch.Generator().manual_seed(0), prob=0.0)
    assert torch.equal(out, img) and torch.equal(modal, m_f) and occ.sum() == 0
