import math

import numpy as np
import pytest
import torch

from mrpe_dr.geometry.encoding import (normalization_params, normalize_coords, pe_channels,
                                       positional_encoding, positional_encoding_image)

DTYPES = [torch.float32, torch.float64]


def test_normalization_params_hand_case():
    # bbox [0, 2] x [-1, 1] x [0, 4]: centre (1, 0, 2), half the largest extent (4) = 2
    v = np.array([[0.0, -1, 0], [2, 1, 4], [1, 0, 1], [0.5, 0.5, 3]])
    c, s = normalization_params(v)
    assert isinstance(c, np.ndarray) and c.tolist() == [1.0, 0.0, 2.0]
    assert float(s) == 2.0
    pn = normalize_coords(v, c, s)
    assert np.allclose(pn[:2], [[-0.5, -0.5, -1.0], [0.5, 0.5, 1.0]])
    assert np.abs(pn).max() == 1.0
    ct, st = normalization_params(torch.tensor(v, dtype=torch.float32))
    assert isinstance(ct, torch.Tensor) and ct.tolist() == [1.0, 0.0, 2.0] and st.item() == 2.0
    with pytest.raises(ValueError):
        normalization_params(np.zeros((4, 3)))
    with pytest.raises(ValueError):
        normalization_params(np.zeros((4, 2)))


@pytest.mark.parametrize("dtype", DTYPES)
def test_positional_encoding_hand_values_and_layout(dtype):
    x = torch.tensor([0.25, -0.5, 1.0], dtype=dtype)
    e = positional_encoding(x, n_freqs=2)
    assert e.shape == (12,) and pe_channels(2) == 12
    s2 = math.sqrt(0.5)
    expected = torch.tensor([
        # k = 0: sin(pi x), then cos(pi x)
        s2, -1.0, 0.0, s2, 0.0, -1.0,
        # k = 1: sin(2 pi x), then cos(2 pi x)
        1.0, 0.0, 0.0, 0.0, -1.0, 1.0,
    ], dtype=dtype)
    assert torch.allclose(e, expected, atol=1e-6)


@pytest.mark.parametrize("dtype", DTYPES)
def test_positional_encoding_general_channel_formula(dtype):
    x = torch.rand(4, 5, 3, generator=torch.Generator().manual_seed(0)).to(dtype) * 2 - 1
    N = 5
    e = positional_encoding(x, N)
    assert e.shape == (4, 5, 30)
    for k in range(N):
        for d in range(3):
            assert torch.allclose(e[..., 6 * k + d], torch.sin(2 ** k * math.pi * x[..., d]), atol=1e-6)
            assert torch.allclose(e[..., 6 * k + 3 + d], torch.cos(2 ** k * math.pi * x[..., d]), atol=1e-6)
    with pytest.raises(ValueError):
        positional_encoding(x, 0)


def test_positional_encoding_image_background_and_consistency():
    g = torch.Generator().manual_seed(1)
    coords = torch.rand(2, 3, 6, 7, generator=g) * 2 - 1
    mask = torch.rand(2, 1, 6, 7, generator=g) > 0.4
    out = positional_encoding_image(coords, mask.float(), n_freqs=5, background=-1.0)
    assert out.shape == (2, 30, 6, 7)
    ref = positional_encoding(coords.permute(0, 2, 3, 1), 5).permute(0, 3, 1, 2)
    m = mask.expand_as(out)
    assert torch.equal(out[m], ref[m])
    assert (out[~m] == -1.0).all()
    assert torch.equal(positional_encoding_image(coords, mask, background=-1.0), out)  # bool mask
    with pytest.raises(ValueError):
        positional_encoding_image(coords, mask[..., :5])
    assert out.is_contiguous()  # image layout, not a channels-last view
    # any leading dims (the reference bank's (O, M, 3, H, W)), and n_freqs = 1
    out5 = positional_encoding_image(coords.view(1, 2, 3, 6, 7), mask.view(1, 2, 1, 6, 7), 5, -1.0)
    assert torch.equal(out5.view(2, 30, 6, 7), out)
    assert torch.equal(positional_encoding_image(coords, mask, 1, -1.0), out[:, :6])
    # differentiable in the coordinates (zero gradient on the background)
    c = coords.double().requires_grad_(True)
    assert torch.autograd.gradcheck(lambda x: positional_encoding_image(x, mask, 2), (c,))


