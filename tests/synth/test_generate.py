"""Synthetic BOP generator: a tiny dataset in a tmp dir, checked against an independent render of
its ground truth (FeatureRenderer at the GT poses read back with our BOP reader), analytic depth,
the RGB/mask alignment of the path tracer and the resume guarantee (identical files)."""

from __future__ import annotations

import filecmp
import json
import os
from pathlib import Path

import numpy as np
import pytest
import trimesh

import mrpe_dr  # noqa: F401  (select a usable libLLVM before Mitsuba / Dr.Jit)
from mrpe_dr.config import ConfigError, load_config
from mrpe_dr.data import bop
from mrpe_dr.synth import generate as G
from mrpe_dr.synth.engine import _Engine
from mrpe_dr.synth.layout import _random_rotation, _rot_z, look_at
from mrpe_dr.synth.objects import _prepare

W, H = 96, 72
TINY = str(Path(__file__).resolve().parents[2] / "configs" / "synth_tiny.yaml")


def _object_meshes() -> dict[int, trimesh.Trimesh]:
    """Four small objects of different shapes with vertex colours (metres)."""
    rng = np.random.default_rng(3)
    box = trimesh.creation.box((0.06, 0.04, 0.09))
    cyl = trimesh.creation.cylinder(radius=0.03, height=0.08, sections=32)
    ell = trimesh.creation.icosphere(subdivisions=3, radius=0.04)
    ell.apply_scale((1.4, 0.8, 0.6))
    cone = trimesh.creation.cone(radius=0.035, height=0.07, sections=32)
    cone.apply_translation((0.01, 0.0, -0.02))  # bbox centre off the origin
    out = {}
    for oid, m in zip((1, 2, 5, 7), (box, cyl, ell, cone)):
        m = trimesh.Trimesh(m.vertices, m.faces, process=False)
        col = rng.integers(40, 230, 3)
        vc = np.clip(col + 60 * (m.vertices / np.abs(m.vertices).max(0)), 0, 255).astype(np.uint8)
        m.visual.vertex_colors = np.c_[vc, np.full(len(vc), 255, np.uint8)]
        out[oid] = m
    return out


def write_models(d: Path) -> Path:
    """The four objects of :func:`_object_meshes` as a BOP models folder ``d``."""
    infos = {}
    for oid, m in _object_meshes().items():
        bop.write_ply(d / f"obj_{oid:06d}.ply", m.vertices, m.faces,
                      colors=np.asarray(m.visual.vertex_colors)[:, :3])
        infos[oid] = bop.compute_model_info(m.vertices)
    bop.save_models_info(d / "models_info.json", infos)
    return d


@pytest.fixture(scope="module")
def models_dir(tmp_path_factory) -> Path:
    return write_models(tmp_path_factory.mktemp("models"))


def _overrides(models_dir: Path, out: Path) -> list[str]:
    return [f"out_dir={out}", f"objects=models_dir:{models_dir}", f"camera.width={W}",
            f"camera.height={H}", "render.spp=2", "render.max_depth=2",
            "render.floor_texture_size=32", "render.env_texture_width=16",
            "train_pbr.num_images=4", "train_pbr.images_per_scene=3", "train_pbr.targets=[2,4]",
            "train_pbr.distractors=[1,2]", "test.lm_images=2", "test.lmo_images=2",
            "test.lm_others=[1,2]", "test.lmo_targets=[3,4]", "distractor_bank=3",
            "max_tries=4", "contact_sheet_images=4", "flush_every=2", "seed=7"]


@pytest.fixture(scope="module")
def dataset(models_dir, tmp_path_factory):
    out = tmp_path_factory.mktemp("synth") / "ds"
    cfg = load_config(G.SynthConfig, TINY, _overrides(models_dir, out))
    res = G.generate(cfg, progress=False, log=lambda s: None)
    assert res["complete"] and res["rendered"] == 8
    return out, cfg


@pytest.fixture(scope="module")
def feature_renderer(dataset):
    from mrpe_dr.render import FeatureRenderer

    root, _ = dataset
    infos = bop.load_models_info(bop.models_info_path(root))
    meshes = {}
    for oid in infos:
        ply = bop.load_model(root, oid)
        meshes[oid] = trimesh.Trimesh(ply["pts"], ply["faces"], process=False)
    return FeatureRenderer(meshes)


def _instances(root):
    return bop.load_split_index(root, "train_pbr") + bop.load_split_index(root, "test")


