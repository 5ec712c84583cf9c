"""Evaluation: results-mode scoring of the ground truth, malformed rows, model mode end to end
(untrained tiny MRPE on the tiny dataset of ``eval_testlib``), resume, detections, the PnP
baseline, the one-forward-per-image pipeline."""

from __future__ import annotations

import json
import math
from collections import Counter
from pathlib import Path

import mrpe_dr  # noqa: F401

import numpy as np
import pytest
import torch

from eval_testlib import K, N_TARGETS, TEST_LAYOUT, gt_rows, make_checkpoint
from mrpe_dr import eval as ev
from mrpe_dr.eval.data import _cameras, _render_depth_fn
from mrpe_dr.checkpoint import CheckpointError
from mrpe_dr.data import bop
from mrpe_dr.geometry.camera import crop_box_from_bbox, crop_intrinsics
from mrpe_dr.geometry.encoding import positional_encoding_image
from mrpe_dr.infer.estimator import PoseEstimator, solve_pnp

ADD_KEYS = ("add_s_0.02d", "add_s_0.05d", "add_s_0.1d", "add_s_auc")


def run_main(*args) -> int:
    return ev.main([str(a) for a in args])


def metrics_of(out) -> dict:
    return json.loads((Path(out) / "metrics.json").read_text())


def rows_by_image(path):
    rows, errors = bop.load_results_csv(path)
    assert errors == []
    by = {}
    for r in rows:
        by.setdefault((r["scene_id"], r["im_id"]), []).append(r)
    return rows, by


def rot_err_deg(R1, R2):
    c = (np.trace(np.asarray(R1).T @ np.asarray(R2)) - 1) / 2
    return float(np.degrees(np.arccos(np.clip(c, -1, 1))))


# ---------------------------------------------------------------------------------------------
# results mode
# ---------------------------------------------------------------------------------------------

def test_gt_as_results_scores_perfectly_and_writes_everything(tiny_ds, tmp_path):
    root = tiny_ds["root"]
    csv = tmp_path / "gt.csv"
    bop.save_results_csv(csv, gt_rows(root, time_per_image=0.25))
    out = tmp_path / "out"
    assert run_main("--dataset", root, "--split", "test", "--results", csv, "--out", out,
                    "n_overlays=3") == 0
    m = metrics_of(out)
    # VSD is on by default and the split has depth (depth_scale 0.1): every AR is 1
    for k in ("ar", "ar_vsd", "ar_mssd", "ar_mspd") + ADD_KEYS:
        assert m[k] == pytest.approx(1.0), k
    assert m["num_targets"] == N_TARGETS and m["num_estimates"] == N_TARGETS
    assert set(m["per_object"]) == {"1", "2"}
    for po in m["per_object"].values():
        assert po["ar"] == pytest.approx(1.0) and po["add_s_0.1d"] == pytest.approx(1.0)
        assert po["ar_vsd"] == pytest.approx(1.0)
    assert m["per_object"]["1"]["num_targets"] == 5 and m["per_object"]["2"]["num_targets"] == 3
    assert m["time_per_image_s"] == pytest.approx(0.25)
    assert m["time_per_object_s"] == pytest.approx(0.25 * 4 / N_TARGETS)
    assert m["method"] == "results" and m["skipped"] == {} and m["stages"] == {}
    # the breakdown of perfect poses: no rotation, no offset, the right depth
    pe = m["pose_errors"]
    assert pe["all"]["n"] == N_TARGETS and pe["stages"] == {}
    assert pe["all"]["rot_deg"] == pytest.approx(0.0, abs=1e-3)
    assert pe["all"]["lateral_mm"] == pytest.approx(0.0, abs=1e-3)
    assert pe["all"]["depth_ratio"] == pytest.approx(1.0)
    # every output file
    for f in ("results.csv", "metrics.json", "report.md", "config.yaml", "overlays.png"):
        assert (out / f).is_file(), f
    ovs = sorted((out / "overlays").glob("*.png"))
    assert len(ovs) == 3
    rows, _ = rows_by_image(out / "results.csv")
    assert len(rows) == N_TARGETS
    report = (out / "report.md").read_text()
    assert "| 100.0 | 100.0 | 100.0 | 100.0 |" in report
    # the overlay has the estimate contour (red) drawn on the image where the object is
    img = bop.load_image(ovs[0])
    s, i = (int(x) for x in ovs[0].stem.split("_"))
    rgb = bop.load_image(bop.rgb_path(root, "test", s, i))
    red = (img[..., 0] > 200) & (img[..., 1] < 60) & (img[..., 2] < 60)
    assert red.sum() > 20 and (img != rgb).any()
    mask = bop.load_mask(bop.mask_path(root, "test", s, i, 0))
    ys, xs = np.nonzero(red)
    assert mask[ys, xs].mean() > 0.2  # the contour lies on the silhouette's border


