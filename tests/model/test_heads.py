"""Pose heads: channel bookkeeping and the identity ("no update") initialisation."""

from __future__ import annotations

import pytest
import torch

from mrpe_dr.geometry import IDENTITY_6D, rotation_6d_to_matrix
from mrpe_dr.model.heads import (PoseHead, PoseHeadConfig, multi_reference_channels,
                                 query_feature, reference_feature, render_feature,
                                 single_reference_channels)


def test_channel_counts_match_the_paper():
    N = 5
    g = 6 * N
    assert multi_reference_channels(g) == (12 * N + 5) + (6 * N + 5)
    assert single_reference_channels(g) == (12 * N + 5) + (6 * N + 2)
    B = 2
    G, E = torch.rand(B, g, 64, 64), torch.rand(B, g, 64, 64)
    img, m1, m2 = torch.rand(B, 3, 64, 64), torch.rand(B, 1, 64, 64), torch.rand(B, 1, 64, 64)
    F_q = query_feature(G, E, img, m1, m2)
    assert F_q.shape == (B, 12 * N + 5, 64, 64)
    torch.testing.assert_close(F_q[:, g:2 * g], E)  # layout [G, E, I, M-, M+]
    torch.testing.assert_close(F_q[:, -1:], m2)
    assert reference_feature(G, img, m1, m2).shape == (B, 6 * N + 5, 64, 64)
    assert render_feature(G, m1, m2).shape == (B, 6 * N + 2, 64, 64)


@pytest.mark.parametrize("cfg", [PoseHeadConfig(), PoseHeadConfig(conv_widths=(8, 16, 16), fc_dims=(32, 16))])
def test_identity_at_init(cfg):
    torch.manual_seed(0)
    head = PoseHead(100, cfg)
    v_rot, v_xyz = head(torch.randn(3, 100, 64, 64) * 5)
    assert v_rot.shape == (3, 6) and v_xyz.shape == (3, 3)
    torch.testing.assert_close(v_rot, torch.tensor(IDENTITY_6D).expand(3, 6), rtol=0, atol=0)
    torch.testing.assert_close(v_xyz, torch.zeros(3, 3), rtol=0, atol=0)
    torch.testing.assert_close(rotation_6d_to_matrix(v_rot), torch.eye(3).expand(3, 3, 3))


def test_head_responds_to_input_once_trained_off_zero():
    torch.manual_seed(0)
    head = PoseHead(20, PoseHeadConfig(conv_widths=(8, 16, 16), fc_dims=(32, 16)))
    for lin in (head.rot, head.xyz):
        torch.nn.init.normal_(lin.weight, std=0.1)
    a, _ = head(torch.randn(1, 20, 64, 64))
    b, _ = head(torch.randn(1, 20, 64, 64))
    assert (a - b).abs().max() > 1e-4
    with pytest.raises(ValueError, match="expects"):
        head(torch.randn(1, 21, 64, 64))


def test_config_validation():
    with pytest.raises(ValueError, match="groups"):
        PoseHead(10, PoseHeadConfig(conv_widths=(8, 12, 16), groups=8))
    with pytest.raises(ValueError, match="conv_widths"):
        PoseHead(10, PoseHeadConfig(conv_widths=(8, 16)))


