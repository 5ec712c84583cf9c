"""Argument checks shared by the geometry functions (pure torch)."""

from __future__ import annotations

import torch

__all__ = ["check_last"]


def check_last(x: torch.Tensor, shape: tuple[int, ...], name: str) -> None:
    """Raise unless ``x`` is a tensor whose trailing dimensions are ``shape``.

    Raises ``TypeError`` for a non-tensor and ``ValueError`` (naming ``name`` and both shapes)
    for a wrong shape.

    Example:
        >>> import torch
        >>> check_last(torch.zeros(4, 3, 3), (3, 3), "R")
        >>> check_last(torch.zeros(4, 3), (3, 3), "R")
        Traceback (most recent call last):
        ...
        ValueError: R must have shape (..., 3, 3), got (4, 3)
    """
    if not isinstance(x, torch.Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(x).__name__}")
    if x.dim() < len(shape) or tuple(x.shape[-len(shape):]) != shape:
        raise ValueError(f"{name} must have shape (..., {', '.join(map(str, shape))}), "
                         f"got {tuple(x.shape)}")
