"""``python -m mrpe_dr.predict``: one image of the tiny dataset end to end (poses JSON, BOP CSV,
overlay), the poses equal to ``mrpe_dr.eval``'s for the same boxes, the input formats and the
errors (exit status 2 with the file and the field named)."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import mrpe_dr  # noqa: F401

import numpy as np
import pytest

from eval_testlib import K, TEST_LAYOUT
from mrpe_dr import eval as ev
from mrpe_dr.infer import predict as pr
from mrpe_dr.data import bop

SCENE, IM = 1, 0  # an image with both objects


def paths(root):
    sdir = Path(bop.scene_dir(root, "test", SCENE))
    return {"image": bop.rgb_path(root, "test", SCENE, IM), "cam": sdir / "scene_camera.json",
            "gt_info": sdir / "scene_gt_info.json", "models": bop.models_dir(root)}


def gt_box_list(root):
    """The image's GT boxes (bbox_visib) as predict's JSON list."""
    infos = bop.load_scene_gt_info(bop.scene_gt_info_path(root, "test", SCENE))[IM]
    gts = bop.load_scene_gt(bop.scene_gt_path(root, "test", SCENE))[IM]
    return [{"obj_id": g["obj_id"], "bbox": i["bbox_visib"]} for g, i in zip(gts, infos)]


def run(*args) -> int:
    return pr.main([str(a) for a in args])


@pytest.fixture(scope="module")
def predicted(tiny_ds, tiny_ckpt, tmp_path_factory):
    """predict on one test image: K from scene_camera.json, boxes from scene_gt_info.json, the
    models folder copied under another name (not 'models')."""
    root = tiny_ds["root"]
    p = paths(root)
    tmp = tmp_path_factory.mktemp("predict")
    models = tmp / "my_objects"
    shutil.copytree(p["models"], models)
    out = tmp / "out"
    rc = run("--image", p["image"], "--K", p["cam"], "--boxes", p["gt_info"],
             "--checkpoint", tiny_ckpt, "--models", models, "--out", out, "--no-warmup")
    assert rc == 0
    return out


def test_end_to_end_one_image(predicted):
    doc = json.loads((predicted / "poses.json").read_text())
    n_boxes = len(TEST_LAYOUT[(SCENE, IM)])
    assert len(doc["poses"]) == n_boxes
    assert [e["obj_id"] for e in doc["poses"]] == [o for o, _ in TEST_LAYOUT[(SCENE, IM)]]
    assert doc["scene_id"] == SCENE and doc["im_id"] == IM  # from the BOP image path
    assert np.allclose(doc["K"], K) and doc["units"]["t"] == "mm"
    for e in doc["poses"]:
        R, t = np.asarray(e["R"]), np.asarray(e["t"])
        assert R.shape == (3, 3) and np.allclose(R @ R.T, np.eye(3), atol=1e-4)
        assert t.shape == (3,) and np.isfinite(t).all()
        assert e["time_s"] > 0 and 0 <= e["score"] <= 1
    rows, errors = bop.load_results_csv(predicted / "results.csv", strict=True)
    assert errors == [] and len(rows) == n_boxes
    for r, e in zip(rows, doc["poses"]):
        assert (r["scene_id"], r["im_id"], r["obj_id"]) == (SCENE, IM, e["obj_id"])
        assert np.allclose(r["R"], e["R"]) and np.allclose(r["t"] * 1000.0, e["t"])
        assert r["time"] == pytest.approx(doc["time_s"])
    png = bop.load_image(predicted / "overlay.png")
    assert png.shape == (120, 160, 3)


def test_poses_equal_eval(tiny_ds, tiny_ckpt, predicted, tmp_path):
    """The same boxes (GT bbox_visib) on the same image: the rows of mrpe_dr.eval's results.csv."""
    root = tiny_ds["root"]
    out = tmp_path / "eval"
    assert ev.main(["--dataset", root, "--checkpoint", str(tiny_ckpt), "--out", str(out),
                    f"scene_ids=[{SCENE}]", "max_images=1", "vsd=false", "n_overlays=0",
                    "warmup=false", "progress=false"]) == 0
    rows, errors = bop.load_results_csv(out / "results.csv", strict=True)
    ev_rows = {r["obj_id"]: r for r in rows if (r["scene_id"], r["im_id"]) == (SCENE, IM)}
    doc = json.loads((predicted / "poses.json").read_text())
    assert sorted(ev_rows) == sorted(e["obj_id"] for e in doc["poses"])
    for e in doc["poses"]:
        r = ev_rows[e["obj_id"]]
        assert np.allclose(e["R"], r["R"], atol=1e-9, rtol=0)
        assert np.allclose(e["t"], r["t"] * 1000.0, atol=1e-6, rtol=0)  # mm
    # and the JSON-list boxes with K on the command line give the same poses
    boxes = tmp_path / "boxes.json"
    boxes.write_text(json.dumps(gt_box_list(root)))
    p = paths(root)
    out2 = tmp_path / "p2"
    assert run("--image", p["image"], "--K", *[repr(float(v)) for v in K.reshape(-1)],
               "--boxes", boxes, "--checkpoint", tiny_ckpt, "--models", p["models"],
               "--out", out2, "--no-warmup") == 0
    doc2 = json.loads((out2 / "poses.json").read_text())
    for a, b in zip(doc["poses"], doc2["poses"]):
        assert np.allclose(a["R"], b["R"], atol=1e-9) and np.allclose(a["t"], b["t"], atol=1e-6)


