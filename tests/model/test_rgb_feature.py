"""The paper's (R, G, B) geometric feature: surface colours looked up from coordinates (vertex
colours and textures), the encoding, and the network's requirements."""

from __future__ import annotations

import mrpe_dr  # noqa: F401

import numpy as np
import pytest
import torch
import trimesh

from model_testlib import make_bank, make_query, sphere_render
from mrpe_dr.geometry.encoding import normalization_params
from mrpe_dr.model import MRPE, ExtractorConfig, MRPEConfig, PoseHeadConfig, decode_geometry, encode_geometry
from mrpe_dr.render.colors import SurfaceColors, texture_vertex_colors


def _coloured_box():
    m = trimesh.creation.box([0.06, 0.04, 0.02]).subdivide().subdivide()
    v = np.asarray(m.vertices)
    col = np.clip((v - v.min(0)) / np.ptp(v, 0) * 255, 0, 255).astype(np.uint8)  # colour = position
    return m, col


def test_lookup_returns_the_vertex_colours_and_zero_outside():
    m, col = _coloured_box()
    sc = SurfaceColors({5: m.vertices}, {5: col})
    c, s = normalization_params(np.asarray(m.vertices))
    vn = (np.asarray(m.vertices) - c) / s
    n = len(vn)
    coords = torch.zeros(1, 3, 1, n)
    coords[0, :, 0] = torch.from_numpy(vn.T).float()
    mask = torch.ones(1, 1, 1, n)
    mask[0, 0, 0, 0] = 0
    out = sc.lookup([5], coords, mask)
    assert out.shape == (1, 3, 1, n)
    exp = torch.from_numpy(col.T.astype(np.float32) / 255)
    assert torch.allclose(out[0, :, 0, 1:], exp[:, 1:], atol=1e-6)
    assert (out[0, :, 0, 0] == 0).all()
    with pytest.raises(KeyError, match="object 6"):
        sc.lookup([6], coords, mask)


def test_rendered_coordinates_get_the_colour_of_their_surface_point():
    """Render the box; every object pixel's looked-up colour is within one vertex spacing of the
    colour the position formula gives at the rendered point."""
    from mrpe_dr.geometry import random_rotations
    from mrpe_dr.render import FeatureRenderer

    m, col = _coloured_box()
    r = FeatureRenderer({1: m})
    R = random_rotations(2, generator=torch.Generator().manual_seed(0))
    t = torch.tensor([[0.0, 0.0, 0.3], [0.01, 0.0, 0.35]])
    K = torch.tensor([[150.0, 0, 32], [0, 150.0, 32], [0, 0, 1]])
    out = r.render([1, 1], R, t, K, 64, 64)
    sc = SurfaceColors({1: m.vertices}, {1: col})
    rgb = sc.lookup([1, 1], out["coords"], out["mask"])
    c, s = r.norm_params[1]
    v = np.asarray(m.vertices)
    p = out["coords"].double().numpy().transpose(0, 2, 3, 1) * float(s) + np.asarray(c)
    want = (p - v.min(0)) / np.ptp(v, 0)
    msk = out["mask"][:, 0].numpy() > 0.5
    err = np.abs(rgb.numpy().transpose(0, 2, 3, 1)[msk] - want[msk])
    # vertex spacing after two subdivisions: 1/4 of each side -> half a spacing = 1/8 in colour
    assert err.max() < 0.13 and err.mean() < 0.06
    assert (rgb.numpy().transpose(0, 2, 3, 1)[~msk] == 0).all()


def test_texture_lookup_at_pixel_centres_and_v_up():
    tex = np.zeros((2, 2, 3), np.uint8)
    tex[0, 0] = (255, 0, 0)   # top-left
    tex[0, 1] = (0, 255, 0)   # top-right
    tex[1, 0] = (0, 0, 255)   # bottom-left
    tex[1, 1] = (255, 255, 0)
    uv = np.array([[0.25, 0.75], [0.75, 0.75], [0.25, 0.25], [0.75, 0.25]])
    out = texture_vertex_colors(uv, tex)
    assert out.tolist() == [[255, 0, 0], [0, 255, 0], [0, 0, 255], [255, 255, 0]]


def test_rgb_encoding_and_network_requirements():
    coords = torch.zeros(1, 3, 2, 2)
    color = torch.tensor([0.0, 0.5, 1.0]).view(1, 3, 1, 1).expand(1, 3, 2, 2)
    mask = torch.tensor([[1.0, 0.0], [1.0, 1.0]]).view(1, 1, 2, 2)
    G = encode_geometry(coords, mask, "rgb", color=color)
    assert G[0, :, 0, 0].tolist() == [-1.0, 0.0, 1.0] and (G[0, :, 0, 1] == 0).all()
    with pytest.raises(ValueError, match="needs the surface colour"):
        encode_geometry(coords, mask, "rgb")
    with pytest.raises(ValueError, match="nothing to decode"):
        decode_geometry(G, "rgb")

    torch.manual_seed(0)
    cfg = MRPEConfig(extractor=ExtractorConfig(n_objects=2, widths=(8, 8, 16, 16), depths=(1, 1, 1, 1),
                                               decoder_widths=(16, 16, 16, 16, 8, 8), embed_dim=8,
                                               feature="rgb"),
                     head=PoseHeadConfig(conv_widths=(8, 8, 16), fc_dims=(16, 16)))
    model = MRPE(cfg)
    bank = make_bank()
    image, obj_index, K_q, _, _ = make_query(2, 128)
    with pytest.raises(ValueError, match="with_colors"):
        model(image, obj_index, K_q, bank, sphere_render, n_iters=1)

    class _Grey:
        def lookup(self, obj_ids, coords, mask):
            return (mask > 0.5).float().expand_as(coords) * 0.5

    cbank = bank.with_colors(_Grey())
    assert cbank.color.shape == (*bank.R.shape[:2], 3, 64, 64)
    with pytest.raises(ValueError, match="returns 'color'"):
        model(image, obj_index, K_q, cbank, sphere_render, n_iters=1)

    def render_with_color(*a):
        r = sphere_render(*a)
        return dict(r, color=_Grey().lookup(None, r["coords"], r["mask"]))

    out = model(image, obj_index, K_q, cbank, render_with_color, n_iters=1)
    assert out["G"].shape == (2, 3, 64, 64)
    assert cbank.to(dtype=torch.float64).color.dtype == torch.float64
