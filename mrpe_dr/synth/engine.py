"""The generator proper: :class:`_Engine` (objects, sampler, Mitsuba scene and annotator of one
dataset; renders one image), the plan of scenes, resuming (progress log, stale temporary files,
the output-folder lock, the config check), the BOP and bookkeeping writers, the contact sheet
and :func:`generate`."""

from __future__ import annotations

import dataclasses
import json
import math
import os
import time
from pathlib import Path
from typing import Callable

import cv2
import numpy as np

from mrpe_dr.config import save_resolved, to_dict
from mrpe_dr.data import bop
from mrpe_dr.fsio import remove_stale_tmp

from .annotate import DISTRACTOR_ID0, Annotator, _touches_border
from .config import (_RESUMABLE_KEYS, TEST_SCENES, SynthConfig, SynthError, _diff_keys,
                     _fingerprint, image_seed)
from .layout import Layout, SceneSampler
from .objects import SynthObject, _check_source, floor_mesh, load_objects, make_distractor_bank
from .scene import MitsubaScene

_PROGRESS = ".synth_progress.jsonl"
_FORMAT_VERSION = 1


# ----------------------------------------------------------------------------------------------
# the generator
# ----------------------------------------------------------------------------------------------

def _drop_targets(L: Layout, keep: list[int]) -> Layout:
    L2 = dataclasses.replace(L, targets=[L.targets[i] for i in keep])
    if L.main >= 0:
        L2.main = keep.index(L.main) if L.main in keep else -1
    return L2