def test_malformed_row_shifted_pose_and_non_target(tiny_ds, tmp_path):
    root = tiny_ds["root"]
    rows = gt_rows(root)
    infos = bop.load_models_info(bop.models_info_path(root))
    d1 = infos[1]["diameter"] / 1000.0
    # shift the (asymmetric) object 1 of scene 1 image 2 by 0.04 diameters along x: ADD = 0.04 d
    # exactly, so it fails 0.02 d and passes 0.05 d (a metre/mm mix-up would pass everything)
    k = next(j for j, r in enumerate(rows) if (r["scene_id"], r["im_id"], r["obj_id"]) == (1, 2, 1))
    rows[k]["t"] = rows[k]["t"] + np.array([0.04 * d1, 0, 0])
    non_target = dict(rows[0], scene_id=1, im_id=2, obj_id=2)  # obj 2 is not in image (1, 2)
    csv = tmp_path / "res.csv"
    bop.save_results_csv(csv, rows + [non_target])
    with open(csv, "a") as f:
        f.write("1,0,1,not-a-score,1 0 0 0 1 0 0 0 1,0 0 400,0.1\n")
    out = tmp_path / "out"
    assert run_main("--dataset", root, "--results", csv, "--out", out, "vsd=false",
                    "n_overlays=0") == 0
    m = metrics_of(out)
    assert m["skipped"]["malformed_row"] == 1
    assert m["skipped"]["row_not_a_target"] == 1
    assert m["ar_vsd"] is None
    assert m["add_s_0.02d"] == pytest.approx((N_TARGETS - 1) / N_TARGETS)
    assert m["add_s_0.05d"] == pytest.approx(1.0) and m["add_s_0.1d"] == pytest.approx(1.0)
    assert m["per_object"]["1"]["add_s_0.02d"] == pytest.approx(4 / 5)
    assert m["per_object"]["2"]["add_s_0.02d"] == pytest.approx(1.0)
    assert m["ar_mssd"] == pytest.approx(1.0)  # 0.04 d < every MSSD threshold (>= 0.05 d)
    # MSPD of the shifted estimate, computed here independently: the largest image shift of a
    # model vertex, at 640 px width (the image is 160 px wide)
    pts = bop.load_model(root, 1)["pts"]
    g = bop.load_scene_gt(bop.scene_gt_path(root, "test", 1))[2][0]
    X = pts @ g["cam_R_m2c"].T + g["cam_t_m2c"]
    proj = lambda P: (P @ K.T)[:, :2] / P[:, 2:]  # noqa: E731
    e = np.linalg.norm(proj(X + [0.04 * d1, 0, 0]) - proj(X), axis=1).max() * 640 / 160
    failed = sum(e >= th for th in range(5, 51, 5))
    assert m["ar_mspd"] == pytest.approx(1 - failed / 10 / N_TARGETS)
    assert m["num_estimates"] == N_TARGETS
    rep = (out / "report.md").read_text()
    assert "## Pose errors (median over targets)" in rep
    assert "malformed_row: 1" in rep and "res.csv:" in rep and "score" in rep
    assert any("VSD off" in n for n in m["notes"])
    assert not (out / "overlays.png").exists()


