"""Data: BOP I/O (:mod:`mrpe_dr.data.bop`; metres inside, mm on disk), the training crops
(:mod:`.dataset`, :mod:`.augment`), input checks (:mod:`.validate`), and the per-object inputs of
training and evaluation: meshes (:mod:`.meshes`) and symmetry tensors (:mod:`.symmetries`).

The BOP names are used as ``from mrpe_dr.data import bop; bop.load_scene_gt(...)``.
"""

from . import bop

__all__ = ["bop"]