def test_forward_pairs_equals_the_concatenation():
    """The split first conv (query part once, reference part per pair) is forward(concat)."""
    from mrpe_dr.model import PoseHead, PoseHeadConfig

    torch.manual_seed(0)
    head = PoseHead(13 + 7, PoseHeadConfig(conv_widths=(8, 8, 16), fc_dims=(16, 16), groups=4))
    for lin in (head.rot, head.xyz):  # non-zero outputs, so the comparison means something
        torch.nn.init.normal_(lin.weight, std=0.1)
    q = torch.randn(3, 13, 64, 64, dtype=torch.float64)
    r = torch.randn(3, 4, 7, 64, 64, dtype=torch.float64)
    head = head.double()
    x = torch.cat((q[:, None].expand(3, 4, 13, 64, 64), r), dim=2).flatten(0, 1)
    a_rot, a_xyz = head(x)
    b_rot, b_xyz = head(q, r)
    assert b_rot.shape == (12, 6) and b_xyz.shape == (12, 3)
    assert torch.allclose(a_rot, b_rot, atol=1e-10) and torch.allclose(a_xyz, b_xyz, atol=1e-10)
    # gradients too: the weight split is a view of the one conv weight
    ga = torch.autograd.grad(a_rot.sum() + a_xyz.sum(), head.convs[0].weight)[0]
    gb = torch.autograd.grad(b_rot.sum() + b_xyz.sum(), head.convs[0].weight)[0]
    assert torch.allclose(ga, gb, atol=1e-9)
    with pytest.raises(ValueError, match="pairs"):
        head(q, r[:, :, :5])


def test_shared_references_and_query_conv_equal_the_concatenation():
    """``r_index`` (distinct references, each sample pointing at its object's) and a
    precomputed ``yq = query_conv(q)`` give forward(concat) and its gradients, with respect to
    the weights and to both inputs."""
    from mrpe_dr.model import PoseHead, PoseHeadConfig

    torch.manual_seed(0)
    head = PoseHead(13 + 7, PoseHeadConfig(conv_widths=(8, 8, 16), fc_dims=(16, 16), groups=4)).double()
    for lin in (head.rot, head.xyz):
        torch.nn.init.normal_(lin.weight, std=0.1)
    q = torch.randn(5, 13, 64, 64, dtype=torch.float64, requires_grad=True)
    r = torch.randn(3, 2, 7, 64, 64, dtype=torch.float64, requires_grad=True)  # 3 objects, M = 2
    idx = torch.tensor([0, 2, 2, 1, 0])
    x = torch.cat((q[:, None].expand(5, 2, 13, 64, 64), r[idx]), dim=2).flatten(0, 1)
    a = head(x)
    b = head(q, r, r_index=idx)
    c = head(q, r, r_index=idx, yq=head.query_conv(q))
    for got in (b, c):
        assert got[0].shape == (10, 6) and got[1].shape == (10, 3)
        assert torch.allclose(a[0], got[0], atol=1e-10) and torch.allclose(a[1], got[1], atol=1e-10)
    wrt = (head.convs[0].weight, head.fc[1].weight, q, r)
    ga = torch.autograd.grad(a[0].sum() + a[1].square().sum(), wrt)
    for got in (b, c):
        gb = torch.autograd.grad(got[0].sum() + got[1].square().sum(), wrt)
        for u, v in zip(ga, gb):
            assert torch.allclose(u, v, atol=1e-9)
    # M = 1 with a shared yq is the single-reference head's refinement call
    m = torch.randn(5, 7, 64, 64, dtype=torch.float64)
    d = head(torch.cat((q, m), dim=1))
    e = head(q, m[:, None], yq=head.query_conv(q))
    assert torch.allclose(d[0], e[0], atol=1e-10) and torch.allclose(d[1], e[1], atol=1e-10)
    with pytest.raises(ValueError, match="r_index"):
        head(q, r, r_index=idx[:3])


@pytest.mark.parametrize("precision", ["fp32", "bf16"])
def test_prepare_casts_once_to_the_compute_format(precision):
    """``prepare``: the conv input's dtype (bf16 under 'bf16') and NHWC order in one copy, and
    a no-op on a tensor already prepared; the head's output does not depend on it."""
    from mrpe_dr.model import PoseHead, PoseHeadConfig

    torch.manual_seed(0)
    head = PoseHead(20, PoseHeadConfig(conv_widths=(8, 8, 16), fc_dims=(16, 16), groups=4))
    for lin in (head.rot, head.xyz):
        torch.nn.init.normal_(lin.weight, std=0.1)
    head.precision, head.channels_last = precision, True
    head.to(memory_format=torch.channels_last)
    x = torch.randn(2, 20, 64, 64)
    p = head.prepare(x)
    assert p.is_contiguous(memory_format=torch.channels_last)
    assert p.dtype == (torch.bfloat16 if precision == "bf16" else torch.float32)
    assert head.prepare(p) is p
    a, b = head(x), head(p)
    assert torch.equal(a[0], b[0]) and torch.equal(a[1], b[1])