def test_positional_encoding_grad():
    x = torch.rand(3, 3, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda y: positional_encoding(y, 3), (x,))


@pytest.mark.parametrize("n", [1, 3, 5, 7])
def test_decode_positional_encoding_inverts(n):
    from mrpe_dr.geometry.encoding import decode_positional_encoding, positional_encoding

    x = torch.rand(200, 3, dtype=torch.float64) * 1.98 - 0.99
    assert torch.allclose(decode_positional_encoding(positional_encoding(x, n), n), x, atol=1e-9)


def test_decode_fine_levels_fix_coarse_noise():
    from mrpe_dr.geometry.encoding import decode_positional_encoding, positional_encoding

    g = torch.Generator().manual_seed(0)
    x = torch.rand(500, 3, generator=g, dtype=torch.float64) * 1.8 - 0.9
    enc = positional_encoding(x, 5).reshape(500, 5, 2, 3)
    # perturb the lowest frequency's phase by 0.05 rad (x error 0.016): the finer levels undo it
    ph = torch.atan2(enc[:, 0, 0], enc[:, 0, 1]) + 0.05
    enc[:, 0, 0], enc[:, 0, 1] = torch.sin(ph), torch.cos(ph)
    coarse_only = torch.atan2(enc[:, 0, 0], enc[:, 0, 1]) / torch.pi
    dec = decode_positional_encoding(enc.reshape(500, 30), 5)
    assert (coarse_only - x).abs().mean() > 0.01
    assert (dec - x).abs().max() < 1e-9


def test_decode_min_amplitude_stops_at_unlearnt_levels():
    """Levels predicted with a small amplitude (an unlearnt frequency: random phase, ~0 output)
    are skipped, and so is every finer level; with min_amplitude 0 they move the estimate."""
    from mrpe_dr.geometry.encoding import decode_positional_encoding, positional_encoding

    g = torch.Generator().manual_seed(1)
    x = torch.rand(400, 3, generator=g, dtype=torch.float64) * 1.8 - 0.9
    enc = positional_encoding(x, 4).reshape(400, 4, 2, 3)
    # level 2 (2^2 pi x): random phase at amplitude 0.2; level 3 exact (must then be skipped too,
    # since unwrapping it needs level 2)
    ph = torch.rand(400, 3, generator=g, dtype=torch.float64) * 2 * torch.pi
    enc[:, 2, 0], enc[:, 2, 1] = 0.2 * torch.sin(ph), 0.2 * torch.cos(ph)
    enc = enc.reshape(400, 24)
    exact2 = decode_positional_encoding(positional_encoding(x, 2), 2)  # levels 0, 1 only
    gated = decode_positional_encoding(enc, 4, min_amplitude=0.5)
    torch.testing.assert_close(gated, exact2)
    torch.testing.assert_close(gated, x)
    plain = decode_positional_encoding(enc, 4)
    assert (plain - x).abs().max() > 0.05          # the random level-2 phase moved it
    # hand case, one coordinate: x = 0.3, level 1 at amplitude 0.4 -> kept at 0.3, not at 0.5
    e = positional_encoding(torch.tensor([[0.3]], dtype=torch.float64), 2).reshape(2, 2)
    e[1] = 0.4 * e[1]
    e[0, 0], e[0, 1] = math.sin(math.pi * 0.32), math.cos(math.pi * 0.32)  # level 0 says 0.32
    e = e.reshape(1, 4)
    assert abs(float(decode_positional_encoding(e, 2, dim=1, min_amplitude=0.3)) - 0.3) < 1e-9
    assert abs(float(decode_positional_encoding(e, 2, dim=1, min_amplitude=0.5)) - 0.32) < 1e-9
