"""Offline references end to end on a tiny rendered BOP dataset."""

import json
import os
from pathlib import Path

import mrpe_dr  # noqa: F401
import cv2
import numpy as np
import pytest
import torch

from mrpe_dr import fsio
from mrpe_dr.data import bop
from mrpe_dr.geometry.camera import crop_box_from_bbox, crop_image, crop_intrinsics, project_points
from mrpe_dr.refs import render_refs as rr
from mrpe_dr.refs.fps import fps_rotations
from mrpe_dr.refs.render_refs import RefsConfig, RefsError, build_references, load_refs

CONFIG = Path(__file__).resolve().parents[2] / "configs" / "refs.yaml"


def _npz(out, oid):
    with np.load(rr.refs_npz_path(out, oid)) as z:
        return {k: z[k] for k in z.files}


def _index_of(root, oid):
    return [s for s in bop.load_split_index(root, "train_pbr") if s["obj_id"] == oid]


def test_files_arrays_and_selection(tiny_dataset, built_refs):
    out = built_refs["out"]
    assert built_refs["summary"]["rendered"] == [1, 2]
    meta = json.loads((out / "refs.json").read_text())
    assert meta["N"] == 5 and meta["M"] == 4 and meta["split"] == "train_pbr"
    assert meta["dataset"] == os.path.abspath(tiny_dataset["root"])
    assert meta["config"]["min_visib_fract"] == 0.75 and (out / "config.yaml").is_file()
    for oid in (1, 2):
        e = meta["objects"][str(oid)]
        roles = [r["role"] for r in e["inputs"]]
        assert roles.count("rgb") == 4 and "model" in roles
        assert all(len(r["sha256"]) == 64 and r["mtime"] > 0 for r in e["inputs"])
        z = _npz(out, oid)
        M, S = 4, 64
        shapes = {"R": (M, 3, 3), "t": (M, 3), "K": (M, 3, 3), "image": (M, 3, S, S),
                  "coords": (M, 3, S, S), "mask_modal": (M, 1, S, S), "mask_amodal": (M, 1, S, S),
                  "source": (M, 3)}
        for k, shp in shapes.items():
            assert z[k].shape == shp, k
        assert z["image"].dtype == np.float32 and 0 <= z["image"].min() and z["image"].max() <= 1
        assert z["mask_amodal"].dtype == np.bool_ and z["mask_amodal"].any((1, 2, 3)).all()
        assert str(z["fingerprint"]) == e["fingerprint"]
        assert rr.contact_sheet_path(out, oid).is_file()
        sheet = cv2.imread(str(rr.contact_sheet_path(out, oid)))
        assert sheet.shape[0] > 4 * 128 and sheet.shape[1] >= 5 * 128
    # object 1: images 9, 10 are occluded (visib < 0.75) and 11 sticks out of the image
    src1 = _npz(out, 1)["source"]
    assert set(src1[:, 1]) <= set(range(9))
    # the selection is FPS over the eligible samples, starting at the first most visible one
    for oid, excluded in ((1, {9, 10, 11}), (2, set())):
        samples = [s for s in _index_of(tiny_dataset["root"], oid) if s["im_id"] not in excluded]
        vis = np.array([s["visib_fract"] for s in samples])
        start = int(np.argmax(vis))
        idx = fps_rotations(np.stack([s["R"] for s in samples]), 4, start)
        want = [[0, samples[i]["im_id"], samples[i]["gt_idx"]] for i in idx]
        assert _npz(out, oid)["source"].tolist() == want
        z = _npz(out, oid)
        np.testing.assert_allclose(z["R"], np.stack([samples[i]["R"] for i in idx]), atol=1e-6)
        np.testing.assert_allclose(z["t"], np.stack([samples[i]["t"] for i in idx]), atol=1e-7)


def test_coords_reproject_onto_their_pixels(built_refs):
    for oid in (1, 2):
        z = _npz(built_refs["out"], oid)
        c, s = z["norm_center"], float(z["norm_scale"])
        for r in range(4):
            vv, uu = np.nonzero(z["mask_amodal"][r, 0])
            p = z["coords"][r][:, vv, uu].T.astype(np.float64) * s + c
            uv = project_points(torch.from_numpy(p), torch.from_numpy(z["K"][r].astype(np.float64)),
                                torch.from_numpy(z["R"][r].astype(np.float64)),
                                torch.from_numpy(z["t"][r].astype(np.float64))).numpy()
            err = np.abs(uv - np.stack([uu + 0.5, vv + 0.5], 1))
            assert err.max() < 0.02, (oid, r, err.max())
            assert (z["coords"][r][:, ~z["mask_amodal"][r, 0]] == 0).all()