def test_pose_error_breakdown_names_the_wrong_part(tiny_ds, tmp_path):
    """Object 1 (asymmetric) turned 10 degrees about its x axis and 10 % too far along its line of
    sight; object 2 (a cylinder, symmetric about z) turned 90 degrees about z, which is no error."""
    root = tiny_ds["root"]
    rows = gt_rows(root)
    a = np.radians(10.0)
    Rx = np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])
    Rz = np.array([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]])
    for r in rows:
        if r["obj_id"] == 1:
            r["R"], r["t"] = r["R"] @ Rx, r["t"] * 1.1
        else:
            r["R"] = r["R"] @ Rz
    csv = tmp_path / "res.csv"
    bop.save_results_csv(csv, rows)
    out = tmp_path / "out"
    assert run_main("--dataset", root, "--results", csv, "--out", out, "vsd=false",
                    "n_overlays=0") == 0
    pe = metrics_of(out)["pose_errors"]["per_object"]
    assert pe["1"]["n"] == 5 and pe["1"]["rot_deg"] == pytest.approx(10.0, abs=1e-3)
    assert pe["1"]["depth_ratio"] == pytest.approx(1.1, abs=1e-5)
    assert pe["1"]["lateral_mm"] == pytest.approx(0.0, abs=1e-3)
    assert pe["1"]["rot_within_15deg"] == pytest.approx(1.0)
    assert pe["2"]["rot_deg"] < 1.0  # the symmetry's discretisation step (max_sym_disc_step)
    assert pe["2"]["depth_ratio"] == pytest.approx(1.0, abs=1e-6)
    rep = (out / "report.md").read_text()
    assert "| 1 | 5 / 5 | 10.0 | 100.0 | 0.0 |" in rep


def test_results_mode_without_depth_skips_vsd_with_a_note(tiny_ds, tmp_path, monkeypatch):
    root = tiny_ds["root"]
    csv = tmp_path / "gt.csv"
    bop.save_results_csv(csv, gt_rows(root))
    monkeypatch.setattr(bop, "depth_path", lambda *a: str(tmp_path / "no_depth" / "x.png"))
    out = tmp_path / "out"
    assert run_main("--dataset", root, "--results", csv, "--out", out, "n_overlays=0") == 0
    m = metrics_of(out)
    assert m["ar_vsd"] is None and m["ar"] == pytest.approx(1.0)
    assert any("VSD skipped" in n for n in m["notes"])


# ---------------------------------------------------------------------------------------------
# model mode
# ---------------------------------------------------------------------------------------------

def test_model_mode_end_to_end_and_resume(tiny_ds, tiny_ckpt, tmp_path):
    root = tiny_ds["root"]
    out = tmp_path / "out"
    n_iters = 3
    assert run_main("--dataset", root, "--split", "test", "--checkpoint", tiny_ckpt, "--out", out,
                    f"n_iters={n_iters}", "vsd=false", "n_overlays=2") == 0
    m = metrics_of(out)
    rows, by = rows_by_image(out / "results.csv")
    # one row per target instance (GT boxes), per image the layout's objects
    assert len(rows) == N_TARGETS
    assert set(by) == set(TEST_LAYOUT)
    for im, lst in by.items():
        assert Counter(r["obj_id"] for r in lst) == Counter(o for o, _ in TEST_LAYOUT[im])
        times = {r["time"] for r in lst}
        assert len(times) == 1 and next(iter(times)) > 0
    assert list(m["stages"]) == ["medoid"] + [f"iter_{k}" for k in range(1, n_iters + 1)]
    assert all(0.0 <= v <= 1.0 for v in m["stages"].values())
    for k in ["crop", "extractor+multi_ref"] + [f"iter_{k}" for k in range(1, n_iters + 1)]:
        assert m["timings"][k] > 0, k
    assert m["boxes"] == "gt" and m["method"] == "mrpe"
    assert m["num_targets"] == N_TARGETS and m["num_estimates"] == N_TARGETS
    assert m["time_per_object_s"] > 0 and m["time_per_image_s"] > 0
    for k in ("ar", "ar_mssd", "ar_mspd") + ADD_KEYS:
        assert 0.0 <= m[k] <= 1.0
    rep = (out / "report.md").read_text()
    assert "ground-truth boxes" in rep and "no jitter" in rep and "iter_3" in rep
    assert (out / "overlays.png").is_file() and len(list((out / "overlays").glob("*.png"))) == 2
    assert "n_iters: 3" in (out / "config.yaml").read_text()
    # the last stage is the final pose; the medoid differs from it
    last, _ = rows_by_image(out / "stages" / f"iter_{n_iters}.csv")
    med, _ = rows_by_image(out / "stages" / "medoid.csv")
    assert len(last) == len(med) == N_TARGETS
    for a, b in zip(rows, last):
        assert np.allclose(a["R"], b["R"], atol=1e-6) and np.allclose(a["t"], b["t"], atol=1e-6)
    assert any(not np.allclose(a["t"], b["t"], atol=1e-6) for a, b in zip(rows, med))

    # rerun with the same out: nothing is recomputed
    before = (out / "results.csv").read_bytes()
    assert run_main("--dataset", root, "--checkpoint", tiny_ckpt, "--out", out,
                    f"n_iters={n_iters}", "vsd=false", "n_overlays=0") == 0
    assert (out / "results.csv").read_bytes() == before
    m2 = metrics_of(out)
    assert any("resumed: 4 image(s)" in n for n in m2["notes"])
    assert m2["add_s_auc"] == pytest.approx(m["add_s_auc"])

    # a run killed after writing an image's rows but before recording it (+ a torn line):
    # the rerun drops those rows and recomputes that image, without duplicates
    prog = (out / "progress.jsonl").read_text().splitlines()
    (out / "progress.jsonl").write_text("\n".join(prog[:-1]) + "\n")
    with open(out / "results.csv", "a") as f:
        f.write("2,0,1,0.5,1 0 0")
    assert run_main("--dataset", root, "--checkpoint", tiny_ckpt, "--out", out,
                    f"n_iters={n_iters}", "vsd=false", "n_overlays=0") == 0
    rows3, by3 = rows_by_image(out / "results.csv")
    assert len(rows3) == N_TARGETS
    assert {k: len(v) for k, v in by3.items()} == {k: len(v) for k, v in by.items()}
    m3 = metrics_of(out)
    assert any("resumed: 3 image(s)" in n for n in m3["notes"])
    assert len((out / "progress.jsonl").read_text().splitlines()) == 4

    # a different setting with the same out is refused (not silently mixed)
    assert run_main("--dataset", root, "--checkpoint", tiny_ckpt, "--out", out, "n_iters=1",
                    "vsd=false") == 2


