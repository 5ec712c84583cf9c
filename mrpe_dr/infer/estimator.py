"""Inference on one image: detections -> zoom-in crops -> MRPE (or the PnP baseline) -> poses.

:class:`PoseEstimator` wraps a trained :class:`mrpe_dr.model.MRPE`, its offline references
(:class:`mrpe_dr.model.ReferenceBank`) and a :class:`mrpe_dr.render.FeatureRenderer`::

    est = PoseEstimator.from_checkpoint("runs/train/ckpt.pt", "data/synth")
    poses = est.estimate(image_rgb, K, [{"obj_id": 1, "bbox": [x, y, w, h], "score": 0.9}])
    poses[0]["R"], poses[0]["t"]          # (3, 3), (3,) metres, x_cam = R x_obj + t

What :meth:`PoseEstimator.estimate` does (DESIGN.md, method points 1-6):

1. **Zoom-in**: each detection box ``[x, y, w, h]`` (edge convention) becomes the square crop of
   side ``crop_scale * max(w, h)`` around its centre (:func:`crop_box_from_bbox`), cut out of the
   image (float in [0, 1]) with bilinear interpolation at the network's ``input_size`` (the
   training crops of :class:`mrpe_dr.data.dataset.QueryCropDataset` are made the same way; parts
   outside the image are black), and ``K_64 = crop_intrinsics(K, box, 64)`` is the intrinsics of
   that crop at the 64x64 feature resolution.
2. **One forward for the whole image**: all crops of the image are batched and go through the
   network together: extractor, multi-reference head over the M references, Algorithm 1, medoid
   voting, then ``n_iters`` single-reference iterations whose ``F_m`` is rendered by
   ``renderer.render`` at 64x64 with ``K_64``.
3. **Timing per stage**, for the batch of the image (seconds; divide by the number of objects for
   a per-object figure): ``crop`` (zoom-in of all detections), ``extractor+multi_ref`` (from the
   start of the forward to the first render: extractor, multi-reference head, Algorithm 1,
   voting), ``iter_k`` (k = 1..n_iters: the k-th single-reference iteration, its render
   included; ``render_k`` is that render alone, a part of ``iter_k``). The stage times are taken
   by wrapping the render function (the forward itself is not modified): iteration k starts when
   its render is called. With ``method='pnp'``: ``crop``, ``extractor``, ``pnp``.

``method='pnp'`` is the coordinate-regression baseline the paper argues against: the extractor's
``G_q`` is decoded into normalised object coordinates (:func:`mrpe_dr.model.decode_geometry`:
phase unwrapping for the PE types, where a frequency predicted with a (sin, cos) amplitude below
``pnp_min_amplitude`` (eval default 0.8) and the finer ones are skipped; the first three channels for
the xyz types), de-normalised with the
object's ``(center, scale)`` (``renderer.norm_params``: bbox centre and half the largest extent of
the mesh the renderer uses), and the pixels whose predicted modal mask exceeds 0.5 give 2D-3D
correspondences: 2D = the pixel centre ``(u + 0.5, v + 0.5)`` of the 64x64 crop in the plane of
``K_64``, 3D = the decoded point. :func:`solve_pnp` runs ``cv2.solvePnPRansac`` (EPnP minimal
solver, reprojection threshold ``pnp_reproj_px`` = 1 px of the 64x64 crop by default, i.e.
``crop side / 64`` pixels of the full image, about the quantisation of the feature grid) and
refines the pose on the inliers with Levenberg-Marquardt (``cv2.solvePnPRefineLM``). A crop with
fewer than ``pnp_min_points`` foreground pixels, a failed RANSAC or a pose behind the camera gives
no estimate (counted as ``pnp_failed``).

Detections whose object is not known (not in the checkpoint, without references or without a
mesh in the renderer) are skipped and counted (``unknown_object``), as are boxes with zero width
or height (``empty_bbox``) and boxes that do not overlap the image or are more than
``MAX_BOX_SIZE`` (10) times its size (``bbox_outside_image``: their crop would be empty and its
intrinsics degenerate); :meth:`estimate_with_info` returns the counts.
"""

from __future__ import annotations

import time
from collections import Counter
from typing import Sequence

import cv2
import numpy as np
import torch

from ..geometry.camera import crop_box_from_bbox, crop_image, crop_intrinsics
from ..geometry.encoding import GATE_AMPLITUDE, normalization_params
from ..model.extractor import FEATURE_SIZE
from ..model.features import decode_geometry

