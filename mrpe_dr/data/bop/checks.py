"""Value checks of BOP inputs that the readers apply to each entry: is a matrix a rotation, can a
mesh be rendered. Each check raises :class:`~mrpe_dr.data.bop.errors.BopError` naming the file, the
entry and what was expected (or returns a reason, for the callers that count instead of failing).

Rotations
    bop_toolkit scores the rotations of results and ground truth as they are: it never
    orthonormalises nor rejects them, and the official ground truth itself is orthonormal only to
    about 1e-2 (LM-O test: max ``|R R^T - I|`` ~ 1e-2, median ~ 2e-3). We do the same for every
    matrix that *is* a rotation up to such float noise and reject only what is not one at all:
    a wrong shape, non-finite values, ``det(R) <= 0`` (a reflection or a degenerate matrix), or
    ``max |R R^T - I| > ROTATION_TOL`` (0.1: ten times the worst noise of the official ground
    truth, while a scaled matrix such as ``2 R`` is off by 3 and all zeros by 1).
"""

from __future__ import annotations

import numpy as np

from .errors import BopError

__all__ = ["ROTATION_TOL", "NOISE_TOL", "rotation_problem", "orthonormality_error",
           "check_rotation", "nearest_rotation", "check_mesh"]

ROTATION_TOL = 0.1
"""Largest ``max |R R^T - I|`` of a matrix still scored as a rotation (module docstring)."""
NOISE_TOL = 1e-3
"""Above this (and up to ROTATION_TOL) a rotation is scored as it is, and the report counts it."""


def orthonormality_error(R) -> float:
    """``max |R R^T - I|`` of a (3, 3) matrix (inf for a non-finite one)."""
    R = np.asarray(R, np.float64).reshape(3, 3)
    if not np.all(np.isfinite(R)):
        return float("inf")
    return float(np.abs(R @ R.T - np.eye(3)).max())


def rotation_problem(R, tol: float = ROTATION_TOL) -> str | None:
    """Why ``R`` is not a rotation matrix (None when it is one, up to ``tol``)."""
    try:
        R = np.asarray(R, np.float64)
    except (TypeError, ValueError):
        return "expected a 3x3 rotation matrix, got a non-numeric value"
    if R.size != 9:
        return f"expected a 3x3 rotation matrix, got {R.size} values"
    R = R.reshape(3, 3)
    if not np.all(np.isfinite(R)):
        return "expected a 3x3 rotation matrix, got non-finite values"
    det = float(np.linalg.det(R))
    if not det > 0:
        return (f"expected a rotation matrix (det = +1), got det {det:.3g} "
                f"({'a reflection' if det < 0 else 'a degenerate matrix'})")
    err = orthonormality_error(R)
    if err > tol:
        return (f"expected a rotation matrix (max |R R^T - I| <= {tol}), got "
                f"max |R R^T - I| = {err:.3g}")
    return None


def nearest_rotation(R) -> np.ndarray:
    """The rotation closest to ``R`` in the Frobenius norm (``U V^T`` of its SVD, det +1);
    ``R`` itself when it is orthonormal to 1e-9. For rendering only: Mitsuba needs rigid
    poses; the errors are computed with ``R`` as it is."""
    R = np.asarray(R, np.float64).reshape(3, 3)
    if orthonormality_error(R) <= 1e-9:
        return R
    U, _, Vt = np.linalg.svd(R)
    if np.linalg.det(U @ Vt) < 0:
        U[:, -1] *= -1
    return U @ Vt


def check_rotation(R, path, where: str, field: str) -> None:
    """Raise BopError naming ``path``, ``where`` (e.g. ``im_id 3 gt 1``) and ``field`` when ``R``
    is not a rotation (:func:`rotation_problem`)."""
    why = rotation_problem(R)
    if why is not None:
        raise BopError(f"{where}: field '{field}': {why}", path, field)


def check_mesh(model: dict, path) -> dict:
    """Refuse an object model (:func:`mrpe_dr.data.bop.read_ply` dict) that cannot be rendered
    or measured: no triangle, or all vertices at one point (zero extent). Returns ``model``."""
    pts, faces = model["pts"], model["faces"]
    if len(pts) == 0:
        raise BopError("the model has no vertex (expected a triangle mesh)", path, "vertex")
    if len(faces) == 0:
        raise BopError(f"the model has {len(pts)} vertices but no face (expected a triangle "
                       f"mesh: the renderer draws faces)", path, "face")
    if float(np.ptp(pts, axis=0).max()) <= 0:
        raise BopError(f"all {len(pts)} vertices of the model are identical (expected a mesh "
                       f"with a non-zero extent)", path, "vertex")
    return model