def test_detections_unknown_objects_empty_images_and_top_k(tiny_ds, tiny_ckpt, tmp_path):
    root = tiny_ds["root"]
    infos = {sid: bop.load_scene_gt_info(bop.scene_gt_info_path(root, "test", sid)) for sid in (1, 2)}
    box = lambda s, i, g: infos[s][i][g]["bbox_visib"]  # noqa: E731
    dets = [
        {"scene_id": 1, "im_id": 0, "obj_id": 1, "score": 0.9, "bbox": box(1, 0, 0)},
        {"scene_id": 1, "im_id": 0, "obj_id": 99, "score": 0.9, "bbox": box(1, 0, 0)},  # unknown
        {"scene_id": 1, "im_id": 0, "obj_id": 2, "score": 0.7, "bbox": box(1, 0, 1)},
        # (1, 1): no detection at all
        {"scene_id": 1, "im_id": 2, "obj_id": 1, "score": 0.8, "bbox": box(1, 2, 0)},
        {"scene_id": 1, "im_id": 2, "obj_id": 1, "score": 0.3, "bbox": [5, 5, 20, 20]},  # beyond
        {"scene_id": 1, "im_id": 2, "obj_id": 2, "score": 0.3, "bbox": [5, 5, 20, 20]},  # no target
        {"scene_id": 2, "im_id": 0, "obj_id": 1, "score": 0.6, "bbox": box(2, 0, 0)},
        {"scene_id": 2, "im_id": 0, "obj_id": 1, "score": 0.5, "bbox": box(2, 0, 1)},
        {"scene_id": 2, "im_id": 0, "obj_id": 2, "score": 0.4, "bbox": box(2, 0, 2)},
    ]
    det_file = tmp_path / "dets.json"
    bop.save_detections(det_file, dets)
    out = tmp_path / "out"
    assert run_main("--dataset", root, "--checkpoint", tiny_ckpt, "--out", out, "--detections",
                    det_file, "n_iters=1", "vsd=false", "n_overlays=0") == 0
    m = metrics_of(out)
    assert m["skipped"]["unknown_object"] == 1
    assert m["skipped"]["detection_beyond_per_target"] == 1
    assert m["skipped"]["detection_not_a_target"] == 1
    rows, by = rows_by_image(out / "results.csv")
    assert len(rows) == 6 and (1, 1) not in by
    assert {r["score"] for r in by[(1, 2)]} == {0.8}
    assert m["boxes"] == f"detections:{det_file}"
    assert m["num_targets"] == N_TARGETS and m["num_estimates"] == 6
    assert "detections from" in (out / "report.md").read_text()
    assert "unknown_object: 1" in (out / "report.md").read_text()