# ---------------------------------------------------------------------------------------------
# input formats (no model run)
# ---------------------------------------------------------------------------------------------

def test_intrinsics_formats(tiny_ds, tmp_path):
    root = tiny_ds["root"]
    flat = K.reshape(-1).tolist()
    files = {"cam_K.json": {"cam_K": flat}, "K33.json": {"K": K.tolist()}, "list.json": flat,
             "list33.json": K.tolist()}
    for name, content in files.items():
        f = tmp_path / name
        f.write_text(json.dumps(content))
        got, _ = pr.load_intrinsics([str(f)])
        assert np.allclose(got, K), name
    assert np.allclose(pr.load_intrinsics([bop.camera_path(root)])[0], K)  # BOP camera.json
    assert np.allclose(pr.load_intrinsics([str(paths(root)["cam"])], im_id=2)[0], K)
    assert np.allclose(pr.load_intrinsics([str(v) for v in flat])[0], K)
    assert np.allclose(pr.load_intrinsics([",".join(str(v) for v in flat)])[0], K)


def test_boxes_formats(tiny_ds, tmp_path):
    root = tiny_ds["root"]
    want = gt_box_list(root)
    got = pr.load_boxes(paths(root)["gt_info"], SCENE, IM)
    assert [(b["obj_id"], b["bbox"]) for b in got] == [(b["obj_id"], b["bbox"]) for b in want]
    # a BOP detections file (eval --detections' format): the entries of this image only
    dets = [{"scene_id": SCENE, "im_id": IM, "obj_id": b["obj_id"], "score": 0.5,
             "bbox": b["bbox"]} for b in want]
    dets.append({"scene_id": 2, "im_id": 0, "obj_id": 1, "score": 0.9, "bbox": [1, 2, 3, 4]})
    f = tmp_path / "dets.json"
    bop.save_detections(f, dets)
    got = pr.load_boxes(f, SCENE, IM)
    assert [(b["obj_id"], b["bbox"], b["score"]) for b in got] == \
        [(b["obj_id"], [float(v) for v in b["bbox"]], 0.5) for b in want]
    with pytest.raises(pr.PredictError, match="--scene-id"):
        pr.load_boxes(f, None, None)  # two images, none chosen


def test_help_explains_every_argument():
    r = subprocess.run([sys.executable, "-m", "mrpe_dr.predict", "--help"], capture_output=True,
                       text=True, timeout=300)
    assert r.returncode == 0
    for flag in ("--image", "--K", "--boxes", "--box", "--checkpoint", "--models", "--refs-dir",
                 "--out", "--scene-id", "--im-id", "--method", "--n-iters", "--crop-scale",
                 "--device", "--threads", "--no-warmup", "--config", "poses.json", "results.csv",
                 "overlay.png"):
        assert flag in r.stdout, flag


# ---------------------------------------------------------------------------------------------
# errors: exit status 2, the file and the field named
# ---------------------------------------------------------------------------------------------

@pytest.fixture()
def base(tiny_ds, tiny_ckpt, tmp_path):
    root = tiny_ds["root"]
    p = paths(root)
    boxes = tmp_path / "boxes.json"
    boxes.write_text(json.dumps(gt_box_list(root)))

    def args(**over):
        a = {"--image": p["image"], "--K": p["cam"], "--boxes": boxes, "--checkpoint": tiny_ckpt,
             "--models": p["models"], "--out": tmp_path / "out"}
        a.update(over)
        out = []
        for k, v in a.items():
            if v is None:
                continue
            out += [k] + ([str(x) for x in v] if isinstance(v, (list, tuple)) else [str(v)])
        return out
    return {"args": args, "tmp": tmp_path, "root": root, "boxes": boxes}


def write(tmp, name, content) -> Path:
    f = tmp / name
    f.write_text(content if isinstance(content, str) else json.dumps(content))
    return f