__all__ = ["PoseEstimator", "solve_pnp", "FEATURE_SIZE", "STAGE_CROP", "STAGE_MULTI",
           "STAGE_EXTRACTOR", "STAGE_PNP", "iter_stage", "MAX_BOX_SIZE"]

STAGE_CROP = "crop"
STAGE_MULTI = "extractor+multi_ref"
STAGE_EXTRACTOR = "extractor"
STAGE_PNP = "pnp"
MAX_BOX_SIZE = 10.0
"""A detection box larger than this many times the image (or not overlapping it) is skipped."""


def iter_stage(k: int) -> str:
    """Name of the k-th (1-based) single-reference iteration stage."""
    return f"iter_{k}"


def _np64(x) -> np.ndarray:
    if isinstance(x, torch.Tensor):
        x = x.detach().cpu().numpy()
    return np.asarray(x, dtype=np.float64)


def solve_pnp(coords: np.ndarray, mask: np.ndarray, K: np.ndarray, center=None, scale=1.0,
              reproj_px: float = 1.0, iterations: int = 150, confidence: float = 0.999,
              min_points: int = 6, normalized: bool = True):
    """Pose from dense 2D-3D correspondences of one crop (the PnP baseline).

    Args:
        coords: (3, H, W) object coordinates per pixel: normalised ``p_n`` (``normalized=True``,
            de-normalised as ``p = p_n * scale + center``) or metres.
        mask: (H, W) bool (or probabilities, thresholded at 0.5): the pixels to use.
        K: (3, 3) intrinsics of the (H, W) crop; pixel (u, v) is the point (u + 0.5, v + 0.5).
        center, scale: the object's normalisation (metres), see
            :func:`mrpe_dr.geometry.encoding.normalization_params`.
        reproj_px: RANSAC inlier threshold in pixels of this crop.
        iterations, confidence: RANSAC parameters.
        min_points: fewer foreground pixels -> no pose.
    Returns:
        ``(R (3, 3), t (3,) metres, n_inliers)`` or ``None`` when no pose was found.
    """
    coords = _np64(coords)
    m = _np64(mask)
    if m.ndim == 3:
        m = m[0]
    m = m > 0.5
    if coords.shape[0] != 3 or coords.shape[1:] != m.shape:
        raise ValueError(f"solve_pnp: coords must be (3, H, W) matching mask (H, W), got "
                         f"{coords.shape} and {m.shape}")
    vs, us = np.nonzero(m)
    if len(us) < max(4, int(min_points)):
        return None
    pts3 = coords[:, vs, us].T
    if normalized:
        c = np.zeros(3) if center is None else _np64(center).reshape(3)
        pts3 = pts3 * float(scale) + c
    pts2 = np.stack([us + 0.5, vs + 0.5], 1).astype(np.float64)
    ok_fin = np.isfinite(pts3).all(1)
    pts3, pts2 = pts3[ok_fin], pts2[ok_fin]
    if len(pts3) < max(4, int(min_points)):
        return None
    Kd = _np64(K).reshape(3, 3)
    try:
        ok, rvec, tvec, inl = cv2.solvePnPRansac(
            pts3.reshape(-1, 1, 3), pts2.reshape(-1, 1, 2), Kd, None,
            iterationsCount=int(iterations), reprojectionError=float(reproj_px),
            confidence=float(confidence), flags=cv2.SOLVEPNP_EPNP)
    except cv2.error:
        return None
    if not ok or inl is None or len(inl) < 4:
        return None
    inl = inl.reshape(-1)
    try:
        rvec, tvec = cv2.solvePnPRefineLM(pts3[inl].reshape(-1, 1, 3), pts2[inl].reshape(-1, 1, 2),
                                          Kd, None, rvec.copy(), tvec.copy())
    except cv2.error:
        pass
    R, _ = cv2.Rodrigues(rvec)
    t = tvec.reshape(3)
    if not (np.isfinite(R).all() and np.isfinite(t).all()) or t[2] <= 0:
        return None
    return R.astype(np.float64), t.astype(np.float64), int(len(inl))


class _TimedRender:
    """Wraps ``render_fn`` and records the wall-clock time of each call (start and end)."""

    def __init__(self, render_fn):
        self.render_fn = render_fn
        self.starts: list[float] = []
        self.ends: list[float] = []

    def __call__(self, *args, **kw):
        self.starts.append(time.perf_counter())
        out = self.render_fn(*args, **kw)
        self.ends.append(time.perf_counter())
        return out


