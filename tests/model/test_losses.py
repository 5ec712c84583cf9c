"""Losses: zero for perfect predictions, hand-computed values otherwise, symmetry, sums."""

from __future__ import annotations

import pytest
import torch

from mrpe_dr.geometry import axis_angle_to_matrix, grid_loss, random_rotations
from mrpe_dr.model.losses import LossConfig, MRPELoss, feature_losses, masked_l1, mrpe_loss, pose_loss

from model_testlib import make_K


def _feature_targets(B=2, C=30, seed=0):
    g = torch.Generator().manual_seed(seed)
    mask = torch.zeros(B, 1, 64, 64)
    mask[:, :, 16:48, 20:40] = 1.0
    mask_visib = mask.clone()
    mask_visib[:, :, 16:30] = 0.0  # partly occluded
    G_gt = (torch.rand(B, C, 64, 64, generator=g) * 2 - 1) * mask
    return G_gt, mask_visib, mask


def _poses(B=3, seed=0):
    g = torch.Generator().manual_seed(seed)
    R = random_rotations(B, generator=g)
    t = torch.tensor([0.0, 0.0, 0.6]) + 0.02 * torch.randn(B, 3, generator=g)
    K = torch.stack([make_K(220.0)] * B)
    return R, t, K


def test_masked_l1_normalisation():
    pred = torch.zeros(1, 2, 4, 4)
    target = torch.zeros(1, 2, 4, 4)
    mask = torch.zeros(1, 1, 4, 4)
    mask[..., :2, :] = 1  # 8 pixels
    target[:, 0, 0, 0] = 1.6  # one masked element off by 1.6
    target[:, 1, 3, 3] = 100.0  # unmasked: ignored
    torch.testing.assert_close(masked_l1(pred, target, mask), torch.tensor(1.6 / (8 * 2)))
    assert masked_l1(pred, target, torch.zeros_like(mask)) == 0


def test_feature_losses_zero_for_perfect_predictions():
    G_gt, mv, m = _feature_targets()
    L_G, L_E, L_M = feature_losses(G_gt.clone(), torch.zeros_like(G_gt), mv.clone(), m.clone(), G_gt, mv, m)
    assert L_G == 0 and L_E == 0 and L_M == 0


def test_feature_losses_hand_values():
    G_gt, mv, m = _feature_targets()
    G = G_gt + 0.1 * mv - 0.7 * (1 - mv)  # off by 0.1 on the supervised pixels, 0.7 elsewhere
    E = torch.zeros_like(G)
    L_G, L_E, L_M = feature_losses(G, E, torch.full_like(mv, 0.5), m, G_gt, mv, m)
    torch.testing.assert_close(L_G, torch.tensor(0.1))  # only the modal-mask pixels count
    torch.testing.assert_close(L_E, torch.tensor(0.1))  # target |G - G_gt| = 0.1 there, E = 0
    torch.testing.assert_close(L_M, torch.tensor(0.5))  # modal off by 0.5 everywhere, amodal exact
    # E equal to the true error is perfect
    _, L_E2, _ = feature_losses(G, (G - G_gt).abs(), mv, m, G_gt, mv, m)
    assert L_E2 < 1e-7


def test_error_target_is_detached():
    G_gt, mv, m = _feature_targets()
    G = (G_gt + 0.3).requires_grad_(True)
    E = torch.zeros_like(G, requires_grad=True)
    _, L_E, _ = feature_losses(G, E, mv, m, G_gt, mv, m)
    L_E.backward()
    assert G.grad is None or G.grad.abs().sum() == 0
    assert E.grad.abs().sum() > 0


def test_pose_loss_zero_at_gt_positive_elsewhere_and_shapes():
    R, t, K = _poses()
    L = pose_loss(R, t, R, t, K, 0.1)
    assert L.shape == (3,) and L.max() < 1e-6
    R2 = axis_angle_to_matrix(torch.tensor([0.0, 0.0, 0.3])) @ R
    L2 = pose_loss(R2, t, R, t, K, 0.1)
    assert (L2 > 0.01).all()
    torch.testing.assert_close(L2, grid_loss(R2, t, R, t, K, 64, 0.1))
    # extra pose dims (B, M)
    Rc = torch.stack([R, R2], dim=1)
    tc = torch.stack([t, t + 0.01], dim=1)
    Lc = pose_loss(Rc, tc, R, t, K, torch.full((3,), 0.1))
    assert Lc.shape == (3, 2)
    torch.testing.assert_close(Lc[:, 1], grid_loss(R2, t + 0.01, R, t, K, 64, 0.1))


