"""Shipped models (issue 29 item 1, ``mrpe_dr.weights``): ship a tiny checkpoint and load it back
with ``weights_only=True`` (fp16 storage losing nothing measurable), the sha256 check naming the
file, the refusal of non-finite weights and of changed procedural objects, the 40 MB limit, the
"no shipped model" message, the cache files for ``predict``'s defaults, and the pinned hashes of
the procedural meshes."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from mrpe_dr import weights
from mrpe_dr.checkpoint import build_model, load_checkpoint
from mrpe_dr.weights import ShippedModelError, load_shipped
from mrpe_dr.weights.ship import ShipError, ship
from mrpe_dr.weights.ship import main as ship_main

# sha256 of each procedural object (objects_seed 0): vertices in whole micrometres then faces, as
# int64 (weights.mesh_sha256), as
# mrpe_dr.synth.procedural_objects(0) generates them. A change of the generator changes these and
# refuses every shipped model trained on the old objects: update them only together with a new
# shipped model (issue 29).
PINNED_MESH_SHA256 = {
    1: "bdcb35287f3d7329d7e6c64c709048b60a6845bfaec92c984b8cfb98c67927d8",
    2: "9cefecfb983b124de26eadf7c0acef204df51deb7f6eb953ed89ba106d334950",
    3: "94e1d641465fb44384431f76b610955a6bb045dcada09ca03e194f9ba4d62f7b",
    4: "39764a26bde491e94b8c274490542b265dd0046d4944d0e98a2cfac8513ff241",
    5: "cc189462b8b9b6c9579b2cff5244252ee44110a160d9de16b29c5dd4bfa99b41",
    6: "10e6e596dda70891cde3b6a09dd06d029e065f406c563c46a553d372c4b113a6",
    7: "4ebffca6118ba1ce7c09f8f6aba9472f5c8f6f4ebfefeb44e53b0dd01604e768",
    8: "241134204d349ab5b407303d11ae4f7afd1be74db3467904643956498501fab5",
    9: "f4e2699f655ceec51f2a6a9419949bada0c8eec9f6ac0c5c2963e9b19f16dc6f",
}


def test_procedural_meshes_are_pinned():
    got = weights.procedural_mesh_hashes(0)
    changed = {o: (PINNED_MESH_SHA256[o], h) for o, h in got.items() if PINNED_MESH_SHA256[o] != h}
    assert not changed, (
        f"the procedural objects {sorted(changed)} are no longer bit-identical to the pinned "
        f"ones (mrpe_dr/synth/procedural.py changed?): a shipped model trained on them will be "
        f"refused. (pinned, now): {changed}")
    assert sorted(got) == list(range(1, 10))


@pytest.fixture(scope="module")
def eval_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("eval_lm")
    (d / "metrics.json").write_text(json.dumps({"add_s_0.1d": 0.5, "num_targets": 4}))
    return d


@pytest.fixture(scope="module")
def shipped(tiny_ckpt, eval_dir, tmp_path_factory):
    """The tiny checkpoint shipped (fp16) into a folder of its own: (pt path, sidecar)."""
    out = tmp_path_factory.mktemp("weights")
    side = ship(tiny_ckpt, [eval_dir], name="tiny", out_dir=out, train_command="just train",
                cpu="Test CPU")
    return out / "tiny.pt", side


def _copy(shipped, tmp_path) -> Path:
    src, _ = shipped
    dst = tmp_path / src.name
    dst.write_bytes(src.read_bytes())
    dst.with_suffix(".json").write_bytes(src.with_suffix(".json").read_bytes())
    return dst


def test_round_trip_weights_only_fp16_and_sidecar(shipped, tiny_ckpt, eval_dir):
    pt, side = shipped
    raw = torch.load(pt, map_location="cpu", weights_only=True)  # no pickled code in it
    floats = [v for v in raw["model"].values() if v.is_floating_point()]
    assert floats and all(v.dtype == torch.float16 for v in floats)
    disk = json.loads(pt.with_suffix(".json").read_text())
    assert disk == side
    assert side["sha256"] == weights.file_sha256(pt) and side["size_bytes"] == pt.stat().st_size
    assert side["train_command"] == "just train" and side["cpu"] == "Test CPU"
    assert "mrpe_dr.weights.ship" in side["command"] and "git_commit" in side
    assert side["train_minutes"] == 0 and side["weights_dtype"] == "fp16"
    assert side["tests"] == {str(eval_dir): {"add_s_0.1d": 0.5, "num_targets": 4}}
    assert side["procedural_meshes"] == {"seed": 0, "sha256": {
        "1": PINNED_MESH_SHA256[1], "2": PINNED_MESH_SHA256[2]}}
    ck = load_shipped(path=pt)
    orig = load_checkpoint(tiny_ckpt)
    assert ck["obj_ids"] == orig["obj_ids"] and ck["model_config"] == orig["model_config"]
    assert set(ck["model"]) == set(orig["model"])
    for k, v in ck["model"].items():
        assert v.dtype == orig["model"][k].dtype, k  # float32 again
        assert torch.allclose(v, orig["model"][k], rtol=1e-3, atol=1e-4), k
    build_model(ck)  # a normal checkpoint dict
    assert ck["shipped"]["sha256"] == side["sha256"] and ck["_path"] == str(pt)
    assert sorted(ck["refs"]["objects"]) == [1, 2]


def test_fp16_storage_loses_nothing_measurable(shipped, tiny_ckpt, tiny_ds, tmp_path):
    """The network's outputs (extractor features) and the estimator's poses, fp32 original
    against the shipped fp16 file."""
    from mrpe_dr.data import bop
    from mrpe_dr.infer.estimator import PoseEstimator

    pt, _ = shipped
    ck = load_shipped(path=pt)
    a, b = build_model(load_checkpoint(tiny_ckpt)), build_model(ck)
    g = torch.Generator().manual_seed(0)
    img = torch.rand(2, 3, 128, 128, generator=g)
    with torch.no_grad():
        fa = a.extractor(img, torch.tensor([0, 1]))
        fb = b.extractor(img, torch.tensor([0, 1]))
    for k, v in fa.items():
        if torch.is_tensor(v) and v.is_floating_point():
            d, scale = (v - fb[k]).abs(), max(1.0, float(v.abs().max()))
            # fp16 keeps ~3 significant digits per weight: G (sin/cos in [-1, 1]) moves ~1e-3
            assert float(d.max()) <= 1e-2 * scale and float(d.mean()) <= 1e-3 * scale, \
                (k, float(d.max()), float(d.mean()))
    # the poses: the shipped file written back as a checkpoint, with its embedded references
    refs = weights.write_refs(ck["refs"], tmp_path / "refs")
    cp = weights.write_checkpoint(ck, tmp_path / "shipped.pt", refs)
    root = tiny_ds["root"]
    rgb = bop.load_image(bop.rgb_path(root, "test", 1, 0))
    cam = bop.load_scene_camera(bop.scene_camera_path(root, "test", 1))[0]
    infos = bop.load_scene_gt_info(bop.scene_gt_info_path(root, "test", 1))[0]
    gts = bop.load_scene_gt(bop.scene_gt_path(root, "test", 1))[0]
    dets = [{"obj_id": g_["obj_id"], "bbox": i["bbox_visib"], "score": 1.0}
            for g_, i in zip(gts, infos)]
    poses = []
    for path in (tiny_ckpt, cp):
        est = PoseEstimator.from_checkpoint(path, root, n_iters=2)
        poses.append(est.estimate(rgb, np.asarray(cam["cam_K"]).reshape(3, 3), dets))
    assert len(poses[0]) == len(poses[1]) == len(dets)
    for p, q in zip(*poses):
        dR = np.asarray(p["R"]).T @ np.asarray(q["R"])
        ang = np.degrees(np.arccos(np.clip((np.trace(dR) - 1) / 2, -1, 1)))
        assert ang < 0.5 and np.abs(np.asarray(p["t"]) - np.asarray(q["t"])).max() < 1e-3, (ang, p["t"], q["t"])


def test_hash_mismatch_names_file_and_both_hashes(shipped, tmp_path):
    pt = _copy(shipped, tmp_path)
    expected = shipped[1]["sha256"]
    pt.write_bytes(pt.read_bytes() + b"\0")
    actual = weights.file_sha256(pt)
    with pytest.raises(ShippedModelError) as e:
        load_shipped(path=pt)
    msg = str(e.value)
    assert str(pt) in msg and expected in msg and actual in msg and "sha256 mismatch" in msg


def test_non_finite_weights_are_refused(shipped, tmp_path):
    pt = _copy(shipped, tmp_path)
    doc = torch.load(pt, weights_only=True)
    key = next(k for k, v in doc["model"].items() if v.is_floating_point() and v.numel() > 1)
    doc["model"][key].view(-1)[0] = float("nan")
    torch.save(doc, pt)
    side = json.loads(pt.with_suffix(".json").read_text())
    side["sha256"] = weights.file_sha256(pt)  # a consistent sidecar: the weights themselves are bad
    pt.with_suffix(".json").write_text(json.dumps(side))
    with pytest.raises(ShippedModelError) as e:
        load_shipped(path=pt)
    assert str(pt) in str(e.value) and key in str(e.value) and "non-finite" in str(e.value)


def test_changed_procedural_objects_refuse_the_model(shipped, monkeypatch):
    pt, _ = shipped
    real = weights.procedural_mesh_hashes

    def changed(seed=0, obj_ids=None):
        h = real(seed, obj_ids)
        if 2 in h:
            h[2] = "0" * 64  # the generator now makes another drill
        return h
    monkeypatch.setattr(weights, "procedural_mesh_hashes", changed)
    with pytest.raises(ShippedModelError) as e:
        load_shipped(path=pt)
    msg = str(e.value)
    assert "2 (drill)" in msg and "1 (mug)" not in msg and str(pt) in msg and "refused" in msg
    monkeypatch.setattr(weights, "procedural_mesh_hashes", real)
    load_shipped(path=pt)


def test_size_limit_and_missing_references(tiny_ckpt, tmp_path):
    with pytest.raises(ShipError, match="over the limit of 0.001 MB"):
        ship(tiny_ckpt, out_dir=tmp_path, name="big", max_mb=0.001)
    assert not list(tmp_path.iterdir())  # nothing left behind
    with pytest.raises(ShipError, match="--refs"):
        ship(tiny_ckpt, out_dir=tmp_path, name="x", refs=tmp_path / "none")
    with pytest.raises(ShipError, match="metrics.json"):
        ship(tiny_ckpt, [tmp_path / "no_eval"], out_dir=tmp_path, name="x")


def test_no_shipped_model_says_so(tmp_path, monkeypatch):
    monkeypatch.setattr(weights, "WEIGHTS_DIR", tmp_path)
    assert not weights.has_shipped()
    with pytest.raises(ShippedModelError) as e:
        load_shipped()
    msg = str(e.value)
    assert "no shipped model in this version" in msg and str(tmp_path / "procedural9.pt") in msg
    assert "just ship-model" in msg


def test_ship_cli(tiny_ckpt, eval_dir, tmp_path, capsys):
    assert ship_main(["--checkpoint", str(tiny_ckpt), "--eval-dir", str(eval_dir), "--out-dir",
                      str(tmp_path), "--name", "cli", "--dtype", "bf16"]) == 0
    assert "wrote" in capsys.readouterr().out
    ck = load_shipped(path=tmp_path / "cli.pt")
    assert ck["weights_dtype"] == "bf16" and ck["model"][next(iter(ck["model"]))].dtype == torch.float32
    assert ship_main(["--checkpoint", str(tmp_path / "nope.pt"), "--out-dir", str(tmp_path)]) == 2
    assert "does not exist" in capsys.readouterr().err


def test_predict_defaults_use_the_shipped_model(shipped, tmp_path, monkeypatch):
    from mrpe_dr.infer import predict as pr

    wdir = tmp_path / "w"
    wdir.mkdir()
    src, _ = shipped
    for suf in (".pt", ".json"):
        (wdir / f"procedural9{suf}").write_bytes(src.with_suffix(suf).read_bytes())
    monkeypatch.setenv("MRPE_DR_CACHE", str(tmp_path / "cache"))
    monkeypatch.setattr(weights, "WEIGHTS_DIR", tmp_path / "empty")
    assert pr.default_checkpoint() is None and pr.default_models() is None
    monkeypatch.setattr(weights, "WEIGHTS_DIR", wdir)
    ckpt, models = pr.default_checkpoint(), pr.default_models()
    assert Path(ckpt).is_relative_to(tmp_path / "cache")
    ck = load_checkpoint(ckpt)
    assert ck["obj_ids"] == [1, 2] and (Path(ck["refs_dir"]) / "refs.json").is_file()
    from mrpe_dr.refs.render_refs import load_refs

    assert sorted(load_refs(ck["refs_dir"])) == [1, 2]
    info = json.loads((Path(models) / "models_info.json").read_text())
    assert sorted(int(k) for k in info) == list(range(1, 10))
    assert len(list(Path(models).glob("obj_*.ply"))) == 9
    monkeypatch.setattr(pr, "DEFAULT_CHECKPOINT", "fixed.pt")
    assert pr.default_checkpoint() == "fixed.pt"


def test_finetune_starts_from_the_shipped_weights(shipped, tiny_ds, tiny_refs, tmp_path):
    """The demo's fine-tuning: the shipped model written as a checkpoint, the training config
    with its network (``mrpe_dr.demo._finetune_config``), ``init_from``: at step 0 the trainer's
    parameters are the shipped weights; one step trains and writes a checkpoint."""
    from mrpe_dr import demo
    from mrpe_dr.config import load_config
    from mrpe_dr.train import TrainConfig, Trainer

    pt, _ = shipped
    ck = load_shipped(path=pt)
    start = weights.write_checkpoint(ck, tmp_path / "shipped" / "shipped.pt", tiny_refs)
    base = tmp_path / "base.yaml"
    base.write_text("data:\n  num_workers: 0\nprogress: false\n")
    cfg_path = demo._finetune_config(base, start, tmp_path)
    argv = demo.finetune_argv(cfg_path, tiny_ds["root"], tmp_path, start, steps=1)
    argv = [f"data.refs={tiny_refs}" if a.startswith("data.refs=") else a for a in argv]
    cfg = load_config(TrainConfig, argv[1], argv[2:] + ["optim.batch_size=2", "ckpt_every=1"])
    assert cfg.init_from == str(start) and cfg.out == str(tmp_path / "finetune")
    tr = Trainer(cfg)
    tr.init_weights(cfg.init_from)
    sd = tr.model.state_dict()
    assert set(sd) == set(ck["model"])
    assert all(torch.equal(sd[k], ck["model"][k]) for k in sd)  # step 0: the shipped weights
    Trainer(cfg).run()
    after = load_checkpoint(tmp_path / "finetune" / "last.pt")
    assert after["step"] == 1
    assert any(not torch.equal(after["model"][k], ck["model"][k]) for k in sd)


def test_predict_runs_on_the_shipped_defaults(shipped, tiny_ds, tmp_path, monkeypatch):
    """``python -m mrpe_dr.predict`` without --checkpoint / --models: the shipped model and its
    objects' models folder. The tiny model's references belong to the tiny dataset's meshes (the
    estimator refuses references of other meshes), so its models folder stands in for the
    generated procedural one here (that one is tested above)."""
    from mrpe_dr.infer import predict as pr
    from mrpe_dr.data import bop

    monkeypatch.setattr(weights, "procedural_models_dir",
                        lambda seed=0, cache=None: Path(bop.models_dir(tiny_ds["root"])))

    wdir = tmp_path / "w"
    wdir.mkdir()
    for suf in (".pt", ".json"):
        (wdir / f"procedural9{suf}").write_bytes(shipped[0].with_suffix(suf).read_bytes())
    monkeypatch.setenv("MRPE_DR_CACHE", str(tmp_path / "cache"))
    monkeypatch.setattr(weights, "WEIGHTS_DIR", wdir)
    root = tiny_ds["root"]
    sdir = Path(bop.scene_dir(root, "test", 1))
    out = tmp_path / "out"
    assert pr.main(["--image", bop.rgb_path(root, "test", 1, 0), "--K",
                    str(sdir / "scene_camera.json"), "--boxes", str(sdir / "scene_gt_info.json"),
                    "--out", str(out), "--no-warmup"]) == 0
    doc = json.loads((out / "poses.json").read_text())
    assert Path(doc["checkpoint"]).is_relative_to(tmp_path / "cache")
    assert doc["models"] == str(bop.models_dir(root)) and len(doc["poses"]) == 2
    assert all(e["R"] is not None for e in doc["poses"])


def test_ship_refuses_weights_beyond_fp16(tiny_ckpt, tmp_path):
    ck = torch.load(tiny_ckpt, weights_only=False)
    key = next(k for k, v in ck["model"].items() if v.is_floating_point() and v.numel() > 1)
    ck["model"][key].view(-1)[0] = 1e6  # > 65504
    big = tmp_path / "big.pt"
    torch.save(ck, big)
    with pytest.raises(ShipError, match=f"'{key}' does not fit fp16.*bf16"):
        ship(big, out_dir=tmp_path / "w", name="x")
    ship(big, out_dir=tmp_path / "w", name="x", dtype="bf16")  # bf16 has fp32's range


def test_mesh_hash_ignores_last_bit_noise_and_sees_a_micrometre():
    import numpy as np

    v = np.random.default_rng(0).uniform(-0.1, 0.1, (50, 3))
    f = np.arange(48).reshape(16, 3)
    h = weights.mesh_sha256(v, f)
    assert weights.mesh_sha256(v * (1 + 4e-16), f) == h  # a few ulps (another CPU's numpy)
    assert weights.mesh_sha256(v + np.array([2e-6, 0, 0]), f) != h
    assert weights.mesh_sha256(v, f[::-1]) != h
