"""The symmetry transforms of a dataset's objects as padded torch tensors, for the symmetric
grid loss and the symmetry-aware feature errors (built on BOP's
:func:`~mrpe_dr.data.bop.get_symmetry_transformations`)."""

from __future__ import annotations

import numpy as np
import torch

from . import bop

__all__ = ["symmetry_tensors"]


def symmetry_tensors(infos: dict, obj_ids, step: float = 0.05):
    """Symmetry transforms per object for the symmetric grid loss.

    Returns ``(R (O,S,3,3), t (O,S,3) metres)``, identity first, shorter sets padded with the
    identity (a repeated identity does not change a min over the set).
    """
    sets = []
    for o in obj_ids:
        syms = bop.get_symmetry_transformations(infos[int(o)], max_sym_disc_step=step)
        sets.append((np.stack([s["R"] for s in syms]), np.stack([s["t"].reshape(3) / 1000.0 for s in syms])))
    S = max(len(r) for r, _ in sets)
    Rs = np.tile(np.eye(3), (len(sets), S, 1, 1))
    ts = np.zeros((len(sets), S, 3))
    for i, (r, t) in enumerate(sets):
        Rs[i, :len(r)], ts[i, :len(t)] = r, t
    return torch.tensor(Rs, dtype=torch.float32), torch.tensor(ts, dtype=torch.float32)
