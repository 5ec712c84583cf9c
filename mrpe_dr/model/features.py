"""Geometric features of coordinate images: the target of G_q and the content of G_r and G_m.

Pure torch, batched over any leading dims. A geometric feature (DESIGN point 3) is one of

* ``'pe'``: gamma_N(X, Y, Z) of the normalized object coordinates, 6N channels (the paper's);
* ``'xyz'``: the coordinates themselves, 3 channels;
* ``'xyz_ray'`` / ``'pe_ray'``: the coordinates with the object-frame ray direction d;
* ``'rgb'``: the unlit surface colour (not decodable to coordinates).

:func:`encode_geometry` makes it from ``coords (..., 3, H, W)`` and a mask, :func:`decode_geometry`
inverts it on the object, :func:`resize_to_features` brings a crop to the 64x64 feature grid.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from ..geometry import (decode_positional_encoding, decode_positional_encoding_image,
                        positional_encoding, positional_encoding_image)
from .extractor import FEATURE_SIZE, FEATURE_TYPES

__all__ = ["encode_geometry", "decode_geometry", "needs_rays", "resize_to_features"]


def encode_geometry(coords: torch.Tensor, mask: torch.Tensor, feature: str = "pe",
                    n_freqs: int = 5, rays: torch.Tensor | None = None,
                    color: torch.Tensor | None = None) -> torch.Tensor:
    """Geometric feature of a coordinate image: the target of G_q and the content of G_r, G_m.

    coords (...,3,H,W) normalized object coords, mask (...,1,H,W) -> (...,C_g,H,W), 0 on the
    background (``mask <= 0.5``):

    * ``'pe'``: ``positional_encoding_image(coords, mask, n_freqs)``, gamma_N(X,Y,Z), 6N channels;
    * ``'xyz'``: the coords themselves, 3 channels;
    * ``'xyz_ray'``: ``[coords, rays]``, 6 channels;
    * ``'pe_ray'``: gamma_N of the 6-vector ``(X, Y, Z, d)`` (layout of ``positional_encoding``
      with D = 6: per frequency 6 sines then 6 cosines), 12N channels;
    * ``'rgb'``: ``2 color - 1`` (the unlit surface colour in [0,1] mapped to [-1,1]), 3 channels.

    ``rays`` (...,3,H,W): the unit ray directions in the object frame
    (:func:`mrpe_dr.geometry.camera.object_ray_directions`), required by the ``*_ray`` types;
    ``color`` (...,3,H,W): the surface colour (:class:`mrpe_dr.render.SurfaceColors`), required
    by ``'rgb'``.
    """
    obj = mask > 0.5 if mask.dtype != torch.bool else mask
    zero = torch.zeros((), dtype=coords.dtype, device=coords.device)
    if feature == "pe":
        return positional_encoding_image(coords, mask, n_freqs, background=0.0)
    if feature == "xyz":
        return torch.where(obj, coords, zero)
    if feature in ("xyz_ray", "pe_ray"):
        if rays is None or rays.shape != coords.shape:
            raise ValueError(f"feature {feature!r} needs the ray directions (rays) of shape "
                             f"{tuple(coords.shape)}, got {None if rays is None else tuple(rays.shape)}")
        x = torch.cat((coords, rays.to(coords)), dim=-3)
        if feature == "pe_ray":
            x = positional_encoding(x.movedim(-3, -1), n_freqs).movedim(-1, -3)
        return torch.where(obj, x, zero)
    if feature == "rgb":
        if color is None or color.shape != coords.shape:
            raise ValueError(f"feature 'rgb' needs the surface colour (color) of shape "
                             f"{tuple(coords.shape)}, got {None if color is None else tuple(color.shape)}")
        return torch.where(obj, 2.0 * color.to(coords) - 1.0, zero)
    raise ValueError(f"unknown geometric feature {feature!r} (expected one of {list(FEATURE_TYPES)})")


def decode_geometry(G: torch.Tensor, feature: str = "pe", n_freqs: int = 5,
                    min_amplitude: float = 0.0) -> torch.Tensor:
    """Normalized object coordinates (...,3,H,W) from a geometric feature image (...,C_g,H,W):
    the inverse of :func:`encode_geometry` on the object (coarse-to-fine phase unwrapping for the
    PE types, :func:`~mrpe_dr.geometry.encoding.decode_positional_encoding`, whose
    ``min_amplitude`` skips the frequencies predicted with less amplitude)."""
    if feature == "xyz":
        return G
    if feature == "xyz_ray":
        return G[..., :3, :, :]
    if feature == "pe":
        return decode_positional_encoding_image(G, n_freqs, min_amplitude)
    if feature == "pe_ray":
        x = decode_positional_encoding(G.movedim(-3, -1), n_freqs, dim=6,
                                       min_amplitude=min_amplitude).movedim(-1, -3)
        return x[..., :3, :, :]
    if feature == "rgb":
        raise ValueError("feature 'rgb' holds colours, not coordinates: nothing to decode (the PnP "
                         "baseline and the coordinate error need a coordinate feature)")
    raise ValueError(f"unknown geometric feature {feature!r} (expected one of {list(FEATURE_TYPES)})")


def needs_rays(feature: str) -> bool:
    """Whether a geometric feature type includes the ray direction d."""
    return feature.endswith("_ray")


def resize_to_features(image: torch.Tensor, size: int = FEATURE_SIZE) -> torch.Tensor:
    """(B,3,S,S) -> (B,3,size,size) by area averaging (identity when S == size)."""
    if image.shape[-1] == size and image.shape[-2] == size:
        return image
    return F.interpolate(image, size=(size, size), mode="area")
