"""Compute precision and memory format of the network (a speed setting; the maths is unchanged).

``precision``:

* ``'fp32'``: every op in float32 (the reference, and the paper's setting);
* ``'bf16'``: the convolutions and matrix products of the extractor and the pose heads run under
  ``torch.autocast`` with bfloat16 (mixed precision: the weights, the optimizer state, the
  normalisation statistics of BatchNorm and every output stay float32; the outputs are cast back
  to float32 before the pose maths and the losses, which never run in bfloat16). On a CPU with
  AMX or AVX-512 BF16 (Intel Sapphire Rapids and later) oneDNN runs these in hardware, ~2x the
  float32 speed of the CPU default network; on a CPU without them bfloat16 is emulated and
  *slower* than float32;
* ``'auto'``: ``'bf16'`` where the CPU has AMX tiles or AVX-512 BF16 (or on a CUDA device with
  bfloat16 support), else ``'fp32'``.

``channels_last``: the convolution weights and activations in NHWC order, which oneDNN's CPU
kernels prefer (with bf16 it is worth another ~1.3x; alone ~1.1x).
"""

from __future__ import annotations

import contextlib
import typing
from functools import lru_cache
from typing import Literal

import torch

__all__ = ["Precision", "PRECISIONS", "cpu_has_fast_bf16", "resolve_precision", "compute_scope"]

Precision = Literal["fp32", "bf16", "auto"]
"""A precision setting: 'fp32', 'bf16' (autocast) or 'auto' (bf16 where the hardware runs it)."""
PRECISIONS = typing.get_args(Precision)


@lru_cache(maxsize=None)
def cpu_has_fast_bf16() -> bool:
    """Whether this CPU runs bfloat16 convolutions in hardware (AMX tiles or AVX-512 BF16)."""
    cpu = getattr(torch, "cpu", None)
    for name in ("_is_amx_tile_supported", "_is_avx512_bf16_supported"):
        fn = getattr(cpu, name, None)
        try:
            if fn is not None and fn():
                return True
        except Exception:  # noqa: BLE001 - a probe that fails means "no"
            pass
    return False


def resolve_precision(precision: str, device: torch.device | str = "cpu") -> str:
    """``'fp32'`` or ``'bf16'`` for ``precision`` in :data:`PRECISIONS` on ``device``."""
    if precision not in PRECISIONS:
        raise ValueError(f"precision must be one of {list(PRECISIONS)}, got {precision!r}")
    if precision != "auto":
        return precision
    dev = torch.device(device)
    if dev.type == "cuda":
        return "bf16" if torch.cuda.is_available() and torch.cuda.is_bf16_supported() else "fp32"
    return "bf16" if cpu_has_fast_bf16() else "fp32"


def compute_scope(precision: str, device: torch.device):
    """The autocast context of a resolved ``precision`` (a no-op context for fp32)."""
    if precision == "bf16":
        return torch.autocast(device_type=device.type, dtype=torch.bfloat16)
    return contextlib.nullcontext()