def test_checkpoint_for_other_objects_is_refused(tiny_ds, tiny_refs, tmp_path, capsys):
    root = tiny_ds["root"]
    ck1 = make_checkpoint(tmp_path / "only_obj1.pt", [1], tiny_refs, root)
    with pytest.raises(CheckpointError, match=r"only_obj1\.pt.*\[1\].*objects \[2\]"):
        PoseEstimator.from_checkpoint(ck1, root)
    assert run_main("--dataset", root, "--checkpoint", ck1, "--out", tmp_path / "o1",
                    "vsd=false") == 2
    err = capsys.readouterr().err
    assert "objects [2]" in err and "only_obj1.pt" in err and "Traceback" not in err
    # as the message suggests, evaluating only the known objects works
    out = tmp_path / "o2"
    assert run_main("--dataset", root, "--checkpoint", ck1, "--out", out, "obj_ids=[1]",
                    "n_iters=1", "vsd=false", "n_overlays=0") == 0
    assert metrics_of(out)["num_targets"] == 5
    assert {r["obj_id"] for r in bop.load_results_csv(out / "results.csv")[0]} == {1}


def test_pnp_method_end_to_end(tiny_ds, tiny_ckpt, tmp_path):
    out = tmp_path / "out"
    assert run_main("--dataset", tiny_ds["root"], "--checkpoint", tiny_ckpt, "--out", out,
                    "--method", "pnp", "vsd=false", "n_overlays=1") == 0
    m = metrics_of(out)
    assert m["method"] == "pnp" and list(m["stages"]) == ["pnp"]
    rows, _ = bop.load_results_csv(out / "results.csv")
    assert len(rows) + m["skipped"].get("pnp_failed", 0) == N_TARGETS
    assert {"extractor", "pnp"} <= set(m["timings"])


# ---------------------------------------------------------------------------------------------
# pipeline
# ---------------------------------------------------------------------------------------------

def _gt(root, s, i):
    gts = bop.load_scene_gt(bop.scene_gt_path(root, "test", s))[i]
    infos = bop.load_scene_gt_info(bop.scene_gt_info_path(root, "test", s))[i]
    return gts, infos


def test_estimate_batches_the_image_in_one_forward(tiny_ds, tiny_ckpt):
    root = tiny_ds["root"]
    est = PoseEstimator.from_checkpoint(tiny_ckpt, root, n_iters=2)
    seen = []
    h = est.model.register_forward_hook(lambda mod, args, out: seen.append(args))
    gts, infos = _gt(root, 2, 0)
    dets = [{"obj_id": g["obj_id"], "bbox": inf["bbox_visib"], "score": 0.5 + 0.1 * k}
            for k, (g, inf) in enumerate(zip(gts, infos))]
    dets.insert(1, {"obj_id": 42, "bbox": [1, 1, 10, 10], "score": 1.0})
    rgb = bop.load_image(bop.rgb_path(root, "test", 2, 0))
    res, info = est.estimate_with_info(rgb, K, dets)
    h.remove()
    assert len(seen) == 1  # one forward for the three objects
    image, obj_index, K_q = seen[0][:3]
    assert image.shape == (3, 3, 128, 128) and float(image.min()) >= 0 and float(image.max()) <= 1
    assert obj_index.tolist() == [est.obj_index[g["obj_id"]] for g in gts]
    for b, inf in enumerate(infos):  # K of the 64x64 feature crop, not of the 128 input
        box = crop_box_from_bbox(np.asarray(inf["bbox_visib"], np.float64), 1.5)
        assert np.allclose(K_q[b].numpy(), crop_intrinsics(K, box, 64), atol=1e-4)
    assert info["skipped"] == {"unknown_object": 1} and info["n_objects"] == 3
    assert [r["obj_id"] for r in res] == [g["obj_id"] for g in gts]
    assert [r["det_index"] for r in res] == [0, 2, 3]
    assert len({r["time_s"] for r in res}) == 1
    for r in res:
        assert r["R"].shape == (3, 3) and r["t"].shape == (3,) and len(r["stages"]) == 2
        assert np.allclose(r["R"] @ r["R"].T, np.eye(3), atol=1e-4)
        assert np.allclose(r["stages"][-1][0], r["R"]) and np.allclose(r["stages"][-1][1], r["t"])
        assert r["R_m"].shape == (3, 3) and r["t_m"].shape == (3,)
    t = info["timings"]
    assert set(est.stage_names()) <= set(t)
    assert sum(t[k] for k in est.stage_names()) <= info["time_s"] + 1e-6
    assert t["render_1"] <= t["iter_1"]
    # nothing to do
    res0, info0 = est.estimate_with_info(rgb, K, [])
    assert res0 == [] and info0["n_objects"] == 0