class _Engine:
    """Objects, distractors, sampler, Mitsuba scene and annotator of one dataset."""

    def __init__(self, cfg: SynthConfig, objects: dict[int, SynthObject], hide_env: bool = False):
        self.cfg = cfg
        self.objects = objects
        diam = 2 * float(np.median([o.radius for o in objects.values()]))
        lo, hi = cfg.distractor_size
        self.bank = make_distractor_bank(cfg.seed, cfg.distractor_bank, (lo * diam, hi * diam))
        self.floor = floor_mesh(cfg.render.floor_size)
        self.K = cfg.camera.K()
        self.W, self.H = cfg.camera.width, cfg.camera.height
        self.sampler = SceneSampler(objects, self.bank, cfg)
        self.annot = Annotator(objects, self.bank, self.floor, self.K, self.W, self.H,
                               cfg.render.variant)
        self.mits = MitsubaScene(objects, self.bank, self.floor, self.K, self.W, self.H, cfg.render,
                                 hide_env=hide_env)

    def evaluate(self, L: Layout) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(mask, mask_visib, depth) of ``L``: amodal masks from the FeatureRenderer, one
        pixel-centre ray cast of the full scene for depth and visibility (``mask_visib`` = the
        amodal pixels whose closest surface is the object itself)."""
        mask = self.annot.amodal(L)
        self.mits.set_geometry(L)
        depth, hit = self.mits.raycast()
        idx = [self.mits.shape_of[self.mits.obj_keys[p.key]] for p in L.targets]
        visib = np.stack([mask[i] & (hit == idx[i]) for i in range(len(idx))]) if idx \
            else np.zeros_like(mask)
        return mask, visib, depth

    def layout(self, rng: np.random.Generator, mode: str, im_id: int):
        """A layout satisfying the mode's constraints, with the scene geometry set to it.
        Returns (layout, mask, mask_visib, depth, tries)."""
        cfg = self.cfg
        best = None
        for k in range(cfg.max_tries):
            L = self.sampler.sample(rng, mode, im_id)
            mask, visib, depth = self.evaluate(L)
            n_all = mask.reshape(len(L.targets), -1).sum(1)
            frac = visib.reshape(len(L.targets), -1).sum(1) / np.maximum(n_all, 1)
            if mode == "lm":
                m = mask[L.main]
                inside = n_all[L.main] > 0 and not _touches_border(m)
                score = float(frac[L.main]) if inside else -1.0
                ok = score >= cfg.test.lm_min_visib
            elif mode == "lmo":
                in_view = n_all > 0
                valid = int((frac[in_view] >= cfg.test.min_target_visib).sum())
                mean_v = float(frac[in_view].mean()) if in_view.any() else 1.0
                ok = valid >= 1 and mean_v <= cfg.test.lmo_max_mean_visib
                score = float(valid >= 1) - mean_v
            else:
                ok = bool((frac >= 0.1).any())
                score = float(frac.max()) if len(frac) else -1.0
            if ok:
                return L, mask, visib, depth, k + 1
            if best is None or score > best[0]:
                best = (score, L)
        L = best[1]
        if mode == "lm":  # last resort: remove everything that could hide the main object
            L = dataclasses.replace(L, targets=[L.targets[L.main]], distractors=[], main=0)
        mask, visib, depth = self.evaluate(L)
        return L, mask, visib, depth, cfg.max_tries

    def image(self, seed: int, mode: str, im_id: int) -> dict:
        """Render one image. Returns dict(rgb, depth, mask, visib, layout, gt, gt_info, synth)."""
        rng = np.random.default_rng(seed)
        L, mask, visib, depth, tries = self.layout(rng, mode, im_id)
        # targets without a pixel in the image are not annotated (they stay in the scene)
        keep = [i for i in range(len(L.targets)) if mask[i].any()]
        if len(keep) != len(L.targets):
            L = _drop_targets(L, keep)
            mask, visib = mask[keep], visib[keep]
        self.sampler.environment(rng, L)
        self.mits.set_appearance(L)
        rs = int(rng.integers(0, 2 ** 32))
        lin = self.mits.render_linear(rs)
        rgb = MitsubaScene.expose(lin, L.exposure)
        depth = np.where(depth * 1000.0 / self.cfg.depth_scale <= 65535.0, depth, 0.0)
        infos = self.annot.gt_info(L, mask, visib, depth)
        gts = []
        for i, p in enumerate(L.targets):
            R, t = L.target_pose(i)
            gts.append({"obj_id": int(p.key), "cam_R_m2c": R.reshape(-1).tolist(),
                        "cam_t_m2c": t.tolist()})
        synth = {"seed": int(seed), "render_seed": rs, "mode": mode, "tries": tries,
                 "main_gt_idx": int(L.main),
                 "distractors": [{"bank_index": int(p.key), "R_w": p.R.reshape(-1).tolist(),
                                  "t_w": p.t.tolist()} for p in L.distractors],
                 "lights": len(L.lights), "env_scale": L.env_scale, "exposure": L.exposure}
        return dict(rgb=rgb, depth=depth, mask=mask, visib=visib, layout=L, gt=gts,
                    gt_info=infos, synth=synth)


def _read_progress(path: Path) -> dict[int, dict]:
    """Records of the done images of a scene (a torn or corrupt last line is ignored)."""
    recs: dict[int, dict] = {}
    if not path.is_file():
        return recs
    with open(path, "rb") as f:
        lines = f.read().split(b"\n")
    for ln in lines:
        if not ln.strip():
            continue
        try:
            r = json.loads(ln.decode("utf-8"))
            recs[int(r["im_id"])] = r
        except (ValueError, KeyError, UnicodeDecodeError):
            continue  # an interrupted append: that image is redone
    return recs


def _append_progress(path: Path, rec: dict) -> None:
    data = (json.dumps(rec, sort_keys=True) + "\n").encode("utf-8")
    # a torn previous line (crash mid-append) must not swallow this record
    if path.is_file() and path.stat().st_size > 0:
        with open(path, "rb") as f:
            f.seek(-1, os.SEEK_END)
            if f.read(1) != b"\n":
                data = b"\n" + data
    with open(path, "ab") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())


def _records_from_jsons(root: Path, split: str, scene_id: int) -> dict[int, dict]:
    """Fallback when the progress log is missing: records from the scene JSON files."""
    p_cam = Path(bop.scene_camera_path(root, split, scene_id))
    p_gt, p_info = Path(bop.scene_gt_path(root, split, scene_id)), \
        Path(bop.scene_gt_info_path(root, split, scene_id))
    if not (p_cam.is_file() and p_gt.is_file() and p_info.is_file()):
        return {}
    cams, gts, infos = bop.load_scene_camera(p_cam), bop.load_scene_gt(p_gt), \
        bop.load_scene_gt_info(p_info)
    p_syn = Path(bop.scene_dir(root, split, scene_id)) / "scene_synth.json"
    syn = {int(k): v for k, v in json.loads(p_syn.read_text()).items()} if p_syn.is_file() else {}
    recs = {}
    for im in sorted(set(cams) & set(gts) & set(infos)):
        c = cams[im]
        recs[im] = {"im_id": im,
                    "camera": {"cam_K": c["cam_K"].reshape(-1).tolist(),
                               "depth_scale": c["depth_scale"],
                               "cam_R_w2c": c["cam_R_w2c"].reshape(-1).tolist(),
                               "cam_t_w2c": c["cam_t_w2c"].tolist()},
                    "gt": [{"obj_id": g["obj_id"], "cam_R_m2c": g["cam_R_m2c"].reshape(-1).tolist(),
                            "cam_t_m2c": g["cam_t_m2c"].tolist()} for g in gts[im]],
                    "gt_info": [{k: e[k] for k in ("bbox_obj", "bbox_visib", "px_count_all",
                                                   "px_count_valid", "px_count_visib",
                                                   "visib_fract")} for e in infos[im]],
                    "synth": syn.get(im, {})}
    return recs


def _write_scene_jsons(root: Path, split: str, scene_id: int, recs: dict[int, dict]) -> None:
    cams, gts, infos, syn = {}, {}, {}, {}
    for im in sorted(recs):
        r = recs[im]
        c = r["camera"]
        cams[im] = {"cam_K": np.reshape(c["cam_K"], (3, 3)), "depth_scale": c["depth_scale"],
                    "cam_R_w2c": np.reshape(c["cam_R_w2c"], (3, 3)),
                    "cam_t_w2c": np.asarray(c["cam_t_w2c"])}
        gts[im] = [{"obj_id": g["obj_id"], "cam_R_m2c": np.reshape(g["cam_R_m2c"], (3, 3)),
                    "cam_t_m2c": np.asarray(g["cam_t_m2c"])} for g in r["gt"]]
        infos[im] = r["gt_info"]
        syn[str(im)] = r.get("synth", {})
    bop.save_scene_camera(bop.scene_camera_path(root, split, scene_id), cams)
    bop.save_scene_gt(bop.scene_gt_path(root, split, scene_id), gts)
    bop.save_scene_gt_info(bop.scene_gt_info_path(root, split, scene_id), infos)
    bop.save_json(Path(bop.scene_dir(root, split, scene_id)) / "scene_synth.json", syn)


def _save_image_files(root: Path, split: str, scene_id: int, im_id: int, out: dict,
                      depth_scale: float) -> None:
    bop.save_image(bop.rgb_path(root, split, scene_id, im_id, ".png"), out["rgb"])
    bop.save_depth(bop.depth_path(root, split, scene_id, im_id), out["depth"], depth_scale)
    for gi in range(len(out["gt"])):
        bop.save_mask(bop.mask_path(root, split, scene_id, im_id, gi), out["mask"][gi])
        bop.save_mask(bop.mask_visib_path(root, split, scene_id, im_id, gi), out["visib"][gi])


def _test_targets(root: Path, recs_by_scene: dict[int, dict[int, dict]], min_visib: float) -> list:
    """BOP19 targets: lm scene -> its main target; lmo scene -> all instances with
    visib_fract >= min_visib, counted per object."""
    out = []
    for sid in sorted(recs_by_scene):
        for im in sorted(recs_by_scene[sid]):
            r = recs_by_scene[sid][im]
            counts: dict[int, int] = {}
            main = r.get("synth", {}).get("main_gt_idx", -1)
            for gi, (g, inf) in enumerate(zip(r["gt"], r["gt_info"])):
                if sid == TEST_SCENES["lm"] and gi != main:
                    continue
                if inf["visib_fract"] >= min_visib:
                    counts[g["obj_id"]] = counts.get(g["obj_id"], 0) + 1
            for oid in sorted(counts):
                out.append({"im_id": im, "inst_count": counts[oid], "obj_id": oid,
                            "scene_id": sid})
    return out


def write_contact_sheet(root: str | os.PathLike, split: str, n_images: int = 12,
                        tile_width: int = 320) -> Path | None:
    """``<root>/<split>_contact_sheet.png``: up to ``n_images`` images of the split (spread over
    its scenes) with the ``mask_visib`` contour of every instance in a per-object colour and its
    obj id. Returns the path (None if the split has no image)."""
    from mrpe_dr.viz import PALETTE, contact_sheet, draw_mask_contour, put_label, save_png

    root = Path(root)
    try:
        scenes = bop.list_scenes(root, split)
    except bop.BopError:
        return None
    picks: list[tuple[int, int, list]] = []
    per_scene = {}
    for sid in scenes:
        p = Path(bop.scene_gt_path(root, split, sid))
        if p.is_file():
            per_scene[sid] = bop.load_scene_gt(p)
    if not per_scene or n_images <= 0:
        return None
    k = 0
    while len(picks) < n_images and any(per_scene.values()):
        for sid in sorted(per_scene):
            ims = sorted(per_scene[sid])
            if k < len(ims) and len(picks) < n_images:
                picks.append((sid, ims[k], per_scene[sid][ims[k]]))
        k += 1
        if all(k >= len(v) for v in per_scene.values()):
            break
    tiles, labels = [], []
    for sid, im, gts in picks:
        img = bop.load_image(bop.rgb_path(root, split, sid, im))
        h = int(round(img.shape[0] * tile_width / img.shape[1]))
        tile = cv2.resize(img, (tile_width, h), interpolation=cv2.INTER_AREA)
        for gi, g in enumerate(gts):
            mp = bop.mask_visib_path(root, split, sid, im, gi)
            if not os.path.isfile(mp):
                continue
            m = cv2.resize(bop.load_mask(mp).astype(np.uint8), (tile_width, h),
                           interpolation=cv2.INTER_NEAREST) > 0
            col = PALETTE[g["obj_id"] % len(PALETTE)]
            draw_mask_contour(tile, m, col, 1)
            ys, xs = np.nonzero(m)
            if len(xs):
                put_label(tile, str(g["obj_id"]), (int(xs.mean()) - 4, int(ys.mean()) + 4),
                          tuple(int(c) for c in col), 0.35)
        tiles.append(tile)
        labels.append(f"scene {sid} im {im}")
    sheet = contact_sheet(tiles, cols=min(4, len(tiles)), labels=labels)
    return save_png(root / f"{split}_contact_sheet.png", sheet)


def _remove_stale_temps(folder: Path) -> int:
    """Delete the temporary files that an interrupted atomic write left in ``folder`` and its
    sub-folders: ``<name>.tmp<pid>`` of a process that is gone (:mod:`mrpe_dr.fsio`), and the
    ``.<name>.<x>.tmp`` of folders written before every write went through it; returns how
    many."""
    if not folder.is_dir():
        return 0
    n = remove_stale_tmp(folder, recursive=True)
    for dirpath, _, files in os.walk(folder):
        for f in files:
            if f.startswith(".") and f.endswith(".tmp"):
                try:
                    os.unlink(os.path.join(dirpath, f))
                    n += 1
                except OSError:
                    pass
    return n


def _Lock(root: Path):
    """``<out_dir>/.synth.lock``: one generator per output folder (:class:`mrpe_dr.runs.RunLock`;
    a lock left by a dead process is taken over)."""
    from mrpe_dr.runs import RunLock

    return RunLock(root, ".synth.lock", "synth", error=SynthError)


def _plan(cfg: SynthConfig) -> list[tuple[str, int, str, int]]:
    """(split, scene_id, mode, n_images) of every scene to generate."""
    plan = []
    if "train_pbr" in cfg.splits:
        n, per = cfg.train_pbr.num_images, cfg.train_pbr.images_per_scene
        for s in range(math.ceil(n / per)):
            plan.append(("train_pbr", s, "pbr", min(per, n - s * per)))
    if "test" in cfg.splits:
        if cfg.test.lm_images:
            plan.append(("test", TEST_SCENES["lm"], "lm", cfg.test.lm_images))
        if cfg.test.lmo_images:
            plan.append(("test", TEST_SCENES["lmo"], "lmo", cfg.test.lmo_images))
    return plan


def _check_existing(root: Path, cfg: SynthConfig) -> dict | None:
    p = root / "dataset_info.json"
    if not p.is_file():
        return None
    try:
        info = json.loads(p.read_text())
    except ValueError as e:
        raise SynthError(f"{p}: malformed JSON ({e}); delete it or choose another out_dir") from None
    old = info.get("fingerprint")
    new = _fingerprint(cfg)
    if old != json.loads(json.dumps(new)):
        diff = _diff_keys(old or {}, json.loads(json.dumps(new)))
        raise SynthError(f"{root} holds a dataset generated with another config (keys that differ: "
                         f"{', '.join(diff[:8]) or 'format'}); resume with the same config, or "
                         f"choose another out_dir (only {', '.join(_RESUMABLE_KEYS)} may change)")
    return info


def _write_dataset_info(root: Path, cfg: SynthConfig, objects: dict[int, SynthObject],
                        stats: dict) -> None:
    info = {
        "format_version": _FORMAT_VERSION,
        "generator": "mrpe_dr.synth.generate",
        "seed": cfg.seed,
        "per_image_seed": "numpy SeedSequence([seed, zlib.crc32(split), scene_id, im_id]); "
                          "scene_synth.json holds each image's seed",
        "objects_source": cfg.objects,
        "objects": {str(k): o.name for k, o in objects.items()},
        "test_scenes": {str(v): k for k, v in TEST_SCENES.items()},
        "distractor_ids_in_feature_renderer": DISTRACTOR_ID0,
        "bbox_obj": "amodal silhouette on a 3W x 3H canvas (bop_toolkit calc_gt_info), unclipped",
        "config": to_dict(cfg),
        "fingerprint": _fingerprint(cfg),
        "stats": stats,
    }
    bop.save_json(root / "dataset_info.json", info)


def generate(cfg: SynthConfig, progress: bool = True, stop_after: int | None = None,
             log: Callable[[str], None] = print) -> dict:
    """Generate (or resume) the dataset of ``cfg`` in ``cfg.out_dir``.

    Args:
        progress: show a tqdm bar.
        stop_after: render at most this many new images, then return (tests, demos).
        log: where messages go.
    Returns:
        dict(root, rendered (new images), skipped (already done), seconds (rendering loop),
        images_per_s, image_seconds (per new image, files included), complete (every planned
        image exists), contact_sheets, stats).
    """
    _check_source(cfg)  # before anything is created
    root = Path(cfg.out_dir)
    root.mkdir(parents=True, exist_ok=True)
    with _Lock(root):
        return _generate(cfg, progress, stop_after, log)


def _start_dataset(root: Path, cfg: SynthConfig) -> dict[int, SynthObject]:
    """Check an existing dataset's config, load the objects (writing the models folder unless it
    is there), write dataset_info.json (with the previous stats), the config and camera.json."""
    prev = _check_existing(root, cfg)
    models = Path(bop.models_dir(root))
    need_models = not (models / "models_info.json").is_file()
    objects = load_objects(cfg, root if need_models else None)
    stats = (prev or {}).get("stats", {})
    _write_dataset_info(root, cfg, objects, stats)
    save_resolved(cfg, root, "synth_config.yaml")
    bop.save_camera_json(bop.camera_path(root), cfg.camera.K(), cfg.camera.width,
                         cfg.camera.height, cfg.depth_scale)
    return objects


def _done_images(root: Path, plan: list) -> tuple[dict[tuple[str, int], dict[int, dict]], int]:
    """``({(split, scene_id): {im_id: record}}, images still to render)`` of ``plan``: records
    from each scene's progress log, else its JSONs; stale temporary files are removed first."""
    done: dict[tuple[str, int], dict[int, dict]] = {}
    todo_total = 0
    for split, sid, mode, n in plan:
        sdir = Path(bop.scene_dir(root, split, sid))
        _remove_stale_temps(sdir)
        recs = _read_progress(sdir / _PROGRESS)
        if not recs:
            recs = _records_from_jsons(root, split, sid)
        done[(split, sid)] = recs
        todo_total += sum(1 for im in range(n) if im not in recs)
    return done, todo_total