def _split_of(it) -> str:
    return "test" if "/test/" in it["rgb_path"].replace(os.sep, "/") else "train_pbr"


def test_layout_and_roundtrip(dataset):
    root, cfg = dataset
    K = cfg.camera.K()
    assert np.allclose(K, [[572.4114 * 0.15, 0, 325.2611 * 0.15],
                           [0, 573.57043 * 0.15, 242.04899 * 0.15], [0, 0, 1]])
    cam = bop.load_camera_json(bop.camera_path(root))
    assert np.allclose(cam["K"], K) and (cam["width"], cam["height"]) == (W, H)
    assert cam["depth_scale"] == 0.1
    assert bop.list_scenes(root, "train_pbr") == [0, 1]
    assert bop.list_scenes(root, "test") == [1, 2]
    items = _instances(root)
    assert items, "no instances"
    per_image = {}
    for it in items:
        per_image.setdefault((_split_of(it), it["scene_id"], it["im_id"]), []).append(it)
        assert np.allclose(it["K"], K) and it["depth_scale"] == 0.1
        assert np.allclose(it["R"] @ it["R"].T, np.eye(3), atol=1e-6)
        assert it["t"][2] > 0
        assert os.path.isfile(it["rgb_path"]) and os.path.isfile(it["depth_path"])
    assert len(per_image) == 8  # every image has at least one instance
    rgb = bop.load_image(items[0]["rgb_path"])
    assert rgb.shape == (H, W, 3) and rgb.dtype == np.uint8 and rgb.std() > 2
    cams = bop.load_scene_camera(bop.scene_camera_path(root, "train_pbr", 0))
    assert sorted(cams) == [0, 1, 2] and "cam_R_w2c" in cams[0]
    info = json.loads((root / "dataset_info.json").read_text())
    assert info["seed"] == 7 and set(info["objects"]) == {"1", "2", "5", "7"}
    assert info["config"]["objects"].startswith("models_dir:")
    syn = json.loads((Path(bop.scene_dir(root, "train_pbr", 1)) / "scene_synth.json").read_text())
    assert syn["0"]["seed"] == G.image_seed(7, "train_pbr", 1, 0)
    assert (root / "synth_config.yaml").is_file()
    for split in ("train_pbr", "test"):
        sheet = bop.load_image(root / f"{split}_contact_sheet.png")
        assert sheet.shape[0] > 50 and sheet.shape[1] > 50
    # models round trip: same ids and sizes as the source models
    src = bop.load_models_info(Path(cfg.objects.split(":", 1)[1]) / "models_info.json")
    dst = bop.load_models_info(bop.models_info_path(root))
    assert sorted(src) == sorted(dst)
    assert all(abs(src[k]["diameter"] - dst[k]["diameter"]) < 1e-3 for k in src)


def test_masks_reproduce_gt_poses(dataset, feature_renderer):
    """Every instance's object alone at its GT pose (from scene_gt.json) gives mask/ (IoU >=
    0.99); mask_visib is inside mask; the gt_info counts and boxes match the masks."""
    root, cfg = dataset
    K = cfg.camera.K()
    items = _instances(root)
    for it in items:
        out = feature_renderer.render([it["obj_id"]], it["R"][None], it["t"][None], K, H, W)
        ref = out["mask"][0, 0].numpy() > 0.5
        m = bop.load_mask(it["mask_path"])
        mv = bop.load_mask(it["mask_visib_path"])
        inter, union = (ref & m).sum(), (ref | m).sum()
        assert union > 0 and inter / union >= 0.99, (it["mask_path"], inter / union)
        assert not (mv & ~m).any(), it["mask_visib_path"]
        assert it["px_count_visib"] == int(mv.sum())
        assert it["px_count_all"] >= int(m.sum())
        touches = m[0].any() or m[-1].any() or m[:, 0].any() or m[:, -1].any()
        if not touches:
            assert it["px_count_all"] == int(m.sum())
            assert list(it["bbox_obj"]) == G.calc_2d_bbox(m)
        assert it["visib_fract"] == pytest.approx(it["px_count_visib"] / it["px_count_all"])
        assert list(it["bbox_visib"]) == G.calc_2d_bbox(mv)
        assert it["px_count_valid"] <= int(m.sum())