def test_pose_loss_symmetric_objects():
    """A pose equal to a symmetric equivalent of the GT costs ~0 with the symmetries, > 0 without."""
    R, t, K = _poses()
    B = R.shape[0]
    R_s = axis_angle_to_matrix(torch.tensor([0.0, 0.0, torch.pi]))  # 180 deg about z
    t_s = torch.tensor([0.0, 0.0, 0.004])  # BOP discrete symmetries may carry an offset
    sym_R = torch.stack([torch.eye(3), R_s]).expand(B, 2, 3, 3)
    sym_t = torch.stack([torch.zeros(3), t_s]).expand(B, 2, 3)
    R_eq, t_eq = R @ R_s, (R @ t_s[:, None])[..., 0] + t
    assert (pose_loss(R_eq, t_eq, R, t, K, 0.1) > 0.1).all()
    assert pose_loss(R_eq, t_eq, R, t, K, 0.1, sym_R=sym_R, sym_t=sym_t).max() < 1e-5
    assert pose_loss(R, t, R, t, K, 0.1, sym_R=sym_R, sym_t=sym_t).max() < 1e-6


def _fake_out(G_gt, mv, m, R, t, M=4, n_ref=2, dR=None):
    B = R.shape[0]
    Rp = R if dR is None else dR @ R
    return dict(G=G_gt.clone(), E=torch.zeros_like(G_gt), mask_visib=mv.clone(), mask=m.clone(),
                R_c=Rp[:, None].expand(B, M, 3, 3), t_c=t[:, None].expand(B, M, 3),
                refined=[(Rp, t)] * n_ref)


def test_total_loss_zero_for_perfect_predictions_and_sums():
    R, t, K = _poses(B=2)
    G_gt, mv, m = _feature_targets(B=2)
    target = dict(G=G_gt, mask_visib=mv, mask=m, R=R, t=t, K=K, diameter=torch.full((2,), 0.1))
    total, parts = mrpe_loss(_fake_out(G_gt, mv, m, R, t), target)
    assert total < 1e-5
    for k in ("L_G", "L_E", "L_M", "feat", "pose_candidates", "pose_refined", "total"):
        assert isinstance(parts[k], float)
        assert parts[k] < 1e-5
    # wrong rotations: candidate term = M x single-pose grid loss, refined = iterations x it
    dR = axis_angle_to_matrix(torch.tensor([0.2, 0.0, 0.0]))
    total, parts = MRPELoss(LossConfig())(_fake_out(G_gt, mv, m, R, t, M=4, n_ref=2, dR=dR), target)
    single = grid_loss(dR @ R, t, R, t, K, 64, 0.1).mean()
    torch.testing.assert_close(torch.tensor(parts["pose_candidates"]), 4 * single)
    torch.testing.assert_close(torch.tensor(parts["pose_refined"]), 2 * single)
    torch.testing.assert_close(torch.tensor(parts["pose_refined_1"]), single)
    torch.testing.assert_close(total, 6 * single)
    # lambda weighs the feature terms
    out = _fake_out(G_gt, mv, m, R, t)
    out["mask"] = torch.full_like(m, 0.25)
    m_err = (out["mask"] - m).abs().mean()
    total, parts = mrpe_loss(out, target, LossConfig(lambda_feat=20.0))
    torch.testing.assert_close(total, 20 * m_err, atol=1e-5, rtol=1e-5)
    assert parts["L_M"] > 0 and parts["L_G"] == 0


def test_weighted_masked_l1_hand_worked():
    from mrpe_dr.model.losses import masked_l1

    pred = torch.zeros(1, 2, 2, 2)
    tgt = torch.zeros(1, 2, 2, 2)
    tgt[0, 0] = 1.0   # channel 0 off by 1 everywhere
    tgt[0, 1] = 3.0   # channel 1 off by 3 everywhere
    mask = torch.tensor([[[[1.0, 0.0], [1.0, 0.0]]]])
    assert float(masked_l1(pred, tgt, mask)) == pytest.approx(2.0)
    assert float(masked_l1(pred, tgt, mask, torch.tensor([1.0, 1.0]))) == pytest.approx(2.0)
    assert float(masked_l1(pred, tgt, mask, torch.tensor([1.0, 0.0]))) == pytest.approx(1.0)
    assert float(masked_l1(pred, tgt, mask, torch.tensor([1.0, 3.0]))) == pytest.approx((1 + 9) / 4)
    assert float(masked_l1(pred, tgt, torch.zeros_like(mask), torch.tensor([1.0, 3.0]))) == 0.0


