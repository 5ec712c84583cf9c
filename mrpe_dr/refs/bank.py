"""The offline references of a `render-refs` folder as the model's
:class:`~mrpe_dr.model.ReferenceBank`."""

from __future__ import annotations

__all__ = ["reference_bank"]


def reference_bank(refs_dir, obj_ids, colors=None):
    """A :class:`~mrpe_dr.model.ReferenceBank` from a `render-refs` folder (with the surface
    colours of ``colors``, a :class:`~mrpe_dr.render.SurfaceColors`, for feature 'rgb')."""
    from ..model.mrpe import ReferenceBank
    from .store import load_refs

    refs = load_refs(refs_dir, [int(o) for o in obj_ids])
    per = {}
    for o in obj_ids:
        r = refs[int(o)]
        per[int(o)] = {"R": r["R"], "t": r["t"], "K": r["K"], "image": r["image"],
                       "coords": r["coords"], "mask_visib": r["mask_modal"], "mask": r["mask_amodal"]}
    bank = ReferenceBank.from_objects(per)
    return bank.with_colors(colors) if colors is not None else bank
