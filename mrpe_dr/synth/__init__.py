"""Synthetic data: the procedural object library and mesh import into BOP ``models/`` folders.

- :mod:`mrpe_dr.synth.procedural`: the embedded default objects (:func:`procedural_objects`) and
  :func:`export_models` (BOP ``models/`` folder, mm).
- :mod:`mrpe_dr.synth.mesh_import`: obj/ply/glb/stl meshes -> BOP ``models/``
  (:func:`import_meshes`, :class:`MeshSpec`), the YCB-V meshes of the shared data
  (:func:`ycbv_specs`) and the symmetry measurement helpers.
- :mod:`mrpe_dr.synth.generate` (scene generation; its code lives in ``config``, ``objects``,
  ``appearance``, ``layout``, ``scene``, ``annotate`` and ``engine``) is imported on its own; it is
  not re-exported here, so importing this package stays light.

Units: metres in memory, mm on disk; symmetries in BOP models_info form (translations in mm).
"""

from .mesh_import import (DEFAULT_COLOR, UNITS, YCBV_COLORS, YCBV_SYMMETRIES, MeshImportError,
                          MeshSpec, continuous_symmetry_residual, default_ycbv_root, import_meshes,
                          load_mesh, refine_symmetry, surface_distance, symmetry_residual,
                          ycbv_specs)
from .procedural import (OBJECT_NAMES, ProceduralObject, export_models, procedural_objects,
                         sdf_to_mesh)

__all__ = ["OBJECT_NAMES", "ProceduralObject", "procedural_objects", "export_models",
           "sdf_to_mesh", "MeshSpec", "MeshImportError", "UNITS", "DEFAULT_COLOR",
           "YCBV_SYMMETRIES", "YCBV_COLORS", "load_mesh", "import_meshes", "ycbv_specs",
           "default_ycbv_root", "surface_distance", "symmetry_residual",
           "continuous_symmetry_residual", "refine_symmetry"]
