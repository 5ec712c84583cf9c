"""Errors of pose estimates against the GT of one BOP split, as bop_toolkit's ``eval_calc_errors.py``.

Steps 1-3 of the BOP19 procedure (the recall, steps 4-6, is :mod:`mrpe_dr.metrics.scores`):

1. **Pre-selection** per target (scene_id, im_id, obj_id): the ``inst_count`` estimates with the
   highest score (:func:`mrpe_dr.metrics.matching.preselect_estimates`).
2. **Errors** of each pre-selected estimate w.r.t. every GT instance of the same object in its
   image (all instances, valid or not), with bop_toolkit's shortcuts:
   - MSSD, ADD, ADI: error ``inf`` when ``||t_e - t_g|| >= diameter`` (the bounding spheres do
     not overlap), else the error itself;
   - VSD: error 1 for every tau when the projections of the bounding spheres (radius
     ``diameter / 2``) do not overlap (``misc.overlapping_sphere_projections``);
   - MSPD: no shortcut.
3. **Normalization** before thresholding: MSSD / ADD / ADI divided by the object diameter; MSPD
   multiplied by ``640 / image_width``.

One function per error type, ``fn(pair, target) -> [e, ...]`` (``_ERROR_FNS``), over the small
records :class:`_Pair` (one estimate, one GT), :class:`_Target` (the object and camera) and
:class:`_Image` (the image's depth and GT renderings, held one image at a time).

Units: mm (poses, points, diameters, depth); px for MSPD; deg for ``re``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable, Mapping, NamedTuple, Sequence

import numpy as np

from . import misc, pose_error
from .matching import preselect_estimates

__all__ = ["BOP19_VSD_TAUS", "ERROR_TYPES", "calc_errors", "normalize_errors", "target_key",
           "image_gts", "has_depth", "visib_fract"]

# The BOP19 misalignment tolerances of VSD, written as bop_toolkit builds them.
BOP19_VSD_TAUS = [float(x) for x in np.arange(0.05, 0.51, 0.05)]


# --------------------------------------------------------------------------------------------
# Inputs: keys, the GT of an image, cameras and depth.
# --------------------------------------------------------------------------------------------
def target_key(d: Mapping) -> tuple[int, int, int]:
    """``(scene_id, im_id, obj_id)`` of a target, GT or estimate record."""
    return int(d["scene_id"]), int(d["im_id"]), int(d["obj_id"])


def image_gts(gts: Mapping, scene_id: int, im_id: int) -> list:
    """The GT instances of an image; a clear error when the split has none for it."""
    try:
        return gts[(scene_id, im_id)]
    except KeyError:
        raise ValueError(f"no ground truth for the target image (scene {scene_id}, im {im_id})")


def _camera(cameras: Mapping | None, scene_id: int, im_id: int):
    """(K, depth_getter or None) of an image; the entry is K itself or a dict with 'K' and an
    optional 'depth' (an (H, W) array in mm or a zero-argument callable returning it)."""
    if cameras is None or (scene_id, im_id) not in cameras:
        raise ValueError(f"no camera for image (scene {scene_id}, im {im_id})")
    cam = cameras[(scene_id, im_id)]
    if isinstance(cam, Mapping):
        K = np.asarray(cam["K"], dtype=np.float64).reshape(3, 3)
        depth = cam.get("depth")
    else:
        K = np.asarray(cam, dtype=np.float64).reshape(3, 3)
        depth = None
    return K, depth


def has_depth(cameras: Mapping | None, scene_id: int, im_id: int) -> bool:
    """Whether the camera entry of an image carries a depth image (needed for VSD)."""
    if cameras is None or (scene_id, im_id) not in cameras:
        return False
    cam = cameras[(scene_id, im_id)]
    return isinstance(cam, Mapping) and cam.get("depth") is not None


def _load_depth(depth) -> np.ndarray:
    d = depth() if callable(depth) else depth
    d = np.asarray(d, dtype=np.float64)
    if d.ndim != 2:
        raise ValueError(f"depth image must be (H, W), got {d.shape}")
    return d


def visib_fract(gt: Mapping) -> float:
    """A GT's ``visib_fract``; 1 (fully visible) when it has none."""
    v = gt.get("visib_fract")
    return 1.0 if v is None else float(v)


# --------------------------------------------------------------------------------------------
# Errors, one function per error type.
# --------------------------------------------------------------------------------------------
class _Pair(NamedTuple):
    """One pre-selected estimate and one GT instance of the same object (mm)."""

    R_e: np.ndarray  # (3, 3)
    t_e: np.ndarray  # (3, 1)
    R_g: np.ndarray  # (3, 3)
    t_g: np.ndarray  # (3, 1)
    gt_id: int  # the GT's index in its image (the key of the VSD GT-rendering cache)


@dataclass
class _Image:
    """The per-image state of :func:`calc_errors`: only one image's depth and GT renderings are
    held at a time."""

    key: tuple[int, int]  # (scene_id, im_id)
    depth: np.ndarray | None = None  # (H, W) test depth in mm, loaded on the first VSD target
    gt_depths: dict = field(default_factory=dict)  # {gt_id: (H, W) rendered GT depth, mm}