def test_visibility_matches_feature_renderer_occluders(dataset, feature_renderer):
    """Cross-check of two visibility computations: mask_visib (one ray cast of the full scene,
    targets + distractors + floor) lies inside the FeatureRenderer's modal mask with the other
    targets as occluders (fewer occluders can only show more)."""
    root, cfg = dataset
    K = cfg.camera.K()
    by_image = {}
    for it in _instances(root):
        by_image.setdefault((_split_of(it), it["scene_id"], it["im_id"]), []).append(it)
    checked = 0
    for insts in by_image.values():
        if len(insts) < 2:
            continue
        occ = [[(o["obj_id"], o["R"], o["t"]) for o in insts if o is not it] for it in insts]
        out = feature_renderer.render([i["obj_id"] for i in insts], np.stack([i["R"] for i in insts]),
                                      np.stack([i["t"] for i in insts]), K, H, W, occluders=occ)
        fr_vis = out["mask_visib"][:, 0].numpy() > 0.5
        for k, it in enumerate(insts):
            mv = bop.load_mask(it["mask_visib_path"])
            assert (mv & ~fr_vis[k]).sum() <= 2, it["mask_visib_path"]
            checked += 1
    assert checked > 0


def test_depth_is_camera_z_of_the_gt_surface(dataset, feature_renderer):
    """At mask_visib pixels the depth PNG holds the z of the object's surface at its GT pose
    (FeatureRenderer depth) within 1 mm."""
    root, cfg = dataset
    K = cfg.camera.K()
    n = 0
    for it in _instances(root):
        mv = bop.load_mask(it["mask_visib_path"])
        if not mv.any():
            continue
        depth = bop.load_depth(it["depth_path"], it["depth_scale"])
        out = feature_renderer.render([it["obj_id"]], it["R"][None], it["t"][None], K, H, W)
        ref = out["depth"][0, 0].numpy()
        assert (ref[mv] > 0).all()
        err = np.abs(depth[mv] - ref[mv])
        assert err.max() <= 1e-3, (it["depth_path"], err.max())
        n += int(mv.sum())
    assert n > 100


def _tiny_engine(models_dir, hide_env=False, width=W, height=H, spp=2, white=False,
                 two_tone=False):
    cfg = load_config(G.SynthConfig, None, [f"objects=models_dir:{models_dir}",
                                            f"camera.width={width}", f"camera.height={height}",
                                            f"render.spp={spp}", "render.max_depth=3",
                                            "render.floor_texture_size=32",
                                            "render.env_texture_width=16", "distractor_bank=2"])
    objs = G.load_objects(cfg)
    if white:
        objs = {k: _prepare(k, o.name, o.mesh, colors=np.full((len(o.mesh.vertices), 3), 0.8,
                                                              np.float32)) for k, o in objs.items()}
    if two_tone:  # red where object x > 0, blue elsewhere
        objs = {k: _prepare(k, o.name, o.mesh, colors=np.where(
            (np.asarray(o.mesh.vertices)[:, :1] > o.center[0]), [0.8, 0.05, 0.05],
            [0.05, 0.05, 0.8]).astype(np.float32)) for k, o in objs.items()}
    return _Engine(cfg, objs, hide_env=hide_env), cfg


def test_raycast_visibility_equals_feature_renderer_occluders(models_dir):
    """mask_visib from one ray cast of the full scene equals the FeatureRenderer's modal mask
    with all other targets, the distractors and the floor as occluders (sampled layouts)."""
    eng, cfg = _tiny_engine(models_dir)
    rng = np.random.default_rng(0)
    tot_mask = tot_vis = 0
    for mode in ("pbr", "lmo", "lm", "pbr", "lmo"):
        L = eng.sampler.sample(rng, mode, 1)
        assert L.targets
        mask, visib, depth = eng.evaluate(L)
        m2, v2 = eng.annot.masks_fr_occluded(L)
        assert (mask == m2).all()
        diff = (visib != v2).reshape(len(L.targets), -1).sum(1)
        assert diff.max() <= 2, (mode, diff)
        tot_mask, tot_vis = tot_mask + mask.sum(), tot_vis + visib.sum()
    assert 0 < tot_vis < 0.97 * tot_mask  # there was occlusion to check


