"""Training crops rendered on the fly (issue 15, item 4: views without limit).

The offline ``train_pbr`` set gives each object a few hundred to a few thousand views; a network
trained on it for long enough sees every view dozens of times and over-fits them. Here every
training sample is a **fresh scene**: the synthesizer's own layout sampler (:class:`SceneSampler`,
mode ``pbr``: targets, distractors, floor, camera, lights, environment, materials) draws a layout,
and only the zoom-in crop of one target is path-traced, at the network's input size, by the
synthesizer's persistent Mitsuba scene (:class:`MitsubaScene`) whose ``mrpe_pinhole`` sensor is
pointed at the crop (its intrinsics are opaque Dr.Jit variables, so no kernel is recompiled from
one sample to the next). A 128x128 crop has ~19x fewer pixels than a 640x480 image.

One sample (:meth:`CropRenderer.sample`), everything in the camera frame of the full image
(the dataset's ``camera``, intrinsics ``K``):

1. a ``pbr`` layout; its targets are tried in random order (only ``obj_ids``);
2. the target's amodal box from its projected mesh vertices (exact: a silhouette's extremes
   are vertices); on a 64x64 grid over that box, one ray cast of the whole scene gives the modal
   mask and the :class:`~mrpe_dr.render.FeatureRenderer` the amodal one (the object alone), so
   ``visib_fract`` = visible / all silhouette pixels (BOP's definition: pixels outside the image
   count as not visible) and ``bbox_visib`` is the box of the visible grid cells; a target with
   ``visib_fract < min_visib_fract`` is skipped (after ``max_tries`` layouts: an error);
3. the zoom-in box from ``bbox_visib`` exactly as :class:`~mrpe_dr.data.QueryCropDataset` does
   (dynamic zoom-in shift / scale, ``crop_scale``);
4. exposure as the synthesizer's (95th luminance percentile -> the layout's exposure target),
   measured on a 4-spp thumbnail of the full image (the film's top 128x96 pixels at
   ``K / 5``), so a crop is exposed like the full image it would have been cut from;
5. the crop path-traced at ``input_size`` with the crop intrinsics ``K_crop``; when the crop's
   side in the full image is ``s < input_size`` pixels, the render is reduced to ``s`` pixels and
   enlarged back (area, then bilinear), and the sample count is scaled by ``(s / input_size)^2``
   (at least 1), so small objects have the blur and the noise of a crop of a full render;
6. the modal masks at ``input_size`` and ``feat_size`` from pixel-centre ray casts of the whole
   scene through ``K_crop`` (as the offline masks come from a pixel-centre ray cast); pixels
   whose centre falls outside the full image are 0 in image and masks (the offline crop's
   zero padding).

Known differences from a crop of an offline image: the crop is rendered with the film's
reconstruction filter at the crop's resolution (an offline crop is a bilinear resampling of the
full render, which aliases when it shrinks a large object), and ``visib_fract`` / ``bbox_visib``
come from a 64x64 grid over the object's box, not from every pixel.

:class:`OnlineCropDataset` wraps the renderer as a torch Dataset with the items of
``QueryCropDataset`` (same keys, shapes and augmentations), randomness a pure function of
``(seed, epoch, index)``. The objects must be the dataset's own (same meshes as
``<dataset>/models``): they are rebuilt from the dataset's ``synth_config.yaml`` and checked
against ``models_info.json``.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import torch

from .config import SynthConfig, SynthError
from .layout import Layout, SceneSampler
from .objects import SynthObject, floor_mesh, load_objects, make_distractor_bank
from .scene import MitsubaScene

__all__ = ["CropRenderer", "OnlineCropDataset", "load_dataset_synth_config", "check_objects_match"]

GRID = 64
"""Side of the ray grid over the amodal box that gives ``visib_fract`` and ``bbox_visib``."""
THUMB_SCALE = 0.2
"""The exposure thumbnail: the full image at this scale (640x480 -> 128x96)."""
THUMB_SPP = 4
"""Samples per pixel of the thumbnail (at 1 spp the noise lifts the 95th percentile: crops came
out ~20 % darker than crops of full renders)."""


def load_dataset_synth_config(root) -> SynthConfig:
    """The :class:`SynthConfig` a synthetic BOP dataset was made with (``<root>/synth_config.yaml``,
    written by ``just synth``); a clear error for a dataset that has none (e.g. real BOP data)."""
    from mrpe_dr.config import load_config

    path = Path(root) / "synth_config.yaml"
    if not path.is_file():
        raise SynthError(f"{path}: not found; online rendering (data.online=true) needs a dataset "
                         f"made by `just synth` (its synth_config.yaml says how to draw new scenes); "
                         f"for other datasets train offline (data.online=false)")
    return load_config(SynthConfig, path)


def check_objects_match(objects: dict[int, SynthObject], root, obj_ids) -> None:
    """Refuse objects that are not the dataset's: every ``obj_id`` must be made by the config, and
    the dataset's diameter (models_info.json, mm) must lie between the mesh's largest bounding-box
    side and its box diagonal (0.5 % slack), which a mesh of another size or shape fails (the GT
    features are rendered from the dataset's models, the images from these meshes)."""
    from mrpe_dr.data import bop

    infos = bop.load_models_info(bop.models_info_path(root))
    for o in obj_ids:
        if o not in objects:
            raise SynthError(f"{Path(root) / 'synth_config.yaml'}: obj_id {o} is not among the "
                             f"objects it makes ({sorted(objects)})")
        v = np.asarray(objects[o].mesh.vertices, np.float64)
        ext = v.max(0) - v.min(0)
        d_ds = float(infos[o]["diameter"]) / 1000.0
        # the diameter is at least the box's largest side and at most its diagonal
        if not (ext.max() * 0.995 <= d_ds <= np.linalg.norm(ext) * 1.005):
            raise SynthError(f"{bop.models_info_path(root)}: obj_id {o} has diameter {d_ds * 1000:.1f} mm "
                             f"but the mesh drawn from synth_config.yaml spans {ext * 1000} mm: "
                             f"the dataset's models are not the synthesizer's objects")


def _inside_image(K_crop: np.ndarray, n: int, K: np.ndarray, W: int, H: int) -> np.ndarray:
    """(n, n) bool: whether the centre of each pixel of the crop lies inside the full image."""
    u, v = np.meshgrid(np.arange(n) + 0.5, np.arange(n) + 0.5)
    A = K @ np.linalg.inv(K_crop)  # crop pixel -> full-image pixel (an affine map)
    x = A[0, 0] * u + A[0, 1] * v + A[0, 2]
    y = A[1, 0] * u + A[1, 1] * v + A[1, 2]
    return (x >= 0) & (x < W) & (y >= 0) & (y < H)


class CropRenderer:
    """Fresh zoom-in training crops of a synthetic dataset's objects (see the module docstring).

    Args:
        cfg: the dataset's synthesizer config (objects, camera, render, ``train_pbr`` layout ranges).
        obj_ids: objects that may be the crop's target (all objects stay in the layouts);
            None: all.
        input_size, feat_size: sides of the image crop and of the mask at the feature size.
        spp: samples per pixel of a crop of side >= input_size (default: ``cfg.render.spp``).
        objects: the objects, if already built (else ``load_objects(cfg)``).
    """

    def __init__(self, cfg: SynthConfig, obj_ids=None, input_size: int = 128, feat_size: int = 64,
                 spp: int | None = None, objects: dict[int, SynthObject] | None = None):
        from mrpe_dr.render import FeatureRenderer

        self.cfg = cfg
        self.objects = objects if objects is not None else load_objects(cfg)
        self.obj_ids = sorted(self.objects) if obj_ids is None else [int(o) for o in obj_ids]
        self.S, self.F = int(input_size), int(feat_size)
        self.spp = int(spp or cfg.render.spp)
        diam = 2 * float(np.median([o.radius for o in self.objects.values()]))
        lo, hi = cfg.distractor_size
        bank = make_distractor_bank(cfg.seed, cfg.distractor_bank, (lo * diam, hi * diam))
        self.K = cfg.camera.K()
        self.W, self.H = cfg.camera.width, cfg.camera.height
        self.sampler = SceneSampler(self.objects, bank, cfg)
        self.mits = MitsubaScene(self.objects, bank, floor_mesh(cfg.render.floor_size),
                                 self.K, self.S, self.S, cfg.render)
        self.dr, self.mi = self.mits.dr, self.mits.mi
        self.sensor = self.mits.scene.sensors()[0]
        self.fr = FeatureRenderer({o: self.objects[o].mesh for o in self.obj_ids},
                                  variant=cfg.render.variant)
        self.verts = {o: np.asarray(self.objects[o].mesh.vertices, np.float64) for o in self.obj_ids}
        self.K_thumb = np.diag([THUMB_SCALE, THUMB_SCALE, 1.0]) @ self.K
        self.thumb_wh = (int(self.W * THUMB_SCALE), int(self.H * THUMB_SCALE))
        if self.thumb_wh[0] > self.S or self.thumb_wh[1] > self.S:
            raise ValueError(f"input_size {self.S} is smaller than the exposure thumbnail {self.thumb_wh}")

    # -- Mitsuba -------------------------------------------------------------------------------
    def _point_sensor(self, K_film: np.ndarray) -> None:
        """Aim the film (S x S) at intrinsics ``K_film`` (opaque: no recompilation)."""
        dr, mi = self.dr, self.mi
        self.sensor.fx = dr.opaque(mi.Float, float(K_film[0, 0]))
        self.sensor.fy = dr.opaque(mi.Float, float(K_film[1, 1]))
        self.sensor.cx = dr.opaque(mi.Float, float(K_film[0, 2]))
        self.sensor.cy = dr.opaque(mi.Float, float(K_film[1, 2]))
        self.sensor.skew = dr.opaque(mi.Float, float(K_film[0, 1]))

    def _visible(self, K: np.ndarray, n: int, oid: int) -> np.ndarray:
        """(n, n) bool: pixel-centre rays through K whose closest surface is object ``oid``."""
        _, ids = self.mits.cast(self.mits.pixel_rays(K, n, n)[0])
        return ids.reshape(n, n) == self.mits.shape_of[self.mits.obj_keys[oid]]

    def _render(self, K_film: np.ndarray, spp: int, seed: int) -> np.ndarray:
        self._point_sensor(K_film)
        img = self.mi.render(self.mits.scene, seed=int(seed) & 0xFFFFFFFF, spp=int(spp))
        return np.array(img, dtype=np.float32)[..., :3]

    # -- one sample ----------------------------------------------------------------------------
    def _amodal_box(self, oid: int, R: np.ndarray, t: np.ndarray):
        x = self.verts[oid] @ R.T + t
        if (x[:, 2] <= 1e-3).any():
            return None
        uv = x[:, :2] / x[:, 2:3] @ self.K[:2, :2].T + self.K[:2, 2]
        lo, hi = uv.min(0), uv.max(0)
        if hi[0] <= 0 or hi[1] <= 0 or lo[0] >= self.W or lo[1] >= self.H:
            return None
        return lo, hi

    def visibility(self, oid: int, R: np.ndarray, t: np.ndarray):
        """``(visib_fract, bbox_visib (x, y, w, h) or None)`` of a target of the current geometry,
        from the 64x64 grid over its amodal box."""
        from mrpe_dr.geometry.camera import crop_intrinsics

        box = self._amodal_box(oid, R, t)
        if box is None:
            return 0.0, None
        lo, hi = box
        side = float(max(hi - lo)) * 1.02 + 1e-6
        c = 0.5 * (lo + hi)
        gbox = np.array([c[0] - side / 2, c[1] - side / 2, side, side])
        Kg = crop_intrinsics(self.K, gbox, GRID)
        amodal = self.fr.render([oid], R[None], t[None], Kg, GRID, GRID)["mask"][0, 0].numpy() > 0.5
        n_all = int(amodal.sum())
        if n_all == 0:
            return 0.0, None
        vis = self._visible(Kg, GRID, oid) & amodal & _inside_image(Kg, GRID, self.K, self.W, self.H)
        n_vis = int(vis.sum())
        if n_vis == 0:
            return 0.0, None
        rows, cols = np.nonzero(vis)
        cell = side / GRID
        bbox = np.array([gbox[0] + cols.min() * cell, gbox[1] + rows.min() * cell,
                         (cols.max() - cols.min() + 1) * cell, (rows.max() - rows.min() + 1) * cell])
        return n_vis / n_all, bbox

    def sample(self, rng: np.random.Generator, crop_scale: float = 1.5, dzi_shift: float = 0.0,
               dzi_scale: float = 0.0, min_visib_fract: float = 0.2, max_tries: int = 50) -> dict:
        """One fresh crop. Returns dict(rgb (S,S,3) float32 in [0,1], mask_in (S,S) float32,
        mask_feat (F,F) float32 (modal masks), box (4,) the crop in the full image, K (3,3) of
        the full image, R (3,3), t (3,) metres, obj_id, visib_fract, tries, layout (the
        :class:`Layout`))."""
        from mrpe_dr.data.augment import zoom_in_box
        from mrpe_dr.geometry.camera import crop_intrinsics

        for tries in range(1, max_tries + 1):
            L: Layout = self.sampler.sample(rng, "pbr", 0)
            cand = [i for i, p in enumerate(L.targets) if p.key in self.verts]
            if not cand:
                continue
            self.mits.set_geometry(L)
            found = None
            for i in rng.permutation(cand):
                R, t = L.target_pose(int(i))
                frac, bbox = self.visibility(L.targets[i].key, R, t)
                if bbox is not None and frac >= min_visib_fract:
                    found = (int(i), R, t, frac, bbox)
                    break
            if found is not None:
                break
        else:
            raise SynthError(f"online rendering: no target with visib_fract >= {min_visib_fract} "
                             f"in {max_tries} layouts (objects {self.obj_ids})")
        i, R, t, frac, (x, y, w, h) = found
        oid = int(L.targets[i].key)
        box = zoom_in_box((x, y, w, h), crop_scale, rng, dzi_shift, dzi_scale)
        self.sampler.environment(rng, L)
        self.mits.set_appearance(L)
        # exposure from a thumbnail of the full image (the synthesizer's auto exposure)
        tw, th = self.thumb_wh
        thumb = self._render(self.K_thumb, THUMB_SPP, int(rng.integers(0, 2 ** 32)))[:th, :tw]
        gain = MitsubaScene.exposure_gain(thumb, L.exposure)
        # the crop
        S = self.S
        K_c = crop_intrinsics(self.K, box, S)
        side = float(box[2])
        spp = self.spp if side >= S else max(1, int(round(self.spp * (side / S) ** 2)))
        lin = self._render(K_c, spp, int(rng.integers(0, 2 ** 32)))
        img = MitsubaScene.encode(lin, gain)
        if side < S:
            s_px = max(2, int(round(side)))
            img = cv2.resize(cv2.resize(img, (s_px, s_px), interpolation=cv2.INTER_AREA), (S, S),
                             interpolation=cv2.INTER_LINEAR)
        inside = _inside_image(K_c, S, self.K, self.W, self.H)
        rgb = img.astype(np.float32) / 255.0 * inside[..., None]
        m_in = self._visible(K_c, S, oid) & inside
        K_f = crop_intrinsics(self.K, box, self.F)
        m_feat = self._visible(K_f, self.F, oid) & _inside_image(K_f, self.F, self.K, self.W, self.H)
        return dict(rgb=rgb, mask_in=m_in.astype(np.float32), mask_feat=m_feat.astype(np.float32),
                    box=np.asarray(box, np.float64), K=self.K.copy(), R=R, t=t, obj_id=oid,
                    visib_fract=float(frac), tries=tries, layout=L)


class OnlineCropDataset(torch.utils.data.Dataset):
    """Query crops of fresh scenes, with the items of :class:`~mrpe_dr.data.QueryCropDataset`.

    Args:
        root: the synthetic BOP dataset (its ``synth_config.yaml`` and ``models/``).
        obj_ids: the training objects (their order defines ``obj_index``).
        length: the number of distinct items per epoch (the index only seeds the scene).
        Others as :class:`~mrpe_dr.data.QueryCropDataset`; ``spp``: see :class:`CropRenderer`.

    The renderer is built lazily in the process that first asks for an item (a DataLoader worker
    has its own), with Dr.Jit limited to ``threads`` threads there (0: Dr.Jit's default).
    """

    def __init__(self, root, obj_ids, input_size: int = 128, feat_size: int = 64,
                 min_visib_fract: float = 0.2, crop_scale: float = 1.5, train: bool = True,
                 dzi_shift: float = 0.15, dzi_scale: float = 0.15, color_jitter: float = 1.0,
                 seed: int = 0, length: int = 100000, spp: int | None = None, threads: int = 0):
        self.root = Path(root)
        self.cfg = load_dataset_synth_config(self.root)
        self.obj_ids = [int(o) for o in obj_ids]
        self.obj_index = {o: i for i, o in enumerate(self.obj_ids)}
        self._objects = load_objects(self.cfg)  # (the procedural ones take seconds to build)
        check_objects_match(self._objects, self.root, self.obj_ids)
        self.input_size, self.feat_size = int(input_size), int(feat_size)
        self.min_visib_fract, self.crop_scale = float(min_visib_fract), float(crop_scale)
        self.train, self.dzi_shift, self.dzi_scale = train, dzi_shift, dzi_scale
        self.color_jitter, self.seed, self.epoch = color_jitter, int(seed), 0
        self.length, self.spp, self.threads = int(length), spp, int(threads)
        self._renderer: CropRenderer | None = None

    def __getstate__(self):  # the renderer (Mitsuba objects) stays in its process
        d = dict(self.__dict__)
        d["_renderer"] = d["_objects"] = None
        return d

    def __len__(self) -> int:
        return self.length

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    @property
    def renderer(self) -> CropRenderer:
        if self._renderer is None:
            if self.threads > 0:
                import drjit as dr

                dr.set_thread_count(self.threads)
            self._renderer = CropRenderer(self.cfg, self.obj_ids, self.input_size, self.feat_size,
                                          spp=self.spp, objects=self._objects)
            self._objects = None
        return self._renderer

    def __getitem__(self, idx) -> dict:
        from mrpe_dr.data.augment import color_jitter
        from mrpe_dr.geometry.camera import crop_intrinsics

        epoch = self.epoch
        if isinstance(idx, (tuple, list)):
            idx, epoch = int(idx[0]), int(idx[1])
        rng = np.random.default_rng([self.seed, epoch, int(idx), 0x0511E])
        dz = (self.dzi_shift, self.dzi_scale) if self.train else (0.0, 0.0)
        s = self.renderer.sample(rng, self.crop_scale, dz[0], dz[1], self.min_visib_fract)
        crop = s["rgb"]
        if self.train and self.color_jitter > 0:
            crop = color_jitter(crop, rng, self.color_jitter)
        K = s["K"]
        return {
            "image": torch.from_numpy(np.ascontiguousarray(crop.transpose(2, 0, 1))),
            "mask_visib_in": torch.from_numpy(s["mask_in"][None]),
            "mask_visib": torch.from_numpy(s["mask_feat"][None]),
            "K": torch.from_numpy(crop_intrinsics(K, s["box"], self.feat_size)).float(),
            "K_full": torch.from_numpy(K).float(),
            "crop_box": torch.from_numpy(s["box"].astype(np.float32)),
            "R": torch.from_numpy(np.asarray(s["R"], np.float32)),
            "t": torch.from_numpy(np.asarray(s["t"], np.float32)),
            "obj_id": torch.tensor(s["obj_id"]),
            "obj_index": torch.tensor(self.obj_index[s["obj_id"]]),
            "scene_id": torch.tensor(-1),
            "im_id": torch.tensor(int(idx)),
            "gt_idx": torch.tensor(0),
        }


def _sample_cost(root: str, n: int = 32, threads: int = 0) -> dict:
    """Median seconds per sample of :class:`OnlineCropDataset` on ``root`` (bench helper)."""
    import time

    from mrpe_dr.data import bop

    ids = sorted(bop.load_models_info(bop.models_info_path(root)))
    ds = OnlineCropDataset(root, ids, threads=threads)
    ds[0]  # build + compile
    ts = []
    for k in range(1, n + 1):
        t0 = time.perf_counter()
        ds[k]
        ts.append(time.perf_counter() - t0)
    return {"median_s": float(np.median(ts)), "mean_s": float(np.mean(ts)), "n": n}


if __name__ == "__main__":  # pragma: no cover
    import sys

    print(_sample_cost(sys.argv[1] if len(sys.argv) > 1 else "data/demo"))