@dataclasses.dataclass
class _Tally:
    """The counts of one :func:`generate` call."""

    stop_after: int | None  # render at most this many new images
    rendered: int = 0
    skipped: int = 0
    image_seconds: list[float] = dataclasses.field(default_factory=list)

    def full(self) -> bool:
        """``stop_after`` new images are rendered."""
        return self.stop_after is not None and self.rendered >= self.stop_after


def _render_image(engine: _Engine, cfg: SynthConfig, root: Path, split: str, sid: int, mode: str,
                  im: int) -> dict:
    """Render image ``im`` of a scene and write its files; returns its progress record (as it
    reads back from the JSON log)."""
    seed = image_seed(cfg.seed, split, sid, im)
    out = engine.image(seed, mode, im)
    _save_image_files(root, split, sid, im, out, cfg.depth_scale)
    L = out["layout"]
    rec = {"im_id": im,
           "camera": {"cam_K": engine.K.reshape(-1).tolist(),
                      "depth_scale": cfg.depth_scale,
                      "cam_R_w2c": L.R_cw.reshape(-1).tolist(),
                      "cam_t_w2c": L.t_cw.tolist()},
           "gt": out["gt"], "gt_info": out["gt_info"], "synth": out["synth"]}
    return json.loads(json.dumps(rec, sort_keys=True))  # the same as read back


