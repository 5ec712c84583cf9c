"""What the extractor does per object class: the class code and the decoder's live channels.

Two diagnostics of issue 28 (nine objects in one network), read by ``eval-features``:

* :func:`class_code_stats`: per class, the class-code dimensions that can still learn (with the
  old ``class_code='relu'`` a dimension that is negative for a class passes no gradient; with
  ``'linear'`` every one does), the MLP units that are positive, and per AdaIN layer how far the
  classes' ``alpha, beta`` lie apart (the std over classes, averaged over channels): near 0 means
  the class code does not tell the objects apart in that layer;
* :class:`DecoderActivity`: forward hooks on the decoder convs (after AdaIN and ReLU) that keep,
  per class and channel, the largest activation seen; a channel whose largest activation over
  every crop of a class is 0 is dead for that class (it passes that class no gradient).
"""

from __future__ import annotations

import torch
import torch.nn as nn

__all__ = ["class_code_stats", "DecoderActivity"]


def class_code_stats(extractor: nn.Module) -> dict:
    """Per-class statistics of the extractor's class code (empty without AdaIN or in
    ``per_object='extractor'`` mode, where every object has its own one-class code).

    Returns ``{"code": 'linear'|'relu', "live_code_dims": [n_classes ints], "code_dims": D,
    "positive_mlp_units": [n_classes ints], "alpha_spread": [per layer], "beta_spread": [per
    layer], "alpha_dev": [per layer, mean |alpha - 1|]}``.
    """
    emb = getattr(extractor, "embedding", None)
    if emb is None:
        return {}
    n, D = emb.embed.weight.shape
    with torch.no_grad():
        cls = torch.arange(n, device=emb.embed.weight.device)
        E = emb.embed.weight
        live = (E > 0).sum(dim=1) if emb.code == "relu" else torch.full((n,), D)
        h = emb.hidden(cls)
        ab = emb(cls)
    r = lambda x: round(float(x), 4)  # noqa: E731
    return {"code": emb.code, "code_dims": int(D), "live_code_dims": [int(x) for x in live],
            "positive_mlp_units": [int(x) for x in (h > 0).sum(dim=1)],
            "alpha_spread": [r(a.std(dim=0, unbiased=False).mean()) for a, _ in ab],
            "beta_spread": [r(b.std(dim=0, unbiased=False).mean()) for _, b in ab],
            "alpha_dev": [r((a - 1).abs().mean()) for a, _ in ab]}


class DecoderActivity:
    """Largest activation (after the ReLU / LeakyReLU) per class and channel of every decoder conv
    of ``extractor`` (shared layers and per-object parts): a channel whose largest is <= 0 for a
    class passes that class no gradient with ReLU (dead), 1/10 of it with ``decoder_act='leaky'``; call :meth:`set_batch` with the batch's ``obj_index``
    before each forward, :meth:`dead_channels` at the end, :meth:`close` to remove the hooks."""

    def __init__(self, extractor: nn.Module):
        from .extractor import _DecoderConv

        self.obj_index: torch.Tensor | None = None
        self.max: dict[tuple[str, int], torch.Tensor] = {}  # (layer, class) -> (C,)
        self.handles = []
        for name, m in extractor.named_modules():
            if isinstance(m, _DecoderConv):
                p = name.split(".")  # a per-object layer: parts.<o>.dec.<i>, owned by o
                owner = int(p[1]) if p[0] == "parts" else None
                layer = ".".join(p[2:]) if owner is not None else name
                self.handles.append(m.register_forward_hook(self._hook(layer, owner)))

    def _hook(self, layer: str, owner: int | None):
        def hook(_m, _inp, y):
            if self.obj_index is None:
                return
            a = y.detach().float().amax(dim=(2, 3))  # (B_rows, C)
            if owner is not None:  # a part only sees its object's rows
                self._update(layer, owner, a.amax(dim=0))
                return
            for c in torch.unique(self.obj_index).tolist():
                self._update(layer, c, a[self.obj_index == c].amax(dim=0))
        return hook

    def _update(self, layer: str, c: int, a: torch.Tensor) -> None:
        k = (layer, int(c))
        self.max[k] = a if k not in self.max else torch.maximum(self.max[k], a)

    def set_batch(self, obj_index: torch.Tensor) -> None:
        self.obj_index = obj_index

    def dead_channels(self) -> dict[int, dict[str, int]]:
        """``{class index: {layer name: channels with largest activation 0}}``, plus a
        ``'total'`` and ``'channels'`` entry per class."""
        out: dict[int, dict[str, int]] = {}
        for (layer, c), a in sorted(self.max.items()):
            d = out.setdefault(c, {"total": 0, "channels": 0})
            d[layer] = int((a <= 0).sum())
            d["total"] += d[layer]
            d["channels"] += int(a.numel())
        return out

    def close(self) -> None:
        for h in self.handles:
            h.remove()
        self.handles = []