@dataclass
class _Target:
    """What the error functions need of one target's object and camera."""

    obj_id: int
    diameter: float  # mm
    pts: np.ndarray | None  # (N, 3) model points, mm
    syms: list | None  # [{'R' (3, 3), 't' (3, 1)}]; the identity alone for MSSD / MSPD if none
    symmetric: bool  # 'ad': ADI if True, else ADD
    K: np.ndarray | None  # (3, 3); MSPD and VSD only
    image: _Image  # the target's image (VSD: its depth and the GT renderings)
    render_depth: Callable | None  # VSD: render_depth(obj_id, R, t_mm, K, H, W) -> (H, W) mm
    vsd_delta: float  # mm
    vsd_taus: Sequence[float]
    vsd_normalized_by_diameter: bool

    def spheres_overlap(self, p: _Pair) -> bool:
        """The bounding spheres of estimate and GT overlap: ``||t_e - t_g|| < diameter``."""
        return float(np.linalg.norm(p.t_e - p.t_g)) < self.diameter


def _error_vsd(p: _Pair, c: _Target) -> list:
    """VSD per tau; 1 for every tau when the sphere projections (radius d / 2) do not overlap.
    The GT rendering is cached per image (``c.image.gt_depths``)."""
    if not misc.overlapping_sphere_projections(0.5 * c.diameter, p.t_e.squeeze(), p.t_g.squeeze()):
        return [1.0] * len(c.vsd_taus)
    depth_test = c.image.depth
    H, W = depth_test.shape
    if p.gt_id not in c.image.gt_depths:
        c.image.gt_depths[p.gt_id] = np.asarray(
            c.render_depth(c.obj_id, p.R_g, p.t_g, c.K, H, W), dtype=np.float64
        )
    return pose_error.vsd(
        p.R_e, p.t_e, p.R_g, p.t_g, depth_test, c.K, c.vsd_delta, c.vsd_taus,
        c.vsd_normalized_by_diameter, c.diameter,
        lambda R, t, K_: c.render_depth(c.obj_id, R, t, K_, H, W),
        cost_type="step", depth_gt=c.image.gt_depths[p.gt_id],
    )  # fmt: skip


def _error_mssd(p: _Pair, c: _Target) -> list:
    """[MSSD] in mm; [inf] when the bounding spheres do not overlap."""
    if not c.spheres_overlap(p):
        return [np.inf]
    return [pose_error.mssd(p.R_e, p.t_e, p.R_g, p.t_g, c.pts, c.syms)]


def _error_mspd(p: _Pair, c: _Target) -> list:
    """[MSPD] in px (no shortcut)."""
    return [pose_error.mspd(p.R_e, p.t_e, p.R_g, p.t_g, c.K, c.pts, c.syms)]


def _error_add(p: _Pair, c: _Target) -> list:
    """[ADD] in mm; [inf] when the bounding spheres do not overlap."""
    if not c.spheres_overlap(p):
        return [np.inf]
    return [pose_error.add(p.R_e, p.t_e, p.R_g, p.t_g, c.pts)]


def _error_adi(p: _Pair, c: _Target) -> list:
    """[ADI] in mm; [inf] when the bounding spheres do not overlap."""
    if not c.spheres_overlap(p):
        return [np.inf]
    return [pose_error.adi(p.R_e, p.t_e, p.R_g, p.t_g, c.pts)]


def _error_ad(p: _Pair, c: _Target) -> list:
    """ADD(-S): :func:`_error_adi` for a ``symmetric`` model, else :func:`_error_add`."""
    return _error_adi(p, c) if c.symmetric else _error_add(p, c)


def _error_re(p: _Pair, c: _Target) -> list:
    """[rotation error] in deg."""
    return [pose_error.re(p.R_e, p.R_g)]


def _error_te(p: _Pair, c: _Target) -> list:
    """[translation error] in mm."""
    return [pose_error.te(p.t_e, p.t_g)]


# One function per error type, ``fn(pair, target) -> [e, ...]`` (raw, not normalized).
_ERROR_FNS: dict[str, Callable[[_Pair, _Target], list]] = {
    "vsd": _error_vsd,
    "mssd": _error_mssd,
    "mspd": _error_mspd,
    "ad": _error_ad,
    "add": _error_add,
    "adi": _error_adi,
    "re": _error_re,
    "te": _error_te,
}
ERROR_TYPES = tuple(_ERROR_FNS)