class PoseEstimator:
    """MRPE (or the PnP baseline) on the detections of one image; see the module docstring.

    Args:
        model: a :class:`mrpe_dr.model.MRPE` (put in eval mode here).
        refs: the offline references; its rows are reordered to ``obj_ids``.
        renderer: object with ``render(obj_ids, R, t, K, H, W) -> dict(coords, mask, mask_visib,
            depth)`` and ``norm_params {obj_id: (center, scale)}`` (a FeatureRenderer).
        obj_ids: BOP ids in the order of the model's ``obj_index`` (the checkpoint's
            ``obj_ids``: the rows of the AdaIN embedding); default: ``refs.obj_ids``.
        device: torch device of the network.
        n_iters: single-reference iterations at test time.
        input_size: side of the network's input crop; default ``model.cfg.extractor.input_size``.
        crop_scale: zoom-in crop side relative to ``max(w, h)`` of the box.
        method: ``'mrpe'`` or ``'pnp'``.
        colors: a :class:`mrpe_dr.render.SurfaceColors` (required by feature 'rgb': adds
            ``color`` to the renders and to the references).
        pnp_reproj_px, pnp_iterations, pnp_min_points: see :func:`solve_pnp`.
        pnp_min_amplitude: PE features: the amplitude a frequency needs to be decoded for PnP
            (:func:`mrpe_dr.geometry.encoding.decode_positional_encoding`; default
            :data:`~mrpe_dr.geometry.encoding.GATE_AMPLITUDE`, as eval's; 0: every frequency).
    """

    def __init__(self, model, refs, renderer, obj_ids: Sequence[int] | None = None,
                 device="cpu", n_iters: int = 4, input_size: int | None = None,
                 crop_scale: float = 1.5, method: str = "mrpe", pnp_reproj_px: float = 1.0,
                 pnp_iterations: int = 150, pnp_min_points: int = 6, colors=None,
                 pnp_min_amplitude: float = GATE_AMPLITUDE):
        if method not in ("mrpe", "pnp"):
            raise ValueError(f"method must be 'mrpe' or 'pnp', got {method!r}")
        if n_iters < 0:
            raise ValueError(f"n_iters must be >= 0, got {n_iters}")
        if not crop_scale > 0:
            raise ValueError(f"crop_scale must be > 0, got {crop_scale}")
        self.device = torch.device(device)
        self.model = model.to(self.device).eval()
        ecfg = model.cfg.extractor
        self.feature = ecfg.feature
        if self.feature == "rgb" and colors is None:
            raise ValueError("feature 'rgb' needs the objects' surface colours (colors=SurfaceColors)")
        if self.feature == "rgb" and method == "pnp":
            raise ValueError("method 'pnp' needs a coordinate feature; this model's is 'rgb'")
        self.colors = colors
        self.n_freqs = int(ecfg.n_freqs)
        self.input_size = int(input_size if input_size is not None else ecfg.input_size)
        self.n_iters = int(n_iters)
        self.crop_scale = float(crop_scale)
        self.method = method
        self.pnp_reproj_px = float(pnp_reproj_px)
        self.pnp_iterations = int(pnp_iterations)
        self.pnp_min_points = int(pnp_min_points)
        self.pnp_min_amplitude = float(pnp_min_amplitude)
        self.renderer = renderer
        ref_ids = [int(o) for o in refs.obj_ids.tolist()]
        self.obj_ids = [int(o) for o in (obj_ids if obj_ids is not None else ref_ids)]
        if len(set(self.obj_ids)) != len(self.obj_ids):
            raise ValueError(f"obj_ids has duplicates: {self.obj_ids}")
        n_emb = int(getattr(ecfg, "n_objects", len(self.obj_ids)))
        if ecfg.adain and n_emb != len(self.obj_ids):
            raise ValueError(f"the model embeds {n_emb} object classes but obj_ids lists "
                             f"{len(self.obj_ids)}: {self.obj_ids}")
        self.obj_index = {o: i for i, o in enumerate(self.obj_ids)}
        # references in obj_index order; objects without references get a copy of the first row
        # (never used: their detections are skipped as unknown)
        have = [o for o in self.obj_ids if o in ref_ids]
        if not have:
            raise ValueError(f"the references hold objects {ref_ids}, none of {self.obj_ids}")
        rows = [refs.index_of(o) if o in ref_ids else refs.index_of(have[0]) for o in self.obj_ids]
        idx = torch.tensor(rows, dtype=torch.long)
        if self.feature == "rgb" and refs.color is None:
            refs = refs.with_colors(colors)
        self.refs = refs.select(idx, torch.tensor(self.obj_ids, dtype=torch.long)).to(self.device)
        rend_ids = set(int(o) for o in getattr(renderer, "obj_ids", self.obj_ids))
        self.known = sorted(o for o in self.obj_ids if o in ref_ids and o in rend_ids)
        self.norm_params = {}
        for o in self.known:
            np_ = getattr(renderer, "norm_params", {}).get(o)
            if np_ is not None:
                self.norm_params[o] = (np.asarray(np_[0], np.float64).reshape(3), float(np_[1]))
        # filled by from_checkpoint
        self.checkpoint: dict | None = None
        self.meshes: dict | None = None
        self.mesh_less = False

    # ------------------------------------------------------------------------------------------
    @classmethod
    def from_checkpoint(cls, ckpt_path, dataset_root, refs_dir=None, device="cpu",
                        obj_ids: Sequence[int] | None = None, variant: str = "llvm_ad_rgb",
                        **kw) -> "PoseEstimator":
        """Build the estimator of a training checkpoint for a BOP dataset.

        Loads the checkpoint (:func:`mrpe_dr.checkpoint.load_checkpoint`), refuses it when it was
        not trained on the dataset's objects (``obj_ids`` given: those; else every object of
        ``models/models_info.json``; :func:`mrpe_dr.checkpoint.check_objects` raises
        :class:`~mrpe_dr.checkpoint.CheckpointError`), loads the references (``refs_dir``,
        default the checkpoint's ``refs_dir``) of those objects, the meshes
        ``<dataset>/models/obj_XXXXXX.ply`` (or, for mesh-less references, the carved surfaces)
        and builds the renderer. Other keywords go to the constructor.
        """
        from ..checkpoint import CheckpointError, build_model, check_objects, load_checkpoint
        from ..data import bop
        from ..data.meshes import load_meshes
        from ..refs.store import load_carved_meshes, load_refs, load_refs_meta
        from ..render import FeatureRenderer

        ck = load_checkpoint(ckpt_path)
        if obj_ids is None:
            obj_ids = sorted(bop.load_models_info(bop.models_info_path(dataset_root)))
        obj_ids = sorted(int(o) for o in obj_ids)
        check_objects(ck, obj_ids, f"dataset {dataset_root}")
        refs_dir = refs_dir or ck.get("refs_dir")
        if not refs_dir:
            raise CheckpointError(f"checkpoint {ck['_path']} records no 'refs_dir'; pass the "
                                  f"references folder (refs_dir=...)")
        meta = load_refs_meta(refs_dir)
        mesh_less = bool(meta.get("mesh_less", False))
        per_obj = load_refs(refs_dir, obj_ids)
        if mesh_less:
            meshes = load_carved_meshes(refs_dir, obj_ids)
        else:
            meshes = load_meshes(dataset_root, obj_ids)
        # the coordinates of the references must be normalised like the renderer's
        for o in obj_ids:
            c, s = normalization_params(np.asarray(meshes[o].vertices))
            d = per_obj[o]
            if "norm_center" in d and "norm_scale" in d:
                rc, rs = d["norm_center"].double().numpy(), float(d["norm_scale"])
                if np.abs(rc - c).max() > 1e-4 * s + 1e-7 or abs(rs - s) > 1e-4 * s + 1e-7:
                    raise CheckpointError(
                        f"references {refs_dir}: object {o} was normalised with centre "
                        f"{np.round(rc, 5).tolist()} and scale {rs:.5f} but its mesh in "
                        f"{dataset_root} gives {np.round(c, 5).tolist()} and {float(s):.5f}: the "
                        f"references belong to other meshes; rerun `just render-refs`")
        from ..model.bank import ReferenceBank

        bank = ReferenceBank.from_objects(per_obj)
        renderer = FeatureRenderer(meshes, variant=variant)
        model = build_model(ck, device)
        if model.cfg.extractor.feature == "rgb" and "colors" not in kw:
            if mesh_less:
                raise CheckpointError(f"checkpoint {ck['_path']}: feature 'rgb' needs the objects' "
                                      f"coloured meshes; the references {refs_dir} are mesh-less")
            from ..render.colors import SurfaceColors

            kw["colors"] = SurfaceColors.from_dataset(dataset_root, obj_ids)
        est = cls(model, bank, renderer, obj_ids=[int(o) for o in ck["obj_ids"]], device=device,
                  **kw)
        est.checkpoint, est.meshes, est.mesh_less = ck, meshes, mesh_less
        est.refs_dir = str(refs_dir)
        return est

    # ------------------------------------------------------------------------------------------
    def render_fn(self, obj_ids, R, t, K, height, width):
        """The render function handed to the network (``renderer.render``)."""
        out = self.renderer.render(obj_ids, R, t, K, height, width)
        if self.colors is not None:
            out = self.colors.add_to(out, obj_ids)
        return out

    def stage_names(self) -> list[str]:
        """Timing stages of this estimator, in order."""
        if self.method == "pnp":
            return [STAGE_CROP, STAGE_EXTRACTOR, STAGE_PNP]
        return [STAGE_CROP, STAGE_MULTI] + [iter_stage(k) for k in range(1, self.n_iters + 1)]

    def _crops(self, image_rgb: np.ndarray, K: np.ndarray, dets: list[dict]):
        img = image_rgb.astype(np.float32) / 255.0
        S = self.input_size
        crops, Ks = [], []
        for d in dets:
            box = crop_box_from_bbox(np.asarray(d["bbox"], np.float64), self.crop_scale)
            crops.append(crop_image(img, box, S, cv2.INTER_LINEAR))
            Ks.append(crop_intrinsics(K, box, FEATURE_SIZE))
        x = torch.from_numpy(np.stack(crops)).permute(0, 3, 1, 2).contiguous()
        return x, torch.from_numpy(np.stack(Ks)).float()

    def estimate(self, image_rgb: np.ndarray, K, detections: Sequence[dict]) -> list[dict]:
        """Poses of the detections of one image.

        Args:
            image_rgb: uint8 (H, W, 3) RGB.
            K: (3, 3) intrinsics of the image.
            detections: ``[dict(obj_id, bbox [x, y, w, h], score)]``.
        Returns:
            one dict per estimated detection, in detection order: ``obj_id, score, R (3, 3),
            t (3,) metres, R_m, t_m`` (the medoid of the multi-reference candidates), ``stages``
            (list of ``(R, t)`` after each single-reference iteration), ``bbox``, ``time_s`` (wall
            time of the whole call, the same for every result of the image), ``det_index``.
        """
        return self.estimate_with_info(image_rgb, K, detections)[0]

    def estimate_with_info(self, image_rgb: np.ndarray, K, detections: Sequence[dict]):
        """:meth:`estimate` plus ``info = dict(time_s, timings {stage: seconds for the batch},
        n_objects, skipped {reason: count})``."""
        t_start = time.perf_counter()
        image_rgb = np.asarray(image_rgb)
        if image_rgb.ndim != 3 or image_rgb.shape[2] != 3 or image_rgb.dtype != np.uint8:
            raise ValueError(f"image_rgb must be uint8 (H, W, 3), got {image_rgb.dtype} "
                             f"{image_rgb.shape}")
        K = _np64(K)
        if K.shape != (3, 3):
            raise ValueError(f"K must be (3, 3), got {K.shape}")
        skipped: Counter = Counter()
        dets, det_idx = [], []
        for i, d in enumerate(detections):
            o = int(d["obj_id"])
            bb = np.asarray(d["bbox"], np.float64).reshape(-1)
            if o not in self.known:
                skipped["unknown_object"] += 1
                continue
            if bb.shape != (4,) or not np.isfinite(bb).all() or bb[2] <= 0 or bb[3] <= 0:
                skipped["empty_bbox"] += 1
                continue
            H, W = image_rgb.shape[:2]
            if (bb[0] >= W or bb[1] >= H or bb[0] + bb[2] <= 0 or bb[1] + bb[3] <= 0
                    or max(bb[2], bb[3]) > MAX_BOX_SIZE * max(H, W)):
                skipped["bbox_outside_image"] += 1
                continue
            dets.append({"obj_id": o, "bbox": bb, "score": float(d.get("score", 1.0))})
            det_idx.append(i)
        timings: dict[str, float] = {}
        results: list[dict] = []
        if dets:
            t0 = time.perf_counter()
            x, K64 = self._crops(image_rgb, K, dets)
            timings[STAGE_CROP] = time.perf_counter() - t0
            x, K64 = x.to(self.device), K64.to(self.device)
            oi = torch.tensor([self.obj_index[d["obj_id"]] for d in dets], dtype=torch.long,
                              device=self.device)
            if self.method == "mrpe":
                poses = self._run_mrpe(x, oi, K64, timings, skipped)
            else:
                poses = self._run_pnp(x, oi, K64, dets, timings, skipped)
            for j, p in enumerate(poses):
                if p is None:
                    continue
                d = dets[j]
                results.append({"obj_id": d["obj_id"], "score": d["score"], "bbox": d["bbox"],
                                "det_index": det_idx[j], **p})
        time_s = time.perf_counter() - t_start
        for r in results:
            r["time_s"] = time_s
        info = {"time_s": time_s, "timings": timings, "n_objects": len(dets),
                "n_estimates": len(results), "skipped": dict(skipped)}
        return results, info

    # ------------------------------------------------------------------------------------------
    @torch.no_grad()
    def _run_mrpe(self, x, oi, K64, timings, skipped) -> list:
        timed = _TimedRender(self.render_fn)
        t0 = time.perf_counter()
        out = self.model(x, oi, K64, self.refs, timed, n_iters=self.n_iters)
        t_end = time.perf_counter()
        starts, ends = timed.starts, timed.ends
        if len(starts) != self.n_iters:
            raise RuntimeError(f"the model rendered {len(starts)} times for {self.n_iters} "
                               f"iterations")
        bounds = [t0] + starts + [t_end]
        timings[STAGE_MULTI] = bounds[1] - bounds[0]
        for k in range(self.n_iters):
            timings[iter_stage(k + 1)] = bounds[k + 2] - bounds[k + 1]
            timings[f"render_{k + 1}"] = ends[k] - starts[k]
        R, t = _np64(out["R"]), _np64(out["t"])
        R_m, t_m = _np64(out["R_m"]), _np64(out["t_m"])
        stages = [(_np64(Rk), _np64(tk)) for Rk, tk in out["refined"]]
        res = []
        for b in range(R.shape[0]):
            if not (np.isfinite(R[b]).all() and np.isfinite(t[b]).all()):
                skipped["non_finite_pose"] += 1
                res.append(None)
                continue
            res.append({"R": R[b], "t": t[b], "R_m": R_m[b], "t_m": t_m[b],
                        "stages": [(Rk[b], tk[b]) for Rk, tk in stages]})
        return res

    def coords_from_features(self, G: torch.Tensor) -> torch.Tensor:
        """Normalised object coordinates (B, 3, H, W) from the predicted geometric feature."""
        return decode_geometry(G, self.feature, self.n_freqs, self.pnp_min_amplitude)

    def pnp_from_features(self, G, mask_visib, K64, obj_ids: Sequence[int]) -> list:
        """PnP poses of a batch from predicted features: ``G`` (B, C_g, 64, 64), ``mask_visib``
        (B, 1, 64, 64) probabilities, ``K64`` (B, 3, 3), the BOP ids -> list of ``(R, t, n)`` or
        None (see :func:`solve_pnp`)."""
        coords = _np64(self.coords_from_features(torch.as_tensor(G).float()))
        masks = _np64(mask_visib)
        K64 = _np64(K64)
        out = []
        for b, o in enumerate(obj_ids):
            if int(o) not in self.norm_params:
                raise KeyError(f"object {o}: no normalisation parameters (center, scale) in the "
                               f"renderer")
            c, s = self.norm_params[int(o)]
            out.append(solve_pnp(coords[b], masks[b, 0], K64[b], c, s, self.pnp_reproj_px,
                                 self.pnp_iterations, min_points=self.pnp_min_points))
        return out

    @torch.no_grad()
    def _run_pnp(self, x, oi, K64, dets, timings, skipped) -> list:
        t0 = time.perf_counter()
        ext = self.model.extractor(x, oi)
        t1 = time.perf_counter()
        timings[STAGE_EXTRACTOR] = t1 - t0
        sols = self.pnp_from_features(ext["G"], ext["mask_visib"], K64, [d["obj_id"] for d in dets])
        timings[STAGE_PNP] = time.perf_counter() - t1
        res = []
        for s in sols:
            if s is None:
                skipped["pnp_failed"] += 1
                res.append(None)
                continue
            R, t, n = s
            res.append({"R": R, "t": t, "R_m": R, "t_m": t, "stages": [], "n_inliers": n})
        return res