def _render_scene(engine: _Engine | None, cfg: SynthConfig, root: Path, scene: tuple,
                  recs: dict[int, dict], tally: _Tally, bar) -> None:
    """Render the missing images of ``scene`` = (split, scene_id, mode, n_images) until
    ``tally`` is full, appending each record to the progress log and ``recs``; the scene JSONs
    are rewritten every ``flush_every`` images and at the end."""
    split, sid, mode, n = scene
    sdir = Path(bop.scene_dir(root, split, sid))
    log_path = sdir / _PROGRESS
    since_flush = 0
    todo = [im for im in range(n) if im not in recs]
    tally.skipped += n - len(todo)
    for im in todo:
        if tally.full():
            break
        bar.set_description(f"{split} {sid:06d} ({mode})")
        t_im = time.time()
        rec = _render_image(engine, cfg, root, split, sid, mode, im)
        sdir.mkdir(parents=True, exist_ok=True)
        _append_progress(log_path, rec)
        recs[im] = rec
        tally.image_seconds.append(time.time() - t_im)
        tally.rendered += 1
        since_flush += 1
        bar.update(1)
        if since_flush >= cfg.flush_every:
            _write_scene_jsons(root, split, sid, recs)
            since_flush = 0
    if recs:
        _write_scene_jsons(root, split, sid, recs)