def test_depth_of_the_floor_is_analytic_z(models_dir):
    """Mitsuba ray distance is converted to camera z: the floor plane z_w = 0 seen from a tilted
    camera has the analytic depth z = -C_z / (R^T K^-1 (u+.5, v+.5, 1))_z at every pixel."""
    eng, cfg = _tiny_engine(models_dir)
    R, t = look_at(np.array([0.3, -0.5, 0.4]), np.array([0.0, 0.05, 0.0]), 0.3)
    L = G.Layout("pbr", R, t, [], [], np.zeros(3))
    eng.mits.set_geometry(L)
    depth, hit = eng.mits.raycast()
    K = cfg.camera.K()
    v, u = np.mgrid[0:H, 0:W]
    d_cam = np.stack([u + 0.5, v + 0.5, np.ones_like(u, dtype=float)], -1) @ np.linalg.inv(K).T
    d_w = d_cam @ R  # R^T d
    C = -R.T @ t
    lam = -C[2] / d_w[..., 2]  # d_cam has z = 1: lam is the camera z
    on_floor = (lam > 0) & (np.abs((C[None, None, :2] + lam[..., None] * d_w[..., :2])).max(-1)
                            < 0.5 * cfg.render.floor_size - 1e-3)
    assert on_floor.sum() > 0.5 * H * W
    assert np.abs(depth[on_floor] - lam[on_floor]).max() < 1e-5
    assert (hit[on_floor] == eng.mits.shape_of["floor"]).all()
    # a distance image would differ by the factor |d_cam| > 1 off-centre
    assert np.abs(depth[on_floor] * np.linalg.norm(d_cam, axis=-1)[on_floor]
                  - lam[on_floor]).max() > 1e-3


def test_rgb_is_pixel_aligned_with_masks(models_dir):
    """A bright object on a black background (the environment lights it but is hidden): the
    thresholded path-traced silhouette matches the FeatureRenderer mask (IoU >= 0.97, centroids
    within 0.1 px), so RGB and masks share the half-pixel convention."""
    w, h = 160, 120
    eng, cfg = _tiny_engine(models_dir, hide_env=True, width=w, height=h, spp=64, white=True)
    obj = eng.objects[5]  # the ellipsoid
    Rw = _rot_z(0.4) @ _random_rotation(np.random.default_rng(1))
    p = G.Placed(5, Rw, np.array([0.01, -0.005, 0.0]), Rw @ obj.center, obj.radius)
    p.roughness, p.specular = 1.0, 0.0
    R, t = look_at(np.array([0.0, -0.25, 0.12]), np.array([0.01, -0.005, 0.0]), 0.2)
    L = G.Layout("pbr", R, t, [p], [], np.zeros(3), use_floor=False)
    L.floor_tex = np.full((32, 32, 3), 0.5, np.float32)
    L.env_tex = np.ones((8, 16, 3), np.float32)
    L.env_scale, L.lights = 1.0, []
    eng.mits.set_layout(L)
    lin = eng.mits.render_linear(seed=3)
    lum = lin @ np.array([0.2126, 0.7152, 0.0722], np.float32)
    mask = eng.annot.amodal(L)[0]
    assert 500 < mask.sum() < 0.5 * w * h
    inside = lum[mask]
    thr = 0.5 * np.median(inside)  # half of a full pixel's radiance = half coverage
    sil = lum > thr
    iou = (sil & mask).sum() / (sil | mask).sum()
    assert iou >= 0.97, iou
    ys, xs = np.nonzero(mask)
    ys2, xs2 = np.nonzero(sil)
    dx, dy = xs.mean() - xs2.mean(), ys.mean() - ys2.mean()
    assert abs(dx) < 0.1 and abs(dy) < 0.1, (dx, dy, iou)
    # the check is sensitive: the mask shifted by one pixel scores clearly lower
    shifted = np.roll(mask, 1, axis=1)
    assert (sil & shifted).sum() / (sil | shifted).sum() < iou - 0.03


