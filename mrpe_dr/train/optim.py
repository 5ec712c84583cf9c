"""The optimiser's parts of a training step: AdamW's parameter groups (extractor and pose heads),
its fused kernel on and off, and gradient clipping over the whole network or per part."""

from __future__ import annotations

import torch

__all__ = ["set_adamw_fused", "optimizer_groups", "clip_grad_norms"]


def set_adamw_fused(opt: torch.optim.Optimizer, fused: bool) -> None:
    """Switch ``opt`` (AdamW) to torch's fused kernel, or back to its default implementation.

    Set on every parameter group, after construction and after ``load_state_dict`` (which puts
    back the saved groups' choice). The fused kernel is used only where torch has one for every
    parameter's device and dtype (CPU and CUDA floats); elsewhere the default stays.
    """
    ok = fused and all(p.is_floating_point() and p.device.type in ("cpu", "cuda")
                       for g in opt.param_groups for p in g["params"])
    for g in opt.param_groups:
        g["fused"] = True if ok else None
        g["foreach"] = None
        if ok:  # the fused kernel wants each step count as float32 on its parameter's device
            for p in g["params"]:
                st = opt.state.get(p, {})
                if torch.is_tensor(st.get("step")):
                    st["step"] = st["step"].to(device=p.device, dtype=torch.float32)
    opt._step_supports_amp_scaling = ok  # as Adam.__init__ sets it for the chosen kernel


def optimizer_groups(parts: dict[str, list[torch.nn.Parameter]], lr: float,
                     heads_lr_mult: float = 1.0) -> list[dict]:
    """AdamW's parameter groups: one group of all ``parts`` at ``lr`` when ``heads_lr_mult`` is
    1 (so that checkpoints of one group resume), else the extractor at ``lr`` and the heads at
    ``lr * heads_lr_mult``. ``parts``: ``{'extractor': [...], 'heads': [...]}``."""
    if heads_lr_mult == 1.0:
        return [{"params": [p for ps in parts.values() for p in ps], "lr": lr}]
    return [{"params": list(parts["extractor"]), "lr": lr},
            {"params": list(parts["heads"]), "lr": lr * heads_lr_mult}]


def clip_grad_norms(groups: dict[str, list[torch.nn.Parameter]], max_norm: float,
                    per_group: bool = False) -> dict[str, float]:
    """Clip gradients by their L2 norm and return the norms before clipping.

    ``per_group=False`` clips all groups together, as ``torch.nn.utils.clip_grad_norm_`` does on
    their union: one factor ``min(1, max_norm / total)``. ``per_group=True`` clips each group on
    its own, so a large gradient in one group (the pose heads') does not scale down another's
    (the extractor's). ``max_norm <= 0``: measure only. Parameters without a gradient count 0.

    Returns ``{"total": ..., name: ...}``: the norm of all gradients and of each group's.
    """
    dev = next((p.device for ps in groups.values() for p in ps), torch.device("cpu"))
    # a group without gradients (the heads in the extractor warm-up, the extractor in the heads
    # tail) has the norm 0 on the CPU: move every norm to the parameters' device before stacking
    norms = {k: torch.nn.utils.get_total_norm([p.grad for p in ps if p.grad is not None]).to(dev)
             for k, ps in groups.items()}
    total = torch.linalg.vector_norm(torch.stack(list(norms.values())))
    if max_norm > 0:
        if per_group:
            for k, ps in groups.items():
                torch.nn.utils.clip_grads_with_norm_(ps, max_norm, norms[k])
        else:
            torch.nn.utils.clip_grads_with_norm_([p for ps in groups.values() for p in ps],
                                                 max_norm, total)
    return {"total": float(total), **{k: float(v) for k, v in norms.items()}}
