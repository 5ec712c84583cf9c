"""Reliable pose voting: medoids of the M pose candidates (MRPE, eqs. for d_t and d_R).

For candidates ``{R^i, t^i}_{i=1..M}``:

* ``d_t^i = sum_{k != i} |t^k - t^i|_2`` and ``d_R^i = sum_{k != i} arccos((tr(R^i^T R^k) - 1) / 2)``;
* the medoid translation is ``t^{argmin d_t}`` and the medoid rotation ``R^{argmin d_R}``, chosen
  **independently** (the two may come from different candidates).

Ties go to the lowest index. The selection (argmin) carries no gradient; the selected candidate
does (the result is a gather of the input). The geodesic distance used is the accurate
:func:`.rotations.geodesic_distance_safe` (the paper's arccos, numerically safe at 0 and pi).
"""

from __future__ import annotations

import torch

from .checks import check_last
from .rotations import geodesic_distance_safe

__all__ = ["rotation_medoid_scores", "translation_medoid_scores", "medoid_rotation_index",
           "medoid_translation_index", "medoid_rotation", "medoid_translation", "medoid_pose"]


def _check_m(x: torch.Tensor, k: int, name: str) -> None:
    if x.dim() < k + 1 or x.shape[-k - 1] < 1:
        raise ValueError(f"{name} needs a candidate dimension of size M >= 1, got {tuple(x.shape)}")


def rotation_medoid_scores(R: torch.Tensor) -> torch.Tensor:
    """``d_R^i``, the sum of geodesic distances (radians) to the other candidates. (..., M, 3, 3) -> (..., M)."""
    check_last(R, (3, 3), "R")
    _check_m(R, 2, "R")
    d = geodesic_distance_safe(R[..., :, None, :, :], R[..., None, :, :, :])  # (..., M, M)
    M = R.shape[-3]
    off = ~torch.eye(M, dtype=torch.bool, device=R.device)
    return (d * off).sum(-1)


def translation_medoid_scores(t: torch.Tensor) -> torch.Tensor:
    """``d_t^i``, the sum of L2 distances to the other candidates. (..., M, 3) -> (..., M)."""
    check_last(t, (3,), "t")
    _check_m(t, 1, "t")
    diff = t[..., :, None, :] - t[..., None, :, :]
    return torch.sqrt((diff * diff).sum(-1).clamp_min(1e-30)).sum(-1)  # clamp: finite grad at i = k


def medoid_rotation_index(R: torch.Tensor) -> torch.Tensor:
    """Index of the medoid rotation. (..., M, 3, 3) -> (...) int64."""
    return rotation_medoid_scores(R.detach()).argmin(-1)


def medoid_translation_index(t: torch.Tensor) -> torch.Tensor:
    """Index of the medoid translation. (..., M, 3) -> (...) int64."""
    return translation_medoid_scores(t.detach()).argmin(-1)


def _gather(x: torch.Tensor, idx: torch.Tensor, k: int) -> torch.Tensor:
    """``x[..., idx, <k trailing dims>]`` for batched ``idx (...)``."""
    tail = x.shape[x.dim() - k:]
    ix = idx.reshape(idx.shape + (1,) * (k + 1)).expand(idx.shape + (1,) + tail)
    return torch.gather(x, x.dim() - k - 1, ix).squeeze(x.dim() - k - 1)


def medoid_rotation(R: torch.Tensor) -> torch.Tensor:
    """Medoid rotation (min sum of geodesic distances). (..., M, 3, 3) -> (..., 3, 3)."""
    return _gather(R, medoid_rotation_index(R), 2)


def medoid_translation(t: torch.Tensor) -> torch.Tensor:
    """Medoid translation (min sum of L2 distances). (..., M, 3) -> (..., 3)."""
    return _gather(t, medoid_translation_index(t), 1)


def medoid_pose(R: torch.Tensor, t: torch.Tensor):
    """Independent medoids of rotation and translation.

    Args:
        R: (..., M, 3, 3); t: (..., M, 3) with the same leading dims.
    Returns:
        ``(R_m (..., 3, 3), t_m (..., 3), idx_R (...), idx_t (...))``.
    """
    check_last(R, (3, 3), "R")
    check_last(t, (3,), "t")
    if R.shape[:-2] != t.shape[:-1]:
        raise ValueError(f"R {tuple(R.shape)} and t {tuple(t.shape)} must have the same (..., M) dims")
    i_R, i_t = medoid_rotation_index(R), medoid_translation_index(t)
    return _gather(R, i_R, 2), _gather(t, i_t, 1), i_R, i_t