def _dead_fc1_units(fc_activation: str, steps: int = 40) -> int:
    """Units of the first FC layer that get no gradient on fresh inputs after ``steps`` AdamW
    steps at lr 1e-3 (the CPU recipe's) on non-negative inputs (what the convs hand the FC)."""
    torch.manual_seed(0)
    head = PoseHead(8, PoseHeadConfig(conv_widths=(16, 32, 32), fc_dims=(64, 32), groups=4,
                                      fc_activation=fc_activation))
    opt = torch.optim.AdamW(head.parameters(), lr=1e-3, weight_decay=1e-4)
    g = torch.Generator().manual_seed(1)
    w = torch.randn(9, 8, generator=g)
    for _ in range(steps):
        x = torch.rand(16, 8, 64, 64, generator=g)
        y = torch.tanh(x.mean((2, 3)) @ w.T) * 0.2  # a target that depends on the input
        v_rot, v_xyz = head(x)
        loss = (torch.cat((v_rot - head.identity_6d, v_xyz), 1) - y).abs().mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    x = torch.rand(64, 8, 64, 64, generator=g)
    v_rot, v_xyz = head(x)
    grad = torch.autograd.grad(v_rot.square().sum() + v_xyz.square().sum(), head.fc[1].weight)[0]
    return int((grad.abs().sum(dim=1) == 0).sum())


def test_leaky_fc_units_keep_their_gradient_where_relu_units_die():
    """The reason for ``fc_activation='leaky_relu'``: with ReLU, AdamW at lr 1e-3 on the first
    FC's large non-negative fan-in pushes units below zero for every input within a few dozen
    steps (no gradient ever again; on bench-one all 256 units of the refinement head by step 500);
    leaky units all keep a gradient."""
    assert _dead_fc1_units("relu") > 0
    assert _dead_fc1_units("leaky_relu") == 0


def test_fc_activation_choice_and_old_checkpoints_build_relu(tmp_path):
    from mrpe_dr.checkpoint import build_model, load_checkpoint, save_checkpoint
    from mrpe_dr.config import ConfigError, from_dict, to_dict
    from mrpe_dr.model import MRPE, ExtractorConfig, MRPEConfig

    assert isinstance(PoseHead(10, PoseHeadConfig()).fc[2], torch.nn.LeakyReLU)
    assert type(PoseHead(10, PoseHeadConfig(fc_activation="relu")).fc[2]) is torch.nn.ReLU
    with pytest.raises(ValueError, match="fc_activation"):
        PoseHead(10, PoseHeadConfig(fc_activation="gelu"))
    with pytest.raises(ConfigError, match="fc_activation"):
        from_dict(MRPEConfig, {"head": {"fc_activation": "tanh"}})
    # a checkpoint written before the option: its model_config has no fc_activation -> ReLU
    cfg = MRPEConfig(extractor=ExtractorConfig(n_freqs=2, widths=(8, 8, 8, 8),
                                               decoder_widths=(8,) * 6, embed_dim=4, n_objects=1),
                     head=PoseHeadConfig(conv_widths=(8, 8, 8), fc_dims=(8, 8), groups=4,
                                         fc_activation="relu"))
    model = MRPE(cfg)
    mc = to_dict(cfg)
    del mc["head"]["fc_activation"]
    path = save_checkpoint(tmp_path / "old.pt", {"model": model.state_dict(), "model_config": mc,
                                                 "obj_ids": [1], "n_freqs": 2})
    net = build_model(load_checkpoint(path))
    assert type(net.single_head.fc[2]) is torch.nn.ReLU and type(net.multi_head.fc[4]) is torch.nn.ReLU