def test_rgb_shows_the_vertex_colours_where_they_are(models_dir):
    """Vertex colours land on the right surface points: an object red on its +x half and blue on
    its -x half, lit by a white environment; the FeatureRenderer's object coordinates say which
    half each pixel sees."""
    w, h = 160, 120
    eng, cfg = _tiny_engine(models_dir, hide_env=True, width=w, height=h, spp=16, two_tone=True)
    rng = np.random.default_rng(5)
    checked = 0
    for oid in (1, 5):
        obj = eng.objects[oid]
        Rw = _random_rotation(rng)
        p = G.Placed(oid, Rw, np.zeros(3), Rw @ obj.center, obj.radius)
        p.roughness, p.specular = 1.0, 0.0
        R, t = look_at(np.array([0.05, -0.28, 0.1]), Rw @ obj.center, 0.0)
        L = G.Layout("pbr", R, t, [p], [], np.zeros(3), use_floor=False)
        L.floor_tex = np.full((32, 32, 3), 0.5, np.float32)
        L.env_tex = np.ones((8, 16, 3), np.float32)
        L.env_scale, L.lights = 1.0, []
        eng.mits.set_layout(L)
        lin = eng.mits.render_linear(seed=1)
        Rc, tc = L.target_pose(0)
        out = eng.annot.fr.render([oid], Rc[None], tc[None], eng.K, h, w)
        x = out["coords"][0, 0].numpy()
        m = out["mask"][0, 0].numpy() > 0.5
        inner = m & (np.abs(x) > 0.25)
        inner &= np.roll(m, 1, 0) & np.roll(m, -1, 0) & np.roll(m, 1, 1) & np.roll(m, -1, 1)
        red = lin[..., 0] > lin[..., 2]
        for sel, want in ((inner & (x > 0), True), (inner & (x < 0), False)):
            if sel.sum() > 20:
                assert (red[sel] == want).mean() > 0.95, (oid, want, (red[sel] == want).mean())
                checked += 1
    assert checked >= 3


def test_lm_and_lmo_modes(dataset):
    root, cfg = dataset
    targets = bop.load_test_targets(bop.test_targets_path(root))
    assert targets and all(t["scene_id"] in (1, 2) for t in targets)
    infos = {sid: bop.load_scene_gt_info(bop.scene_gt_info_path(root, "test", sid)) for sid in (1, 2)}
    gts = {sid: bop.load_scene_gt(bop.scene_gt_path(root, "test", sid)) for sid in (1, 2)}
    syn = json.loads((Path(bop.scene_dir(root, "test", 1)) / "scene_synth.json").read_text())
    for im, inf in infos[1].items():  # lm: the main target is whole and barely occluded
        main = syn[str(im)]["main_gt_idx"]
        assert inf[main]["visib_fract"] >= cfg.test.lm_min_visib
        lm_t = [t for t in targets if t["scene_id"] == 1 and t["im_id"] == im]
        assert lm_t == [{"scene_id": 1, "im_id": im, "obj_id": gts[1][im][main]["obj_id"],
                         "inst_count": 1}]
        # the lm main objects cycle through the objects
        assert gts[1][im][main]["obj_id"] == sorted((1, 2, 5, 7))[im % 4]
    for im, inf in infos[2].items():  # lmo: targets are the instances with visib >= 0.1
        want = {}
        for g, e in zip(gts[2][im], inf):
            if e["visib_fract"] >= 0.1:
                want[g["obj_id"]] = want.get(g["obj_id"], 0) + 1
        got = {t["obj_id"]: t["inst_count"] for t in targets if t["scene_id"] == 2 and t["im_id"] == im}
        assert got == want and got


def _tree(root: Path) -> dict[str, Path]:
    return {str(p.relative_to(root)): p for p in root.rglob("*")
            if p.is_file() and p.name != ".synth_progress.jsonl"}


