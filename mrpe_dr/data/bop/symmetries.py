"""Object symmetries: :func:`get_symmetry_transformations` (bop_toolkit's discretisation of the
``models_info.json`` symmetries, BOP mm form)."""

from __future__ import annotations

import math
from typing import Mapping

import numpy as np

from .errors import BopError, _is_number


def _rotation_about_axis(angle: float, axis) -> np.ndarray:
    """Rodrigues rotation (as bop_toolkit.transform.rotation_matrix, axis normalised)."""
    d = np.asarray(axis, np.float64)
    d = d / np.linalg.norm(d)
    c, s = math.cos(angle), math.sin(angle)
    R = np.diag([c, c, c]) + np.outer(d, d) * (1.0 - c)
    ds = d * s
    R += np.array([[0.0, -ds[2], ds[1]], [ds[2], 0.0, -ds[0]], [-ds[1], ds[0], 0.0]])
    return R


def get_symmetry_transformations(model_info: Mapping,
                                 max_sym_disc_step: float = 0.01) -> list[dict]:
    """Symmetry transformations of an object, exactly as bop_toolkit's
    ``misc.get_symmetry_transformations`` (BOP **mm** units, ``t`` of shape (3, 1)).

    The identity first, then the discrete symmetries (``symmetries_discrete``). Each continuous
    symmetry is discretised as in bop_toolkit: ``discrete_steps_count = ceil(pi /
    max_sym_disc_step)`` (``max_sym_disc_step`` is the largest step, as a fraction of the
    diameter, travelled by the vertex farthest from the axis, at most diameter/2 away:
    pi * diam / (step * diam)), ``discrete_step = 2 pi / discrete_steps_count``, rotations
    ``R_i`` by ``i * discrete_step`` (i = 0 .. count-1) about ``axis`` through ``offset`` with
    ``t_i = -R_i offset + offset``. The result is every discrete one (identity included) composed
    with every discretised continuous one: ``R = R_c R_d``, ``t = R_c t_d + t_c`` (so
    ``(1 + n_disc) * count`` transforms when a continuous symmetry exists, else ``1 + n_disc``).
    With the default 0.01 that is ceil(pi / 0.01) = 315 rotations per continuous symmetry.
    """
    if not (_is_number(max_sym_disc_step) and max_sym_disc_step > 0):
        raise BopError(f"get_symmetry_transformations: field 'max_sym_disc_step': expected a "
                       f"positive number, got {max_sym_disc_step!r}", None, "max_sym_disc_step")
    trans_disc = [{"R": np.eye(3), "t": np.zeros((3, 1))}]
    for i, sym in enumerate(model_info.get("symmetries_discrete", []) or []):
        m = np.asarray(sym, np.float64)
        if m.size != 16:
            raise BopError(f"get_symmetry_transformations: symmetries_discrete[{i}]: field "
                           f"'symmetries_discrete': expected 16 numbers, got {m.size}", None,
                           "symmetries_discrete")
        m = m.reshape(4, 4)
        trans_disc.append({"R": m[:3, :3].copy(), "t": m[:3, 3].reshape(3, 1).copy()})
    trans_cont = []
    for sym in model_info.get("symmetries_continuous", []) or []:
        axis = np.asarray(sym["axis"], np.float64)
        offset = np.asarray(sym["offset"], np.float64).reshape(3, 1)
        count = int(np.ceil(np.pi / max_sym_disc_step))
        step = 2.0 * np.pi / count
        for i in range(count):
            R = _rotation_about_axis(i * step, axis)
            trans_cont.append({"R": R, "t": -R.dot(offset) + offset})
    trans = []
    for td in trans_disc:
        if trans_cont:
            for tc in trans_cont:
                trans.append({"R": tc["R"].dot(td["R"]), "t": tc["R"].dot(td["t"]) + tc["t"]})
        else:
            trans.append(td)
    return trans