def test_pe_frequency_curriculum_hand_worked():
    from mrpe_dr.model.losses import pe_channel_weights, pe_frequency_weights

    w = lambda p: pe_frequency_weights(5, p, curriculum=0.4).tolist()  # noqa: E731
    # 4 ramped frequencies, each over a slot of 0.4 / 4 = 0.1 of training
    assert w(0.0) == [1, 0, 0, 0, 0]
    assert w(0.05) == pytest.approx([1, 0.5, 0, 0, 0])
    assert w(0.1) == pytest.approx([1, 1, 0, 0, 0])
    assert w(0.25) == pytest.approx([1, 1, 1, 0.5, 0])
    assert w(0.4) == w(0.9) == [1, 1, 1, 1, 1]
    assert pe_frequency_weights(3, 0.0).tolist() == [1, 1, 1]              # no curriculum
    assert pe_frequency_weights(3, 0.0, 0.5, base=[2, 1, 0.5]).tolist() == [2, 0, 0]
    assert pe_frequency_weights(3, 1.0, 0.5, base=[2, 1, 0.5]).tolist() == [2, 1, 0.5]
    with pytest.raises(ValueError, match="one per frequency"):
        pe_frequency_weights(3, 0.5, base=[1, 1])
    cw = pe_channel_weights(torch.tensor([1.0, 0.5]))
    assert cw.tolist() == [1] * 6 + [0.5] * 6  # 3 sines + 3 cosines per frequency


def test_loss_config_refuses_bad_frequency_weights():
    with pytest.raises(ValueError, match="pe_curriculum"):
        LossConfig(pe_curriculum=1.5).validate()
    with pytest.raises(ValueError, match="pe_freq_weights"):
        LossConfig(pe_freq_weights=(0.0, 0.0)).validate()


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_instance_frequency_l1_hand_worked(dtype):
    """Two crops, one frequency of 2 channels: crop 0 has one pixel off by 1 in both channels,
    crop 1 three pixels exactly right (and one off by 5 outside its mask). Per crop: 1 and 0, so
    the instance-weighted mean is 0.5, where the pixel-weighted :func:`per_frequency_l1` is 1/4."""
    from mrpe_dr.model.losses import instance_frequency_l1, per_frequency_l1

    pred, target = torch.zeros(2, 2, 2, 2, dtype=dtype), torch.zeros(2, 2, 2, 2, dtype=dtype)
    mask = torch.zeros(2, 1, 2, 2, dtype=dtype)
    mask[0, 0, 0, 0] = 1
    pred[0, :, 0, 0] = 1.0
    mask[1, 0, 0, :] = 1
    mask[1, 0, 1, 0] = 1
    pred[1, :, 1, 1] = 5.0
    per = instance_frequency_l1(pred, target, mask, 1)
    assert per.shape == (2, 1) and per.dtype == dtype
    assert torch.allclose(per, torch.tensor([[1.0], [0.0]], dtype=dtype))
    assert float(per_frequency_l1(pred, target, mask, 1)) == pytest.approx(0.25)


def test_instance_frequency_l1_is_the_per_crop_loop():
    """Each row equals the per-crop computation eval-features did before (the mean over the
    crop's masked pixels, per channel, then over the channels of each frequency); an empty crop
    gives 0; a channel count that is not a multiple of the frequencies is refused."""
    from mrpe_dr.model.losses import instance_frequency_l1

    torch.manual_seed(0)
    pred, gt = torch.rand(3, 12, 5, 5), torch.rand(3, 12, 5, 5)
    mask = (torch.rand(3, 1, 5, 5) > 0.4).float()
    mask[2] = 0.0
    per = instance_frequency_l1(pred, gt, mask, 2)
    for k in range(2):
        mk = mask[k, 0] > 0.5
        loop = (pred[k] - gt[k]).abs()[:, mk].mean(1).view(2, -1).mean(1)
        assert torch.allclose(per[k], loop, atol=1e-6)
    assert torch.equal(per[2], torch.zeros(2))
    with pytest.raises(ValueError, match="13 channels are not 2 frequencies"):
        instance_frequency_l1(torch.zeros(1, 13, 2, 2), torch.zeros(1, 13, 2, 2), torch.ones(1, 1, 2, 2), 2)


def test_per_frequency_l1_means_to_the_unweighted_masked_l1():
    from mrpe_dr.model.losses import masked_l1, per_frequency_l1

    torch.manual_seed(0)
    pred, gt = torch.rand(2, 12, 4, 4), torch.rand(2, 12, 4, 4)
    mask = (torch.rand(2, 1, 4, 4) > 0.5).float()
    f = per_frequency_l1(pred, gt, mask, 2)
    assert f.shape == (2,)
    assert torch.allclose(f.mean(), masked_l1(pred, gt, mask))
    # entry k only sees the channels of 2^k
    assert torch.allclose(f[1], masked_l1(pred[:, 6:], gt[:, 6:], mask))
    pred2 = pred.clone()
    pred2[:, :6] = gt[:, :6]
    assert float(per_frequency_l1(pred2, gt, mask, 2)[0]) == 0.0
