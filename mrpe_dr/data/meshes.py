"""The BOP models of a dataset as trimesh meshes (metres), the input of the renderers."""

from __future__ import annotations

from . import bop

__all__ = ["load_meshes"]


def load_meshes(root, obj_ids) -> dict:
    """BOP models (metres) as trimesh meshes, for the renderer."""
    import trimesh

    out = {}
    for o in obj_ids:
        m = bop.load_model(root, int(o))
        out[int(o)] = trimesh.Trimesh(vertices=m["pts"], faces=m["faces"], process=False)
    return out
