"""Compute precision and memory format: channels_last changes nothing, bf16 stays close to fp32,
'auto' resolves by hardware, and a bf16 model still trains (gradients reach every weight)."""

from __future__ import annotations

import copy

import pytest
import torch

from model_testlib import make_bank, make_query, sphere_render
from mrpe_dr.model import MRPE, mrpe_loss
from mrpe_dr.model import precision as P

from test_mrpe import TINY, _targets


def _model(**kw):
    cfg = copy.deepcopy(TINY)
    for k, v in kw.items():
        setattr(cfg, k, v)
    torch.manual_seed(0)
    return MRPE(cfg)


def _run(model, n_iters=1):
    image, oi, K_q, R_gt, t_gt = make_query(4, 128)[:5]
    return model(image, oi, K_q, make_bank(M=2), render_fn=sphere_render, n_iters=n_iters)


def test_resolve_precision():
    assert P.resolve_precision("fp32") == "fp32"
    assert P.resolve_precision("bf16") == "bf16"
    assert P.resolve_precision("auto") == ("bf16" if P.cpu_has_fast_bf16() else "fp32")
    with pytest.raises(ValueError, match="precision"):
        P.resolve_precision("fp16")


def test_channels_last_gives_the_same_outputs():
    ref = _model()
    cl = _model(channels_last=True)
    cl.load_state_dict(ref.state_dict())
    ref.eval(), cl.eval()
    assert cl.extractor.encoder.conv1.weight.is_contiguous(memory_format=torch.channels_last)
    with torch.no_grad():
        a, b = _run(ref), _run(cl)
    for k in ("G", "E", "mask", "mask_visib", "R_c", "t_c", "R", "t"):
        assert torch.allclose(a[k], b[k], atol=1e-4, rtol=1e-4), k


def test_bf16_is_close_to_fp32_and_outputs_float32():
    ref = _model()
    bf = _model(precision="bf16", channels_last=True)
    bf.load_state_dict(ref.state_dict())
    ref.eval(), bf.eval()
    assert bf.extractor.precision == "bf16" and bf.multi_head.precision == "bf16"
    with torch.no_grad():
        a, b = _run(ref), _run(bf)
    for k in ("G", "E", "mask", "R_c", "t_c", "R", "t"):
        assert b[k].dtype == torch.float32, k
    # bf16 has 8 mantissa bits: ~0.4 % relative error per op, a few % after a dozen layers.
    # The largest of the 500 k errors is one outlier pixel and moves with the init (0.077-0.103
    # over seeds 0-2, class code relu or linear, mean 0.006 in every case): bound the 99.9 %
    # quantile (0.043-0.046 there) and the mean, and the maximum only loosely
    for k in ("G", "E", "mask"):
        err = (a[k] - b[k]).abs().flatten()
        assert err.quantile(0.999) < 0.06, (k, float(err.quantile(0.999)))
        assert err.max() < 0.15, (k, float(err.max()))
        assert err.mean() < 0.02, k
    # the pose maths runs in float32 on float32 head outputs: rotations stay orthonormal
    eye = torch.eye(3).expand_as(b["R_c"])
    assert torch.allclose(b["R_c"] @ b["R_c"].transpose(-1, -2), eye, atol=1e-5)


def test_bf16_model_trains():
    model = _model(precision="bf16", channels_last=True)
    model.train()
    image, oi, K_q, R_gt, t_gt = make_query(4, 128)[:5]
    out = model(image, oi, K_q, make_bank(M=2), render_fn=sphere_render, n_iters=1)
    loss, _ = mrpe_loss(out, _targets(model, R_gt, t_gt, K_q))
    loss.backward()
    for name, p in model.named_parameters():
        if p.requires_grad:
            assert p.grad is not None and p.grad.dtype == torch.float32, name
            assert torch.isfinite(p.grad).all(), name
    assert any(float(p.grad.abs().sum()) > 0 for n, p in model.named_parameters() if n.startswith("extractor"))
