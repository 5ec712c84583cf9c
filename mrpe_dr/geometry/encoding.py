"""Normalised object coordinates and their NeRF positional encoding (pure torch).

Conventions (DESIGN.md):

* Normalised object coordinates ``p_n = (p - c) / s`` with ``c`` the centre of the model's
  axis-aligned bounding box and ``s`` half its largest extent, so ``p_n`` lies in ``[-1, 1]^3``
  (the largest extent exactly spans ``[-1, 1]``) and an object symmetric about its bbox centre is
  symmetric about 0.
* Positional encoding with ``N`` frequencies (Mildenhall et al. 2020, without the identity term):
  ``gamma(x) = [sin(2^0 pi x), cos(2^0 pi x), sin(2^1 pi x), cos(2^1 pi x), ...,
  cos(2^(N-1) pi x)]`` where each block applies to all ``D`` coordinates of ``x`` (for ``D = 3``:
  3 sines then 3 cosines per frequency), giving ``2 D N`` channels (``6N``; 30 for ``N = 5``).
  Channel ``2 D k + d`` is ``sin(2^k pi x_d)`` and channel ``2 D k + D + d`` is ``cos(2^k pi x_d)``.
* Images are channel-first ``(..., C, H, W)``. Background pixels (``mask <= 0.5``) of an encoded
  image hold the constant ``background`` in every channel.
"""

from __future__ import annotations

import math

import numpy as np
import torch

__all__ = ["normalization_params", "normalize_coords", "positional_encoding",
           "positional_encoding_image", "pe_channels", "decode_positional_encoding",
           "decode_positional_encoding_image", "GATE_AMPLITUDE"]

GATE_AMPLITUDE = 0.8
"""The ``min_amplitude`` to decode a *network's* PE prediction with (the PnP baseline's and
``eval.features``' gated default): within 0.2 % d of the best number of decoded frequencies on
the bench-lm and bench-one checkpoints (docs/results.md, 2026-12-18). Exact encodings decode
alike with any value <= 1."""


def pe_channels(n_freqs: int = 5, dim: int = 3) -> int:
    """Number of channels of :func:`positional_encoding`: ``2 * dim * n_freqs``."""
    return 2 * dim * n_freqs


def normalization_params(vertices):
    """Bbox centre and half the largest bbox extent of a point set.

    Args:
        vertices: (N, 3) torch tensor or numpy array (any units; metres in the package).
    Returns:
        ``(center (3,), scale ())`` of the same kind as ``vertices`` (numpy: float64).
    """
    is_np = not isinstance(vertices, torch.Tensor)
    v = torch.from_numpy(np.asarray(vertices, dtype=np.float64)) if is_np else vertices
    if v.dim() != 2 or v.shape[1] != 3 or v.shape[0] == 0:
        raise ValueError(f"vertices must have shape (N, 3) with N > 0, got {tuple(v.shape)}")
    lo, hi = v.min(0).values, v.max(0).values
    center = 0.5 * (lo + hi)
    scale = 0.5 * (hi - lo).max()
    if not bool(scale > 0):
        raise ValueError("vertices are all the same point: the normalisation scale is 0")
    if is_np:
        return center.numpy(), np.float64(scale.item())
    return center, scale


def normalize_coords(p, center, scale):
    """``(p - center) / scale``. p (..., 3), center (3,) or (..., 3), scale () or (...) (one per point).

    Torch or numpy (the result follows ``p``).
    """
    if isinstance(p, torch.Tensor):
        center = torch.as_tensor(center, dtype=p.dtype, device=p.device)
        scale = torch.as_tensor(scale, dtype=p.dtype, device=p.device)
    else:
        p, center, scale = np.asarray(p), np.asarray(center), np.asarray(scale)
    if scale.ndim > 0:
        scale = scale[..., None]
    return (p - center) / scale


def _frequencies(n_freqs: int, like: torch.Tensor) -> torch.Tensor:
    """The PE's angular frequencies ``pi 2^k``, k = 0..N-1: (N,) in ``like``'s dtype and device."""
    if int(n_freqs) != n_freqs or n_freqs < 1:
        raise ValueError(f"n_freqs must be a positive integer, got {n_freqs}")
    return math.pi * (2.0 ** torch.arange(n_freqs, dtype=like.dtype, device=like.device))


def positional_encoding(x: torch.Tensor, n_freqs: int = 5) -> torch.Tensor:
    """NeRF positional encoding of the last dim (layout in the module docstring).

    Args:
        x: (..., D) (normalised coordinates, D = 3 for object points).
        n_freqs: N >= 1.
    Returns:
        (..., 2 D N).

    Example:
        >>> import torch
        >>> g = positional_encoding(torch.tensor([0.5, 0.0, -0.5]), n_freqs=1)  # sin, cos of pi x
        >>> g.round(decimals=4) + 0.0
        tensor([ 1.,  0., -1.,  0.,  1.,  0.])
    """
    if not isinstance(x, torch.Tensor) or x.dim() < 1:
        raise ValueError("x must be a torch.Tensor of shape (..., D)")
    a = x[..., None, :] * _frequencies(n_freqs, x)[:, None]  # (..., N, D)
    enc = torch.cat((torch.sin(a), torch.cos(a)), dim=-1)  # (..., N, 2D)
    return enc.flatten(-2)