def test_pnp_recovers_the_gt_pose_from_perfect_features(tiny_ds, tiny_ckpt):
    root = tiny_ds["root"]
    est = PoseEstimator.from_checkpoint(tiny_ckpt, root, method="pnp")
    n_checked = 0
    for s, i in ((1, 0), (1, 2)):
        gts, infos = _gt(root, s, i)
        for g, inf in zip(gts, infos):
            box = crop_box_from_bbox(np.asarray(inf["bbox_visib"], np.float64), 1.5)
            K64 = crop_intrinsics(K, box, 64)
            r = est.renderer.render([g["obj_id"]], g["cam_R_m2c"][None], g["cam_t_m2c"][None],
                                    K64, 64, 64)
            G = positional_encoding_image(r["coords"], r["mask"], est.n_freqs)
            sol = est.pnp_from_features(G, r["mask"], K64[None], [g["obj_id"]])[0]
            assert sol is not None
            R_e, t_e, n_inl = sol
            # gamma(-1) = gamma(1) (lowest frequency pi): pixels of a face lying exactly on the
            # bbox's -1 side decode to +1 and are RANSAC outliers; the rest are inliers
            assert n_inl > 0.6 * float(r["mask"].sum())
            assert np.linalg.norm(t_e - g["cam_t_m2c"]) < 1e-3  # < 1 mm
            # exact coordinates fix the rotation even for the symmetric cylinder
            assert rot_err_deg(R_e, g["cam_R_m2c"]) < 0.5
            # metric coordinates straight into solve_pnp: the same pose
            c, sc = est.norm_params[g["obj_id"]]
            P = r["coords"][0].double().numpy() * sc + c[:, None, None]
            R2, t2, _ = solve_pnp(P, r["mask"][0, 0].numpy(), K64, normalized=False)
            assert np.linalg.norm(t2 - t_e) < 1e-3
            n_checked += 1
    assert n_checked == 3
    # too few foreground pixels: no pose
    m = np.zeros((64, 64), bool)
    m[10, 10:13] = True
    assert solve_pnp(np.zeros((3, 64, 64)), m, np.eye(3)) is None


def test_gt_boxes_selection_and_jitter(tiny_ds):
    root = tiny_ds["root"]
    split = ev.load_split(ev.EvalConfig(dataset=root, out="x"))
    tg = {}
    for t in split["targets"]:
        tg.setdefault((t["scene_id"], t["im_id"]), {})[t["obj_id"]] = t
    gts = split["gts"][(2, 0)]
    d0, n_empty = ev.gt_boxes(gts, tg[(2, 0)])
    assert n_empty == 0 and len(d0) == 3
    assert [d["bbox"] for d in d0] == [[float(v) for v in g["bbox_visib"]] for g in gts]
    a, _ = ev.gt_boxes(gts, tg[(2, 0)], 0.1, np.random.default_rng([0, 2, 0]))
    b, _ = ev.gt_boxes(gts, tg[(2, 0)], 0.1, np.random.default_rng([0, 2, 0]))
    assert [d["bbox"] for d in a] == [d["bbox"] for d in b]
    for d, e in zip(a, d0):
        x, y, w, h = d["bbox"]
        X, Y, Wd, Hd = e["bbox"]
        assert d["bbox"] != e["bbox"]
        assert abs(w / Wd - 1) <= 0.1 + 1e-9 and abs(h / Hd - 1) <= 0.1 + 1e-9
        assert abs((x + w / 2) - (X + Wd / 2)) <= 0.1 * Wd + 1e-9
    # a fully occluded instance has no box: it is counted, not estimated
    occluded = [dict(g) for g in gts]
    occluded[0]["bbox_visib"] = [-1, -1, -1, -1]
    d1, n1 = ev.gt_boxes(occluded, tg[(2, 0)])
    assert n1 == 1 and len(d1) == 2