def test_resume_gives_identical_files(dataset, models_dir, tmp_path):
    """Interrupt after 3 images (plus a torn log line and a stray half-written file), rerun to
    the full count: every file equals the uninterrupted run's."""
    ref_root, _ = dataset
    out = tmp_path / "ds"
    cfg = load_config(G.SynthConfig, TINY, _overrides(models_dir, out))
    r1 = G.generate(cfg, progress=False, stop_after=3, log=lambda s: None)
    assert r1["rendered"] == 3 and not r1["complete"]
    scene1 = Path(bop.scene_dir(out, "train_pbr", 1))
    assert not scene1.exists() or not (scene1 / "rgb").exists()
    s0 = Path(bop.scene_dir(out, "train_pbr", 0))
    # a crash while image 0 of scene 1 was being written: a stray file and a torn log line
    (scene1 / "rgb").mkdir(parents=True)
    (scene1 / "rgb" / "000000.png").write_bytes(b"\x89PNG\r\n garbage")
    with open(scene1 / ".synth_progress.jsonl", "wb") as f:
        f.write(b'{"im_id": 0, "camera": {"cam_K": [1, 2')
    # the scene json of scene 0 stays in step with its log
    assert sorted(bop.load_scene_gt(bop.scene_gt_path(out, "train_pbr", 0))) == [0, 1, 2]
    r2 = G.generate(cfg, progress=False, log=lambda s: None)
    assert r2["complete"] and r2["rendered"] == 5 and r2["skipped"] == 3
    a, b = _tree(ref_root), _tree(out)
    assert sorted(a) == sorted(b)
    with_out_dir = {"dataset_info.json", "synth_config.yaml"}  # they record out_dir
    diff = [k for k in a if k not in with_out_dir and not filecmp.cmp(a[k], b[k], shallow=False)]
    assert not diff, diff
    ia, ib = (json.loads((r / "dataset_info.json").read_text()) for r in (ref_root, out))
    assert ia["config"].pop("out_dir") != ib["config"].pop("out_dir")
    assert ia == ib
    # nothing left to do on a third run, even without the progress log of scene 0 (its records
    # come back from the scene JSONs); stray temporary files of atomic writes are removed
    before = bop.load_scene_gt(bop.scene_gt_path(out, "train_pbr", 0))
    (s0 / ".synth_progress.jsonl").unlink()
    stray = s0 / "mask" / ".000000_000000.png.x1y2.tmp"  # the naming of older versions
    stray.write_bytes(b"half")
    stray_dead = s0 / "rgb" / "000000.png.tmp999999"  # mrpe_dr.fsio's, of a pid that is gone
    stray_dead.write_bytes(b"half")
    stray_live = s0 / "rgb" / f"000000.png.tmp{os.getpid()}"  # a writer that is still alive
    stray_live.write_bytes(b"half")
    r3 = G.generate(cfg, progress=False, log=lambda s: None)
    assert r3["rendered"] == 0 and r3["skipped"] == 8
    assert not stray.exists() and not stray_dead.exists()
    assert stray_live.exists()
    stray_live.unlink()
    after = bop.load_scene_gt(bop.scene_gt_path(out, "train_pbr", 0))
    assert sorted(after) == sorted(before)
    for im in before:
        for g0, g1 in zip(before[im], after[im]):
            assert g0["obj_id"] == g1["obj_id"] and np.allclose(g0["cam_t_m2c"], g1["cam_t_m2c"])
    # a live lock (another generator on the same folder) is refused
    (out / ".synth.lock").write_text(str(os.getppid()))
    with pytest.raises(G.SynthError, match="in use by synth process"):
        G.generate(cfg, progress=False, log=lambda s: None)
    (out / ".synth.lock").unlink()


def test_rerun_with_another_config_is_refused(dataset):
    root, cfg = dataset
    import dataclasses

    other = dataclasses.replace(cfg, seed=8)
    with pytest.raises(G.SynthError, match="seed"):
        G.generate(other, progress=False, log=lambda s: None)


def test_config_errors(tmp_path):
    with pytest.raises(ConfigError, match="objects"):
        load_config(G.SynthConfig, None, ["objects=nonsense"])
    with pytest.raises(ConfigError, match="depth_scale"):
        load_config(G.SynthConfig, None, ["depth_scale=0.5"])
    with pytest.raises(ConfigError, match="train_pbr.targets"):
        load_config(G.SynthConfig, None, ["train_pbr.targets=[5,2]"])
    with pytest.raises(ConfigError, match="splits"):
        load_config(G.SynthConfig, None, ["splits=[val]"])
    cfg = load_config(G.SynthConfig, None, [f"objects=models_dir:{tmp_path / 'none'}",
                                            f"out_dir={tmp_path / 'o'}"])
    with pytest.raises(G.SynthError, match="models_info.json"):
        G.generate(cfg, progress=False, log=lambda s: None)
    assert not (tmp_path / "o").exists()  # nothing created for a bad source


def test_cli_help(capsys):
    from mrpe_dr.synth.__main__ import main

    with pytest.raises(SystemExit) as e:
        main(["--help"])
    assert e.value.code == 0
    txt = capsys.readouterr().out
    assert "resumable" in txt and "render.spp" in txt and "train_pbr.num_images" in txt


def test_image_seed_is_stable():
    assert G.image_seed(0, "train_pbr", 0, 5) == G.image_seed(0, "train_pbr", 0, 5)
    seeds = {G.image_seed(0, s, sc, im) for s in ("train_pbr", "test") for sc in (0, 1)
             for im in range(20)}
    assert len(seeds) == 80
    # the documented formula (resuming a dataset relies on it)
    import zlib

    a, b = np.random.SeedSequence([0, zlib.crc32(b"test"), 1, 2]).generate_state(2, np.uint32)
    assert G.image_seed(0, "test", 1, 2) == (int(a) << 32) | int(b)