def _scene_stats(done: dict[tuple[str, int], dict[int, dict]]) -> dict:
    """Per scene ``'<split>/<scene_id>'``: images, instances, mean and histogram of visib_fract."""
    stats = {}
    for (split, sid), recs in sorted(done.items()):
        vf = [inf["visib_fract"] for r in recs.values() for inf in r["gt_info"]]
        stats[f"{split}/{sid:06d}"] = {
            "images": len(recs), "instances": len(vf),
            "visib_fract_mean": float(np.mean(vf)) if vf else None,
            "visib_fract_hist_0_1_by_0.1": np.histogram(vf, bins=10, range=(0, 1))[0].tolist()
            if vf else []}
    return stats


def _finish_dataset(root: Path, cfg: SynthConfig, objects, plan, done) -> tuple[dict, dict]:
    """Write the test targets, dataset_info.json with the stats and the contact sheets; returns
    ``(stats, {split: sheet path or None})``."""
    test_recs = {sid: recs for (split, sid), recs in done.items() if split == "test" and recs}
    if test_recs:
        bop.save_test_targets(bop.test_targets_path(root),
                              _test_targets(root, test_recs, cfg.test.min_target_visib))
    stats = _scene_stats(done)
    _write_dataset_info(root, cfg, objects, stats)
    sheets = {}
    if cfg.contact_sheet_images:
        for split in sorted({p[0] for p in plan}):
            sheets[split] = write_contact_sheet(root, split, cfg.contact_sheet_images)
    return stats, sheets