def _target_inputs(error_type: str, key: tuple, models: Mapping, cameras, image: _Image,
                   **vsd) -> _Target:  # fmt: skip
    """The :class:`_Target` of ``key`` = (scene_id, im_id, obj_id); for VSD, loads the depth of
    ``image`` on its first target. ``vsd``: ``render_depth`` and the ``vsd_*`` settings."""
    scene_id, im_id, obj_id = key
    if obj_id not in models:
        raise ValueError(f"no model for obj_id {obj_id}")
    model = models[obj_id]
    diameter = float(model["diameter"])
    syms = model.get("syms")
    if error_type in ("mssd", "mspd") and not syms:
        syms = [{"R": np.eye(3), "t": np.zeros((3, 1))}]
    K = None
    if error_type in ("mspd", "vsd"):
        K, depth_src = _camera(cameras, scene_id, im_id)
    if error_type == "vsd":
        if depth_src is None:
            raise ValueError(f"VSD: no depth image for (scene {scene_id}, im {im_id})")
        if image.depth is None:
            image.depth = _load_depth(depth_src)
    symmetric = bool(model.get("symmetric", False))
    return _Target(obj_id, diameter, model.get("pts"), syms, symmetric, K, image, **vsd)


def _estimate_errors(fn: Callable, est: Mapping, im_gts: Sequence[Mapping], target: _Target):
    """``fn``'s errors of one estimate w.r.t. every GT of the target's object in its image:
    ``({gt_id: [e, ...]}, {gt_id: visib_fract})``."""
    R_e = misc.as_rotation(est["R"])
    t_e = misc.as_translation(est["t"])
    errs: dict[int, list[float]] = {}
    visibs: dict[int, float] = {}
    for gt_id, gt in enumerate(im_gts):
        if int(gt["obj_id"]) != target.obj_id:
            continue
        pair = _Pair(R_e, t_e, misc.as_rotation(gt["R"]), misc.as_translation(gt["t"]), gt_id)
        errs[gt_id] = [float(x) for x in fn(pair, target)]
        visibs[gt_id] = visib_fract(gt)
    return errs, visibs


def calc_errors(
    error_type: str,
    targets: Sequence[Mapping],
    gts: Mapping,
    estimates: Sequence[Mapping],
    models: Mapping,
    cameras: Mapping | None = None,
    *,
    n_top: int = -1,
    render_depth: Callable | None = None,
    vsd_delta: float = 15.0,
    vsd_taus: Sequence[float] = BOP19_VSD_TAUS,
    vsd_normalized_by_diameter: bool = True,
    preselected: Mapping | None = None,
) -> dict[tuple, list[dict]]:
    """Raw errors (mm / px / deg, not normalized) of the pre-selected estimates, per target.

    Returns ``{(scene_id, im_id, obj_id): [{'est_id', 'score', 'errors': {gt_id: [e, ...]},
    'gt_visib_fracts': {gt_id: v}}, ...]}`` for every target (empty list: no estimate).
    ``error_type``: 'vsd' (one element per tau; needs ``render_depth(obj_id, R, t_mm, K, H, W)``
    and a depth image per camera), 'mssd', 'mspd' (needs cameras), 'ad' (ADI if the model is
    ``symmetric`` else ADD), 'add', 'adi', 're', 'te'. ``est_id`` is the estimate's index in
    ``estimates``.
    """
    if error_type not in ERROR_TYPES:
        raise ValueError(f"unknown error type {error_type!r}; expected one of {ERROR_TYPES}")
    if error_type == "vsd" and render_depth is None:
        raise ValueError("VSD needs render_depth(obj_id, R, t_mm, K, H, W)")
    if preselected is None:
        preselected = preselect_estimates(estimates, targets, n_top)
    fn = _ERROR_FNS[error_type]
    vsd = dict(render_depth=render_depth, vsd_delta=vsd_delta, vsd_taus=vsd_taus,
               vsd_normalized_by_diameter=vsd_normalized_by_diameter)  # fmt: skip

    out: dict[tuple, list[dict]] = {}
    image = None  # targets are processed image by image (see _Image)
    for tgt in sorted(targets, key=target_key):
        key = target_key(tgt)
        ests = preselected.get(key, [])
        out[key] = []
        if not ests:
            continue
        if image is None or image.key != key[:2]:
            image = _Image(key[:2])
        im_gts = image_gts(gts, *key[:2])
        target = _target_inputs(error_type, key, models, cameras, image, **vsd)
        for est_id, est in ests:
            errs, visibs = _estimate_errors(fn, est, im_gts, target)
            out[key].append(
                {"est_id": est_id, "score": float(est["score"]), "errors": errs,
                 "gt_visib_fracts": visibs}
            )  # fmt: skip
    return out


def normalize_errors(errs: Mapping, error_type: str, models: Mapping, image_width: float = 640.0):
    """BOP's normalization before thresholding: MSSD / AD / ADD / ADI divided by the diameter,
    MSPD multiplied by ``640 / image_width``; other errors unchanged. Returns a new dict."""
    out = {}
    for key, lst in errs.items():
        obj_id = key[2]
        if error_type in ("mssd", "ad", "add", "adi"):
            f = 1.0 / float(models[obj_id]["diameter"])
        elif error_type == "mspd":
            f = 640.0 / float(image_width)
        else:
            f = 1.0
        out[key] = [
            {**e, "errors": {g: [f * x for x in v] for g, v in e["errors"].items()}} for e in lst
        ]
    return out
