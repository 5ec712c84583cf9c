"""The paper's (X, Y, Z, d) geometric features: ray directions against the renderer's hit points,
the encode/decode pair of every feature type, and the whole network on the *_ray types."""

from __future__ import annotations

import math

import mrpe_dr  # noqa: F401

import numpy as np
import pytest
import torch
import trimesh

from model_testlib import make_bank, make_query, sphere_render
from mrpe_dr.geometry import object_ray_directions, random_rotations
from mrpe_dr.geometry.encoding import positional_encoding
from mrpe_dr.model import (MRPE, ExtractorConfig, MRPEConfig, PoseHeadConfig, decode_geometry,
                           encode_geometry, mrpe_loss)
from mrpe_dr.model.extractor import FEATURE_TYPES, geo_channels


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_ray_directions_hand_worked(dtype):
    K = torch.tensor([[100.0, 0, 31.5], [0, 80.0, 20.5], [0, 0, 1]], dtype=dtype)
    d = object_ray_directions(torch.eye(3, dtype=dtype), K, 40, 64)
    assert d.shape == (3, 40, 64) and d.dtype == dtype
    # pixel (31, 20): its centre (31.5, 20.5) is the principal point -> the optical axis
    assert torch.allclose(d[:, 20, 31], torch.tensor([0, 0, 1.0], dtype=dtype), atol=1e-6)
    # pixel (0, 0): centre (0.5, 0.5) -> (-31 / 100, -20 / 80, 1) normalised
    e = torch.tensor([-0.31, -0.25, 1.0], dtype=dtype)
    assert torch.allclose(d[:, 0, 0], e / e.norm(), atol=1e-6)
    # rotated pose: d_obj = R^T d_cam, batched
    a = math.pi / 2
    Rx = torch.tensor([[1, 0, 0], [0, math.cos(a), -math.sin(a)], [0, math.sin(a), math.cos(a)]],
                      dtype=dtype)
    dr = object_ray_directions(torch.stack([torch.eye(3, dtype=dtype), Rx]), K.expand(2, 3, 3), 40, 64)
    assert dr.shape == (2, 3, 40, 64)
    assert torch.allclose(dr[1], torch.einsum("ji,jhw->ihw", Rx, d), atol=1e-6)
    assert torch.allclose(dr.norm(dim=1), torch.ones(2, 40, 64, dtype=dtype), atol=1e-6)


def test_ray_directions_point_from_the_camera_to_the_rendered_surface():
    """At every object pixel, the direction from the camera centre (object frame, -R^T t) to the
    rendered surface point equals the pixel's ray direction."""
    from mrpe_dr.render import FeatureRenderer

    mesh = trimesh.creation.box([0.06, 0.04, 0.03])
    r = FeatureRenderer({1: mesh})
    g = torch.Generator().manual_seed(3)
    R = random_rotations(3, generator=g)
    t = torch.tensor([[0.01, -0.02, 0.4], [0.0, 0.0, 0.3], [-0.03, 0.02, 0.5]])
    K = torch.tensor([[120.0, 0, 32.0], [0, 125.0, 30.0], [0, 0, 1]])
    out = r.render([1, 1, 1], R, t, K, 64, 64)
    c, s = r.norm_params[1]
    p = out["coords"].double() * float(s) + torch.as_tensor(np.asarray(c))[None, :, None, None]
    o = -(R.double().transpose(1, 2) @ t.double()[..., None])[..., 0]  # camera centre, object frame
    v = p - o[:, :, None, None]
    v = v / v.norm(dim=1, keepdim=True)
    d = object_ray_directions(R.double(), K.double().expand(3, 3, 3), 64, 64)
    m = out["mask"][:, 0] > 0.5
    assert m.sum() > 500
    err = (v - d).norm(dim=1)[m]
    assert err.max() < 1e-4


@pytest.mark.parametrize("feature", [f for f in FEATURE_TYPES if f != "rgb"])
def test_encode_decode_every_feature_type(feature):
    g = torch.Generator().manual_seed(0)
    N = 4
    coords = torch.rand(2, 3, 5, 6, generator=g, dtype=torch.float64) * 1.8 - 0.9
    rays = torch.nn.functional.normalize(torch.randn(2, 3, 5, 6, generator=g, dtype=torch.float64), dim=1)
    mask = torch.ones(2, 1, 5, 6)
    mask[:, :, 0] = 0
    G = encode_geometry(coords, mask, feature, N, rays)
    assert G.shape == (2, geo_channels(feature, N), 5, 6)
    assert (G[:, :, 0] == 0).all()  # background
    back = decode_geometry(G, feature, N)
    assert torch.allclose(back[:, :, 1:], coords[:, :, 1:], atol=1e-9)
    if feature == "pe_ray":  # layout: per frequency 6 sines then 6 cosines of (X, Y, Z, d)
        x = torch.cat((coords, rays), 1)[0, :, 2, 3]
        assert torch.allclose(G[0, :, 2, 3], positional_encoding(x, N))
    if feature == "xyz_ray":
        assert torch.equal(G[:, 3:, 1:], rays[:, :, 1:])
    if feature.endswith("_ray"):
        with pytest.raises(ValueError, match="needs the ray directions"):
            encode_geometry(coords, mask, feature, N)


@pytest.mark.parametrize("feature", ["xyz_ray", "pe_ray"])
def test_mrpe_with_ray_features_trains(feature):
    torch.manual_seed(0)
    cfg = MRPEConfig(extractor=ExtractorConfig(n_objects=2, widths=(8, 8, 16, 16), depths=(1, 1, 1, 1),
                                               decoder_widths=(16, 16, 16, 16, 8, 8), embed_dim=8,
                                               feature=feature, n_freqs=3),
                     head=PoseHeadConfig(conv_widths=(8, 8, 16), fc_dims=(16, 16)))
    model = MRPE(cfg)
    C = geo_channels(feature, 3)
    bank = make_bank()
    image, obj_index, K_q, R_gt, t_gt = make_query(2, 128)
    r = sphere_render(None, R_gt, t_gt, K_q, 64, 64)
    with pytest.raises(ValueError, match="needs R and K"):
        model.encode(r["coords"], r["mask"])
    target = dict(G=model.encode(r["coords"], r["mask"], R_gt, K_q), mask_visib=r["mask_visib"],
                  mask=r["mask"], R=R_gt, t=t_gt, K=K_q, diameter=torch.full((2,), 0.1))
    assert target["G"].shape == (2, C, 64, 64)
    out = model(image, obj_index, K_q, bank, sphere_render, n_iters=1)
    assert out["G"].shape == (2, C, 64, 64)
    total, _ = mrpe_loss(out, target)
    total.backward()
    assert torch.isfinite(total)
    assert model.extractor.out.weight.grad.abs().sum() > 0
    assert model.decode(out["G"]).shape == (2, 3, 64, 64)
