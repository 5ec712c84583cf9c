"""Offline references of MRPE: FPS selection of training samples, rendered features, mesh-less
carving. ``python -m mrpe_dr.refs --help`` (``just render-refs``) makes them.

Modules: :mod:`.render_refs` (``RefsConfig``, ``build_references``: the selection and the
renders), :mod:`.store` (the file format and its readers ``load_refs``, ``load_refs_meta``,
``load_carved_meshes``), :mod:`.fps` (farthest point sampling over the training rotations),
:mod:`.carve` (visual-hull carving for the mesh-less setting). The network reads a folder as a
:class:`mrpe_dr.model.bank.ReferenceBank` (``ReferenceBank.from_refs``). Import names from their module: the package re-exports
nothing and importing it loads no submodule.
"""

from __future__ import annotations

import mrpe_dr  # noqa: F401  (selects a usable libLLVM before Dr.Jit is imported)
