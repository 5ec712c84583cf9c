"""Symmetric equivalents of a pose (pure torch, batched).

Conventions: a symmetry of an object is a transform ``x -> R_s x + t_s`` of the object frame that
maps the model onto itself (BOP ``get_symmetry_transformations``; ``t_s`` in the pose's length
unit). A pose ``(R, t)`` and every ``(R R_s, R t_s + t)`` then render the same image: the camera
point ``R (R_s x + t_s) + t`` of model point ``x`` is that of the model point ``R_s x + t_s``
under ``(R, t)``. A set of symmetries includes the identity; shorter sets of a batch are padded
by repeating it.

A network that regresses object coordinates cannot tell the members of such a class apart from
the image; :func:`canonical_symmetric_pose` picks one member of the class as a function of the
class alone (the one closest to a fixed reference rotation), so that the coordinate target is a
function of the image (as Pix2Pose / GDR-Net-style methods do for symmetric objects).
"""

from __future__ import annotations

import torch

__all__ = ["symmetric_poses", "canonical_symmetric_pose"]


def symmetric_poses(R: torch.Tensor, t: torch.Tensor, sym_R: torch.Tensor, sym_t: torch.Tensor):
    """Every symmetric equivalent of a pose.

    Args:
        R: (..., 3, 3) rotations; t: (..., 3) translations.
        sym_R: (..., S, 3, 3), sym_t: (..., S, 3) the symmetries of each pose's object.
    Returns:
        ``(R_s (..., S, 3, 3), t_s (..., S, 3))`` = ``(R R_s, R t_s + t)``.
    """
    R_all = R[..., None, :, :] @ sym_R
    t_all = (R[..., None, :, :] @ sym_t[..., None])[..., 0] + t[..., None, :]
    return R_all, t_all


def canonical_symmetric_pose(R: torch.Tensor, t: torch.Tensor, sym_R: torch.Tensor,
                             sym_t: torch.Tensor, R_ref: torch.Tensor | None = None):
    """The member of a pose's symmetry class whose rotation is closest to ``R_ref``.

    Closest in the geodesic distance: the largest ``tr(R_ref^T R R_s)`` over the symmetries (the
    first on ties). The choice depends on the class only, not on which member ``(R, t)`` is
    (for a finite set of symmetries that is closed under composition, as BOP's are up to the
    discretisation of continuous ones).

    Args:
        R: (..., 3, 3), t: (..., 3); sym_R: (..., S, 3, 3), sym_t: (..., S, 3) as in
            :func:`symmetric_poses`.
        R_ref: (..., 3, 3) or (3, 3) reference rotation; None: the identity (the pose whose
            object axes are the camera's).
    Returns:
        ``(R_c (..., 3, 3), t_c (..., 3), index (...))``: the canonical pose and the index of its
        symmetry in ``sym_R``.
    """
    R_all, t_all = symmetric_poses(R, t, sym_R, sym_t)
    if R_ref is None:
        score = R_all.diagonal(dim1=-2, dim2=-1).sum(-1)  # tr(R R_s)
    else:
        score = (R_ref[..., None, :, :] * R_all).sum((-2, -1))  # tr(R_ref^T R R_s)
    idx = score.argmax(dim=-1)
    R_c = torch.take_along_dim(R_all, idx[..., None, None, None], dim=-3)[..., 0, :, :]
    t_c = torch.take_along_dim(t_all, idx[..., None, None], dim=-2)[..., 0, :]
    return R_c, t_c, idx