def _generate(cfg: SynthConfig, progress: bool, stop_after: int | None,
              log: Callable[[str], None]) -> dict:
    from tqdm import tqdm

    root = Path(cfg.out_dir)
    root.mkdir(parents=True, exist_ok=True)
    objects = _start_dataset(root, cfg)
    plan = _plan(cfg)
    done, todo_total = _done_images(root, plan)
    if stop_after is not None:
        todo_total = min(todo_total, stop_after)
    engine = _Engine(cfg, objects) if todo_total else None
    tally = _Tally(stop_after)
    t0 = time.time()
    bar = tqdm(total=todo_total, disable=not progress, unit="img", dynamic_ncols=True)
    try:
        for scene in plan:
            _render_scene(engine, cfg, root, scene, done[scene[:2]], tally, bar)
            if tally.full():
                break
    finally:
        bar.close()
        for (split, sid), recs in done.items():  # keep the JSONs in step with the log
            if recs:
                _write_scene_jsons(root, split, sid, recs)
    secs = time.time() - t0
    stats, sheets = _finish_dataset(root, cfg, objects, plan, done)
    rendered, skipped = tally.rendered, tally.skipped
    ips = rendered / secs if rendered and secs > 0 else 0.0
    complete = all(len(done[(s, i)]) >= n for s, i, _, n in plan)
    log(f"synth: {rendered} images rendered, {skipped} already done, {secs:.1f} s "
        f"({ips:.2f} images/s) -> {root}" + ("" if complete else " (incomplete: rerun to resume)"))
    return {"root": str(root), "rendered": rendered, "skipped": skipped, "seconds": secs,
            "images_per_s": ips, "image_seconds": tally.image_seconds, "complete": complete,
            "contact_sheets":
            {k: str(v) if v else None for k, v in sheets.items()}, "stats": stats}