def test_vsd_inputs_test_depth_and_model_depth_agree_in_mm(tiny_ds):
    """The test depth handed to VSD (depth_scale applied, mm) equals the renderer's model depth
    (m -> mm) of the GT pose on the visible pixels of the object."""
    from mrpe_dr.render import FeatureRenderer

    root = tiny_ds["root"]
    cfg = ev.EvalConfig(dataset=root, out="x")
    split = ev.load_split(cfg)
    notes = []
    cams, has_depth = _cameras(cfg, split, True, notes)
    assert has_depth and notes == []
    render_depth = _render_depth_fn(FeatureRenderer(tiny_ds["meshes"]))
    g = split["gts"][(1, 2)][0]
    depth_test = cams[(1, 2)]["depth"]()
    d_model = render_depth(g["obj_id"], g["R"], g["t"] * 1000.0, K, 120, 160)
    vis = bop.load_mask(bop.mask_visib_path(root, "test", 1, 2, 0))
    assert vis.sum() > 100
    assert 300 < d_model[vis].mean() < 500  # mm: the object is at 0.4 m
    assert np.abs(depth_test[vis] - d_model[vis]).max() < 0.1 + 1e-6  # png quantum: 0.1 mm


def test_pnp_decode_skips_weak_frequencies(tiny_ds, tiny_ckpt):
    """pnp_min_amplitude: a frequency predicted with a small amplitude (random phase, as an
    unlearnt one) is left out of the PnP baseline's decode; 0 decodes it."""
    from mrpe_dr.geometry.encoding import decode_positional_encoding_image

    root = tiny_ds["root"]
    gated = PoseEstimator.from_checkpoint(tiny_ckpt, root, method="pnp", pnp_min_amplitude=0.8)
    plain = PoseEstimator.from_checkpoint(tiny_ckpt, root, method="pnp", pnp_min_amplitude=0.0)
    assert PoseEstimator.from_checkpoint(tiny_ckpt, root, method="pnp").pnp_min_amplitude == 0.8
    N = gated.n_freqs
    g = torch.Generator().manual_seed(0)
    x = torch.rand(2, 3, 8, 8, generator=g) * 1.8 - 0.9
    G = positional_encoding_image(x, torch.ones(2, 1, 8, 8), N)
    ph = torch.rand(2, 3, 8, 8, generator=g) * 2 * math.pi
    k = 6 * (N - 1)
    G[:, k:k + 3], G[:, k + 3:k + 6] = 0.3 * torch.sin(ph), 0.3 * torch.cos(ph)
    torch.testing.assert_close(gated.coords_from_features(G),
                               decode_positional_encoding_image(G[:, :k], N - 1))
    torch.testing.assert_close(gated.coords_from_features(G), x, atol=1e-5, rtol=0)
    assert (plain.coords_from_features(G) - x).abs().max() > 0.02


def test_pnp_gate_is_part_of_the_pnp_run_identity_only(tiny_ds, tiny_ckpt, tmp_path, capsys):
    """A PnP run resumed with another pnp_min_amplitude is refused (its estimates would differ);
    an MRPE run's identity has no such key, so MRPE runs written before it existed resume."""
    import json as _json

    root = tiny_ds["root"]
    out = tmp_path / "pnp"
    args = ("--dataset", root, "--checkpoint", tiny_ckpt, "--out", out, "method=pnp", "vsd=false",
            "n_overlays=0", "scene_ids=[1]")
    assert run_main(*args) == 0
    assert _json.loads((out / "run.json").read_text())["pnp_min_amplitude"] == 0.8
    assert run_main(*args, "pnp_min_amplitude=0.0") != 0
    assert "pnp_min_amplitude" in capsys.readouterr().err
    out2 = tmp_path / "mrpe"
    assert run_main("--dataset", root, "--checkpoint", tiny_ckpt, "--out", out2, "n_iters=1",
                    "vsd=false", "n_overlays=0", "scene_ids=[1]") == 0
    assert "pnp_min_amplitude" not in _json.loads((out2 / "run.json").read_text())