def test_masks_image_and_K_match_a_fresh_render(tiny_dataset, built_refs):
    import trimesh

    from mrpe_dr.render import FeatureRenderer

    root = tiny_dataset["root"]
    for oid in (1, 2):
        z = _npz(built_refs["out"], oid)
        d = bop.load_model(root, oid)
        ren = FeatureRenderer({oid: trimesh.Trimesh(d["pts"], d["faces"], process=False)})
        o = ren.render(torch.full((4,), oid), torch.from_numpy(z["R"]).double(),
                       torch.from_numpy(z["t"]).double(), torch.from_numpy(z["K"]).double(), 64, 64)
        amodal = o["mask"].numpy() > 0.5
        assert (amodal == z["mask_amodal"]).all()
        np.testing.assert_allclose(o["coords"].numpy(), z["coords"], atol=1e-6)
        for r, (sid, im, gi) in enumerate(z["source"]):
            s = next(x for x in _index_of(root, oid) if x["im_id"] == im and x["gt_idx"] == gi)
            box = crop_box_from_bbox(np.asarray(s["bbox_obj"], np.float64), 1.5)
            np.testing.assert_allclose(z["K"][r], crop_intrinsics(s["K"], box, 64), rtol=1e-6)
            mv = crop_image(bop.load_mask(s["mask_visib_path"]), box, 64, cv2.INTER_NEAREST)
            assert (z["mask_modal"][r, 0] == (mv & amodal[r, 0])).all()
            # the dataset's rgb is (coords + 1) / 2 on visible pixels: the crop must agree with
            # the render away from the silhouette (bilinear + area resampling of a smooth field;
            # a half-pixel shift of the crop would give a median error of ~0.015), except at the
            # few pixels along the object's inner depth edges
            inner = cv2.erode(z["mask_modal"][r, 0].astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
            assert inner.sum() > 50
            diff = np.abs(z["image"][r][:, inner] - 0.5 * (z["coords"][r][:, inner] + 1)).max(0)
            assert np.median(diff) < 0.004 and (diff > 0.05).mean() < 0.1, (oid, r)


def test_rerun_skips_up_to_date_objects_and_redoes_changed_ones(dataset_copy, tmp_path):
    out = tmp_path / "out"
    cfg = RefsConfig(dataset=str(dataset_copy), out=str(out), progress=False)
    assert build_references(cfg)["rendered"] == [1, 2]
    m1 = {o: rr.refs_npz_path(out, o).stat().st_mtime_ns for o in (1, 2)}
    s = build_references(cfg)
    assert s["rendered"] == [] and s["skipped"] == [1, 2]
    assert {o: rr.refs_npz_path(out, o).stat().st_mtime_ns for o in (1, 2)} == m1
    # change an input of one of object 2's references (its modal mask): only object 2 is redone
    _, im, gi = _npz(out, 2)["source"][1]
    p = bop.mask_visib_path(dataset_copy, "train_pbr", 0, im, gi)
    m = bop.load_mask(p)
    m[:, : m.shape[1] // 2 + 20] = False
    bop.save_mask(p, m)
    s = build_references(cfg)
    assert s["rendered"] == [2] and s["skipped"] == [1]
    assert rr.refs_npz_path(out, 1).stat().st_mtime_ns == m1[1]
    # a changed annotation of an object (here a pose of object 1 that is not a reference) too
    gt_path = bop.scene_gt_path(dataset_copy, "train_pbr", 0)
    gts = bop.load_scene_gt(gt_path)
    gts[11][0]["cam_t_m2c"] = gts[11][0]["cam_t_m2c"] + np.array([0.001, 0, 0])
    bop.save_scene_gt(gt_path, gts)
    assert build_references(cfg)["rendered"] == [1]
    # a config change that alters the result redoes everything; one that does not, nothing
    cfg3 = RefsConfig(dataset=str(dataset_copy), out=str(out), progress=False, num_refs=3)
    assert build_references(cfg3)["rendered"] == [1, 2]
    assert json.loads((out / "refs.json").read_text())["M"] == 3
    assert load_refs(out)[1]["R"].shape == (3, 3, 3)
    cfg3b = RefsConfig(dataset=str(dataset_copy), out=str(out), progress=False, num_refs=3,
                       variant="llvm_ad_rgb", force=False, contact_sheet=True)
    assert build_references(cfg3b)["skipped"] == [1, 2]
    assert build_references(RefsConfig(dataset=str(dataset_copy), out=str(out), progress=False,
                                       num_refs=3, force=True))["rendered"] == [1, 2]


def test_interrupted_run_leaves_complete_files_only(tiny_dataset, tmp_path, monkeypatch):
    out = tmp_path / "out"
    cfg = RefsConfig(dataset=str(tiny_dataset["root"]), out=str(out), progress=False)
    real = fsio.atomic_write_bytes  # every file of the references is written through it
    calls = {"n": 0}

    def dying_write(path, data):
        # the npz of object 2 dies half-way: half the bytes reach the temporary file
        if path.name == "obj_000002.npz":
            tmp = fsio.tmp_path_for(path)
            tmp.write_bytes(data[: len(data) // 2])
            tmp.rename(path.with_name(path.name + ".tmp999999"))  # as left by a killed pid
            raise KeyboardInterrupt
        calls["n"] += 1
        return real(path, data)

    monkeypatch.setattr(fsio, "atomic_write_bytes", dying_write)
    with pytest.raises(KeyboardInterrupt):
        build_references(cfg)
    monkeypatch.setattr(fsio, "atomic_write_bytes", real)
    assert calls["n"] > 0
    assert rr.refs_npz_path(out, 1).is_file() and not rr.refs_npz_path(out, 2).exists()
    meta = json.loads((out / "refs.json").read_text())
    assert list(meta["objects"]) == ["1"]
    assert list(load_refs(out)) == [1]
    s = build_references(cfg)
    assert s["rendered"] == [2] and s["skipped"] == [1]
    assert not [p for p in (out / "refs").iterdir() if ".tmp" in p.name]


def test_too_few_visible_samples_is_a_clear_error(tiny_dataset, tmp_path):
    out = tmp_path / "out"
    cfg = RefsConfig(dataset=str(tiny_dataset["root"]), out=str(out), progress=False, num_refs=10)
    with pytest.raises(RefsError) as e:
        build_references(cfg)
    msg = str(e.value)
    for part in ("object 1", "'train_pbr'", "only 9 samples", "visib_fract >= 0.75", "num_refs=10"):
        assert part in msg, (part, msg)
    assert not out.exists()  # selection fails before anything is written
    cfg = RefsConfig(dataset=str(tiny_dataset["root"]), out=str(out), progress=False,
                     min_visib_fract=1.0, num_refs=2, obj_ids=[1], require_inside=False)
    assert build_references(cfg)["rendered"] == [1]  # 10 samples at 1.0 incl. the cut one
    with pytest.raises(RefsError, match="object 7: no samples"):
        build_references(RefsConfig(dataset=str(tiny_dataset["root"]), out=str(out), obj_ids=[7]))


def test_load_refs_feeds_the_reference_bank(built_refs, tmp_path):
    refs = load_refs(built_refs["out"])
    assert sorted(refs) == [1, 2]
    r = refs[1]
    assert r["image"].dtype == torch.float32 and r["source"].dtype == torch.int64
    assert torch.equal(r["mask"], r["mask_amodal"]) and torch.equal(r["mask_visib"], r["mask_modal"])
    assert list(load_refs(built_refs["out"], [2])) == [2]
    with pytest.raises(RefsError, match="object 5 has no references"):
        load_refs(built_refs["out"], [5])
    with pytest.raises(RefsError, match="refs.json does not exist"):
        load_refs(tmp_path)
    try:
        from mrpe_dr.model.bank import ReferenceBank
    except ImportError:  # pragma: no cover - the model package is optional here
        pytest.skip("mrpe_dr.model not importable")
    bank = ReferenceBank.from_objects(refs)
    F = bank.features(torch.tensor([1, 0]), "pe", 5)
    assert F.shape == (2, 4, 6 * 5 + 5, 64, 64)


def test_mesh_less_carves_without_the_mesh(tiny_dataset, dataset_copy, tmp_path):
    import shutil

    from mrpe_dr.refs.carve import chamfer_distance

    for p in (dataset_copy / "models").glob("*.ply"):  # the mesh-less setting reads no model file
        p.unlink()
    out = tmp_path / "ml"
    cfg = RefsConfig(dataset=str(dataset_copy), out=str(out), progress=False, mesh_less=True,
                     num_refs=8, carve_resolution=48, carve_mask_size=192, obj_ids=[2])
    assert cfg.carve_bounds == "models_info"
    assert build_references(cfg)["rendered"] == [2]
    meta = json.loads((out / "refs.json").read_text())
    roles = [r["role"] for r in meta["objects"]["2"]["inputs"]]
    assert meta["mesh_less"] and "model" not in roles and roles.count("mask") == 8
    carved = rr.load_carved_meshes(out)[2]
    truth = tiny_dataset["meshes"][2]
    a2b, b2a = chamfer_distance(carved, truth, 3000, n_dense=40000)
    assert 0.5 * (a2b + b2a) < 2e-3  # mm-level on 25-px objects (measured 0.9 mm)
    # the carving box is the models_info bbox + 5 %
    lo, hi = truth.bounds
    assert np.allclose(meta["objects"]["2"]["carve_bounds_m"], [lo - 0.05 * (hi - lo), hi + 0.05 * (hi - lo)],
                       atol=1e-6)
    z = _npz(out, 2)
    for r, (_, im, gi) in enumerate(z["source"]):
        s = next(x for x in _index_of(tiny_dataset["root"], 2) if x["im_id"] == im and x["gt_idx"] == gi)
        box = crop_box_from_bbox(np.asarray(s["bbox_obj"], np.float64), 1.5)
        full = crop_image(bop.load_mask(s["mask_path"]), box, 64, cv2.INTER_NEAREST)
        am = z["mask_amodal"][r, 0]
        assert (full & am).sum() / (full | am).sum() > 0.9
    assert build_references(cfg)["skipped"] == [2]
    # a carved surface that does not match refs.json is refused, and redone by a rerun
    ply = rr.carved_mesh_path(out, 2)
    ply.write_bytes(ply.read_bytes()[:-12] + bytes(12))
    with pytest.raises(RefsError, match="hash differs"):
        rr.load_carved_meshes(out)
    assert build_references(cfg)["rendered"] == [2]
    assert len(rr.load_carved_meshes(out)[2].faces) == len(carved.faces)
    # strictly model-free bounds: no models folder at all
    shutil.rmtree(dataset_copy / "models")
    cfg2 = RefsConfig(dataset=str(dataset_copy), out=str(tmp_path / "ml2"), progress=False,
                      mesh_less=True, num_refs=8, carve_resolution=40, carve_mask_size=128,
                      obj_ids=[2], carve_bounds="masks", contact_sheet=False)
    assert build_references(cfg2)["rendered"] == [2]
    carved2 = rr.load_carved_meshes(cfg2.out)[2]
    assert np.mean(chamfer_distance(carved2, truth, 3000, n_dense=40000)) < 3e-3


def test_cli_runs_and_reports_errors(tiny_dataset, tmp_path, capsys):
    from mrpe_dr.refs.__main__ import main

    out = tmp_path / "cli"
    args = ["--config", str(CONFIG), f"dataset={tiny_dataset['root']}", f"out={out}",
            "progress=false", "obj_ids=[2]"]
    assert main(args) == 0
    assert "rendered 1 object(s) [2]" in capsys.readouterr().out
    assert main(args) == 0
    assert "up to date 1 [2]" in capsys.readouterr().out
    assert main(args[:-1] + ["num_refs=50"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: object 1: split 'train_pbr'") and "num_refs=50" in err
    assert main(["--config", str(CONFIG), "nmu_refs=3"]) == 2
    assert "unknown key 'nmu_refs'" in capsys.readouterr().err
    assert main(["--config", str(CONFIG), "dataset=/nonexistent/ds"]) == 2
    assert "does not exist" in capsys.readouterr().err


def test_modal_mask_is_cut_to_the_rendered_silhouette(dataset_copy, tmp_path):
    # a dataset modal mask that spills over the silhouette (e.g. a loose annotation) is clipped
    for s in _index_of(dataset_copy, 2):
        m = bop.load_mask(s["mask_visib_path"])
        bop.save_mask(s["mask_visib_path"], cv2.dilate(m.astype(np.uint8), np.ones((7, 7), np.uint8)) > 0)
    out = tmp_path / "out"
    build_references(RefsConfig(dataset=str(dataset_copy), out=str(out), progress=False, obj_ids=[2]))
    z = _npz(out, 2)
    assert not (z["mask_modal"] & ~z["mask_amodal"]).any()
    assert (z["mask_modal"] == z["mask_amodal"]).all()  # object 2 is never occluded


def test_image_size_from_png_and_jpeg_headers(tmp_path):
    im = (np.random.default_rng(0).random((37, 53, 3)) * 255).astype(np.uint8)
    for ext in (".png", ".jpg"):
        p = tmp_path / f"a{ext}"
        bop.save_image(p, im)
        assert rr.image_size(p) == (53, 37)
    with pytest.raises(bop.BopError):
        rr.image_size(tmp_path / "missing.png")