def positional_encoding_image(coords: torch.Tensor, mask: torch.Tensor, n_freqs: int = 5,
                              background: float = 0.0) -> torch.Tensor:
    """Positional encoding of a coordinate image, constant on the background.

    Args:
        coords: (..., 3, H, W) normalised object coordinates.
        mask: (..., 1, H, W) object mask (bool or float; object where ``> 0.5``).
        n_freqs: N.
        background: value of every channel on background pixels.
    Returns:
        (..., 6N, H, W), channel layout of :func:`positional_encoding`.
    """
    if coords.dim() < 3 or coords.shape[-3] != 3:
        raise ValueError(f"coords must have shape (..., 3, H, W), got {tuple(coords.shape)}")
    if mask.dim() < 3 or mask.shape[-3] != 1 or mask.shape[-2:] != coords.shape[-2:]:
        raise ValueError(f"mask must have shape (..., 1, H, W) matching coords {tuple(coords.shape)}, "
                         f"got {tuple(mask.shape)}")
    # positional_encoding's channel layout, computed in image layout (contiguous (..., 6N, H, W),
    # ~2.6x faster than encoding a channels-last view and moving the channels back)
    a = coords.unsqueeze(-4) * _frequencies(n_freqs, coords).view(-1, 1, 1, 1)  # (..., N, 3, H, W)
    enc = torch.stack((torch.sin(a), torch.cos(a)), dim=-4).flatten(-5, -3)  # (..., N*2*3, H, W)
    obj = mask > 0.5 if mask.dtype != torch.bool else mask
    return enc.masked_fill(~obj, background)


def _wrap_pi(a: torch.Tensor) -> torch.Tensor:
    """Wrap angles to (-pi, pi]."""
    return torch.atan2(torch.sin(a), torch.cos(a))


def decode_positional_encoding(g: torch.Tensor, n_freqs: int = 5, dim: int = 3,
                               min_amplitude: float = 0.0) -> torch.Tensor:
    """Coordinates from their positional encoding, coarse to fine (inverse of
    :func:`positional_encoding` on ``(-1, 1]``).

    The lowest frequency gives ``x_0 = atan2(sin(pi x), cos(pi x)) / pi`` unambiguously; each
    higher frequency ``k`` gives the phase ``2^k pi x`` modulo ``2 pi``, and the estimate moves to
    the solution nearest the previous one: ``x_k = x_{k-1} + wrap(phi_k - 2^k pi x_{k-1}) /
    (2^k pi)``. With noisy predictions the fine frequencies sharpen the estimate as long as the
    previous level is within ``1 / 2^k`` of the truth (the unwrapping assumption).

    A frequency a network has not learnt is predicted as (sin, cos) ~ (0, 0), the L1 optimum for
    a phase it cannot tell: its phase is noise, and unwrapping through it moves the estimate by up
    to half its period (levels 1..4 together: up to 0.94 of the [-1, 1] range). With
    ``min_amplitude > 0`` level ``k`` is used for an element only if its amplitude
    ``sqrt(sin^2 + cos^2)`` is at least ``min_amplitude`` and every coarser level was used (the
    chain of unwrapping stops at the first unsure level); level 0 is always used. 0 (default):
    every level, the exact inverse.

    Args:
        g: (..., 2 * dim * n_freqs) encoding in the channel layout of :func:`positional_encoding`.
        min_amplitude: the amplitude a level needs to be used (0: all levels).
    Returns:
        (..., dim) coordinates.
    """
    if g.shape[-1] != 2 * dim * n_freqs:
        raise ValueError(f"expected {2 * dim * n_freqs} channels for n_freqs={n_freqs}, got {g.shape[-1]}")
    gk = g.reshape(*g.shape[:-1], n_freqs, 2, dim)
    x = torch.atan2(gk[..., 0, 0, :], gk[..., 0, 1, :]) / math.pi
    use = None
    for k in range(1, n_freqs):
        w = (2.0 ** k) * math.pi
        s, c = gk[..., k, 0, :], gk[..., k, 1, :]
        step = _wrap_pi(torch.atan2(s, c) - w * x) / w
        if min_amplitude > 0:
            ok = (s * s + c * c) >= min_amplitude ** 2
            use = ok if use is None else use & ok
            step = torch.where(use, step, torch.zeros_like(step))
        x = x + step
    return x


def decode_positional_encoding_image(G: torch.Tensor, n_freqs: int = 5,
                                     min_amplitude: float = 0.0) -> torch.Tensor:
    """(B, 6N, H, W) encoded image -> (B, 3, H, W) normalised coordinates
    (:func:`decode_positional_encoding`, ``min_amplitude`` as there)."""
    return decode_positional_encoding(G.movedim(-3, -1), n_freqs,
                                      min_amplitude=min_amplitude).movedim(-1, -3)
