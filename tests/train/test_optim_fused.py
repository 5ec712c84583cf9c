"""``optim.fused``: AdamW's fused kernel, set after construction and after a resume."""

import copy
import importlib

import pytest
import torch

ADAM = importlib.import_module("torch.optim.adam")  # where AdamW's kernels are chosen

from mrpe_dr.train.optim import set_adamw_fused


def _params(seed: int = 0) -> list[torch.nn.Parameter]:
    g = torch.Generator().manual_seed(seed)
    return [torch.nn.Parameter(torch.randn(*s, generator=g)) for s in [(7, 5), (5,), (3, 4, 2, 2)]]


def _run(opt: torch.optim.Optimizer, params, steps: int, seed: int = 1) -> None:
    g = torch.Generator().manual_seed(seed)
    for _ in range(steps):
        for p in params:
            p.grad = torch.randn(p.shape, generator=g).to(p.dtype)
        opt.step()


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_fused_after_construction_runs_torchs_fused_kernel(dtype, monkeypatch):
    calls = []
    fused_fn = ADAM._fused_adam

    def counting(*a, **k):
        calls.append(1)
        return fused_fn(*a, **k)
    monkeypatch.setattr(ADAM, "_fused_adam", counting)
    a, b, c = ([p.to(dtype).detach().requires_grad_() for p in _params()] for _ in range(3))
    native = torch.optim.AdamW(a, lr=1e-2, weight_decay=0.1, fused=True)
    switched = torch.optim.AdamW(b, lr=1e-2, weight_decay=0.1)
    set_adamw_fused(switched, True)
    plain = torch.optim.AdamW(c, lr=1e-2, weight_decay=0.1, fused=True)
    set_adamw_fused(plain, False)
    assert switched.param_groups[0]["fused"] is True and not plain.param_groups[0]["fused"]
    assert switched._step_supports_amp_scaling and not plain._step_supports_amp_scaling
    _run(native, a, 5)
    assert len(calls) == 5
    _run(switched, b, 5)
    assert len(calls) == 10  # the switched optimizer runs the fused kernel
    _run(plain, c, 5)
    assert len(calls) == 10  # and the one switched off does not
    for pa, pb, pc in zip(a, b, c):
        assert torch.equal(pa, pb)  # the same kernel, the same numbers
        assert torch.allclose(pb, pc, atol=1e-6, rtol=0)  # the same update as the default


def test_resume_from_a_default_state_switches_to_fused_and_continues_the_update():
    ref_p = _params()
    ref = torch.optim.AdamW(ref_p, lr=1e-2, weight_decay=0.1)
    _run(ref, ref_p, 3)
    saved = copy.deepcopy(ref.state_dict())  # written by the default implementation (fused None)
    saved_p = [q.detach().clone() for q in ref_p]
    _run(ref, ref_p, 2, seed=2)

    p = _params()
    opt = torch.optim.AdamW(p, lr=1e-2, weight_decay=0.1)
    set_adamw_fused(opt, True)
    _run(opt, p, 3, seed=3)  # other weights and moments, which the resume replaces
    with torch.no_grad():
        for q, v in zip(p, saved_p):
            q.copy_(v)
    opt.load_state_dict(saved)
    assert opt.param_groups[0]["fused"] is None  # load_state_dict put the saved choice back
    set_adamw_fused(opt, True)
    assert opt.param_groups[0]["fused"] is True
    _run(opt, p, 2, seed=2)
    for a, b in zip(p, ref_p):
        assert torch.allclose(a, b, atol=1e-6, rtol=0)


def test_fused_is_left_off_for_parameters_without_a_fused_kernel():
    p = [torch.nn.Parameter(torch.zeros(3)), torch.nn.Parameter(torch.zeros(2, device="meta"))]
    opt = torch.optim.AdamW(p)
    set_adamw_fused(opt, True)
    assert opt.param_groups[0]["fused"] is None


def test_fused_update_of_channels_last_convs_equals_the_default():
    """The training's conv weights are channels_last; autograd gives their gradients the same
    strides (the layout the fused kernel needs), and the two updates agree."""
    nets = []
    for _ in range(2):
        torch.manual_seed(0)
        nets.append(torch.nn.Sequential(torch.nn.Conv2d(3, 8, 3), torch.nn.ReLU(),
                                        torch.nn.Conv2d(8, 4, 3)).to(memory_format=torch.channels_last))
    opts = [torch.optim.AdamW(n.parameters(), lr=1e-2, weight_decay=0.1) for n in nets]
    set_adamw_fused(opts[0], False)
    set_adamw_fused(opts[1], True)
    x = torch.randn(2, 3, 9, 9, generator=torch.Generator().manual_seed(1)).to(
        memory_format=torch.channels_last)
    for _ in range(3):
        nets[0](x).square().mean().backward()
        for p, q in zip(nets[0].parameters(), nets[1].parameters()):
            assert p.grad.stride() == p.stride()
            q.grad = p.grad.clone()  # the same numbers in the same layout
        for o in opts:
            o.step()
            o.zero_grad()
    for p, q in zip(nets[0].parameters(), nets[1].parameters()):
        assert p.dim() != 4 or not p.is_contiguous()  # the test is about channels_last weights
        assert torch.allclose(p, q, atol=1e-6, rtol=0)

