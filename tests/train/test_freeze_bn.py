"""train.freeze_bn: BatchNorm normalises with its running statistics, keeps them, and still trains
its affine weights; the per-object extractor's parts are covered."""

from __future__ import annotations

import torch

from mrpe_dr.model.extractor import ExtractorConfig, FeatureExtractor
from mrpe_dr.train.modes import freeze_batchnorm


def test_freeze_batchnorm_keeps_statistics_and_trains_weights():
    torch.manual_seed(0)
    m = FeatureExtractor(ExtractorConfig(n_objects=2, widths=(8, 8, 8, 8), decoder_widths=(8,) * 6,
                                         per_object="extractor"))
    m.train()
    n = freeze_batchnorm(m)
    bns = [b for b in m.modules() if isinstance(b, torch.nn.BatchNorm2d)]
    assert n == len(bns) > 0 and all(not b.training for b in bns)
    assert m.training  # the rest stays in training mode
    stats = [(b.running_mean.clone(), b.running_var.clone(), int(b.num_batches_tracked)) for b in bns]
    x, obj = torch.rand(3, 3, 128, 128), torch.tensor([0, 1, 1])
    m(x, obj)["G"].sum().backward()
    for b, (mu, var, nb) in zip(bns, stats):
        assert torch.equal(b.running_mean, mu) and torch.equal(b.running_var, var)
        assert int(b.num_batches_tracked) == nb
    assert all(b.weight.grad is not None and b.weight.grad.abs().sum() > 0 for b in bns)
    # eval-mode BatchNorm on one row gives that row what it gives it in any batch
    with torch.no_grad():
        one = m(x[1:2], obj[1:2])["G"]
        torch.testing.assert_close(m(x, obj)["G"][1:2], one)
    # without the freeze the statistics move
    m.train()
    m(x, obj)
    assert any(not torch.equal(b.running_mean, mu) for b, (mu, _, _) in zip(bns, stats))