def expect_error(capsys, argv, *words):
    rc = pr.main([str(a) for a in argv])
    err = capsys.readouterr().err
    assert rc == 2, err
    assert err.startswith("error: ") and len(err.strip().splitlines()) == 1, err
    for w in words:
        assert w in err, (w, err)
    return err


def test_error_box_outside_image(base, capsys):
    f = write(base["tmp"], "out.json", [{"obj_id": 1, "bbox": [20, 20, 30, 30]},
                                         {"obj_id": 2, "bbox": [170, 10, 20, 20]}])
    expect_error(capsys, base["args"](**{"--boxes": f}), str(f), "box 1", "'bbox'", "outside",
                 "160x120")
    expect_error(capsys, base["args"](**{"--boxes": None, "--box": [1, -50, 10, 20, 20]}),
                 "--box 0", "outside")
    f = write(base["tmp"], "empty.json", [{"obj_id": 1, "bbox": [20, 20, 0, 30]}])
    expect_error(capsys, base["args"](**{"--boxes": f}), str(f), "box 0", "positive width")
    f = write(base["tmp"], "nobbox.json", [{"obj_id": 1}])
    expect_error(capsys, base["args"](**{"--boxes": f}), str(f), "box 0", "'bbox'")


def test_error_unknown_object(base, capsys, tiny_ds):
    f = write(base["tmp"], "o7.json", [{"obj_id": 1, "bbox": [20, 20, 30, 30]},
                                        {"obj_id": 7, "bbox": [20, 20, 30, 30]}])
    expect_error(capsys, base["args"](**{"--boxes": f}), str(f), "box 1", "'obj_id'",
                 "object 7", "checkpoint", "[1, 2]")
    # known to the checkpoint, not to the models folder
    models = base["tmp"] / "models"
    shutil.copytree(bop.models_dir(tiny_ds["root"]), models)
    infos = bop.load_models_info(bop.models_info_path(tiny_ds["root"]))
    bop.save_models_info(models / "models_info.json", {1: infos[1]})
    expect_error(capsys, base["args"](**{"--models": models}), str(base["boxes"]), "box 1",
                 "object 2", str(models / "models_info.json"))
    expect_error(capsys, base["args"](**{"--models": base["tmp"]}), "--models",
                 "models_info.json")


@pytest.mark.parametrize("K_value,words", [
    (list(range(8)), ["'cam_K'", "3x3", "8 numbers"]),
    ([[0, 0, 80], [0, 220, 60], [0, 0, 1]], ["'K'", "fx", "> 0"]),
    ([[220, 0, 80], [0, -5, 60], [0, 0, 1]], ["'K'", "fy = -5"]),
    ([[220, 0, 80], [0, 220, 60], [0, 0, 2]], ["'K'", "last row", "0 0 1"]),
    ("not a list", ["'K'", "3x3"]),
])
def test_error_bad_K_file(base, capsys, K_value, words):
    key = "cam_K" if isinstance(K_value, list) and len(K_value) == 8 else "K"
    f = write(base["tmp"], "K.json", {key: K_value})
    expect_error(capsys, base["args"](**{"--K": f}), str(f), *words)


def test_error_bad_K_command_line(base, capsys):
    expect_error(capsys, base["args"](**{"--K": [220, 0, 80, 0, 220, 60, 0, 0]}), "--K", "3x3")
    expect_error(capsys, base["args"](**{"--K": [220, 0, 80, 0, 220, 60, 1, 0, 1]}), "--K",
                 "last row")
    expect_error(capsys, base["args"](**{"--K": ["a", "b"]}), "--K", "9 numbers")
    f = write(base["tmp"], "other.json", {"focal": 3})
    expect_error(capsys, base["args"](**{"--K": f}), str(f), "'cam_K'")


def test_error_image_not_decodable(base, capsys):
    f = base["tmp"] / "broken.png"
    f.write_bytes(b"\x89PNG\r\n\x1a\n this is not a picture")
    expect_error(capsys, base["args"](**{"--image": f}), str(f), "could not decode")
    expect_error(capsys, base["args"](**{"--image": base["tmp"] / "missing.png"}),
                 "missing.png", "not found")


def test_error_missing_inputs(base, capsys):
    expect_error(capsys, base["args"](**{"--checkpoint": None}), "--checkpoint", "required")
    expect_error(capsys, base["args"](**{"--checkpoint": base["tmp"] / "none.pt"}), "none.pt",
                 "does not exist")
    expect_error(capsys, base["args"](**{"--K": None}), "--K", "required")
    expect_error(capsys, base["args"](**{"--boxes": None}), "no boxes")
