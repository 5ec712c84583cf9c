"""Feature-quality report (``mrpe_dr.eval.features``): the symmetric coordinate error and the IoU on
hand-worked cases, and end to end on the tiny dataset, with an extractor that reads the true
coordinates off the image (the tiny dataset colours object pixels by them) and with the untrained
checkpoint."""

from __future__ import annotations

import json
import math

import mrpe_dr  # noqa: F401

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from mrpe_dr import checkpoint as ckpt_mod
from mrpe_dr.eval import features as ef
from mrpe_dr.geometry.encoding import positional_encoding_image


def _rz(a):
    c, s = math.cos(a), math.sin(a)
    return torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]], dtype=torch.float64)


def test_coord_errors_offset_and_symmetry():
    g = torch.Generator().manual_seed(0)
    gt = torch.rand(2, 3, 8, 8, generator=g, dtype=torch.float64) - 0.5
    mask = torch.ones(2, 1, 8, 8)
    mask[1, :, :4] = 0
    off = torch.tensor([0.003, -0.004, 0.0], dtype=torch.float64)[None, :, None, None]
    err, best = ef.coord_errors(gt + off, gt, mask)
    assert torch.allclose(err[0], torch.full((8, 8), 0.005, dtype=torch.float64))
    assert (err[1, :4] == 0).all() and torch.allclose(err[1, 4:], torch.tensor(0.005, dtype=torch.float64))
    assert (best == 0).all()
    # the prediction is the coordinate image of the pose rotated by the symmetry (180 deg about z,
    # with an offset t_s): x' = R_s^T (x - t_s)
    Rs, ts = _rz(math.pi), torch.tensor([0.01, 0.0, 0.02], dtype=torch.float64)
    pred = torch.einsum("ji,bjhw->bihw", Rs, gt - ts[None, :, None, None])
    plain, _ = ef.coord_errors(pred, gt, mask)
    assert plain[0].median() > 0.05
    sym_R = torch.stack([torch.eye(3, dtype=torch.float64), Rs])[None].expand(2, 2, 3, 3)
    sym_t = torch.stack([torch.zeros(3, dtype=torch.float64), ts])[None].expand(2, 2, 3)
    err, best = ef.coord_errors(pred, gt, mask, sym_R, sym_t)
    assert err.abs().max() < 1e-12 and (best == 1).all()
    # an empty mask gives zeros, not NaN
    err, _ = ef.coord_errors(pred, gt, torch.zeros_like(mask), sym_R, sym_t)
    assert (err == 0).all()


def test_mask_iou():
    a = torch.zeros(3, 1, 10, 10)
    b = torch.zeros(3, 1, 10, 10)
    a[0, :, :5], b[0, :, :, :5] = 1, 1           # 25 / 75
    a[1, :, 2:4, 2:4], b[1, :, 2:4, 2:4] = 0.9, 0.6  # identical after the threshold
    iou = ef.mask_iou(a, b)
    assert iou[0].item() == pytest.approx(25 / 75)
    assert iou[1].item() == 1.0 and iou[2].item() == 1.0  # both empty


class _CoordsFromImage(torch.nn.Module):
    """An 'extractor' that knows the answer: the tiny dataset's object pixels are coloured
    (x_n + 1) / 2."""

    def __init__(self, n_freqs):
        super().__init__()
        self.n_freqs = n_freqs

    def forward(self, image, obj_index):
        x = F.interpolate(image, size=(64, 64), mode="area") * 2 - 1
        m = torch.ones_like(x[:, :1])
        G = positional_encoding_image(x, m, self.n_freqs)
        return {"G": G, "E": torch.zeros_like(G), "mask_visib": m, "mask": m}


def _use_extractor(monkeypatch, cls) -> None:
    """Make every checkpoint load with the 'extractor' ``cls(n_freqs)``."""
    real = ckpt_mod.build_model

    def patched(ck, device="cpu"):
        model = real(ck, device)
        model.extractor = cls(model.cfg.extractor.n_freqs)
        return model

    monkeypatch.setattr(ckpt_mod, "build_model", patched)


def test_perfect_features_score_millimetres(tiny_ds, tiny_ckpt, monkeypatch):
    _use_extractor(monkeypatch, _CoordsFromImage)
    rep, pic = ef.evaluate_features(tiny_ckpt, tiny_ds["root"], progress=False)
    assert set(rep["per_object"]) == {"1", "2"}
    for o, r in rep["per_object"].items():
        # uint8 colours and the crop's resampling: about a millimetre at the median. Not every
        # pixel is within 0.1 d: the objects are ~25 px wide, so the rim (blended with the
        # background noise by the resampling) is a large share, and the cylinder's caps lie at
        # z_n = +-1 where gamma(-1) = gamma(1) decodes to either end
        assert r["coord_err_mm"] < 1.5, (o, r)
        assert r["pix_within_10pct"] > 55.0, (o, r)
        assert r["pe_l1"][0] < 0.05 < r["pe_l1_zero"][0]
    assert rep["all"]["n"] == 8
    assert pic is not None and pic.dtype == np.uint8 and pic.shape[1] > 500


def test_untrained_checkpoint_end_to_end(tiny_ds, tiny_ckpt, tmp_path, capsys):
    out = tmp_path / "feat"
    assert ef.main(["--checkpoint", str(tiny_ckpt), "--dataset", tiny_ds["root"],
                    "--scene-ids", "1", "--out", str(out)]) == 0
    rep = json.loads((out / "features.json").read_text())
    assert rep["scene_ids"] == [1] and rep["all"]["n"] == 5  # scene 1: 5 instances
    # an untrained extractor: errors of the order of the object size, not millimetres
    assert rep["all"]["coord_err_rel"] > 10.0
    assert len(rep["all"]["pe_l1"]) == 3
    assert (out / "features.png").exists() and (out / "features.md").exists()
    text = capsys.readouterr().out
    assert "coord err (mm)" in text
    # issue 28's diagnostics: per object and frequency, the class code, dead decoder channels
    assert "coord err coarse / gated / full" in text and "live code dims" in text
    code = rep["class_code"]
    n_obj = len(rep["per_object"])
    assert len(code["live_code_dims"]) >= n_obj and len(code["alpha_spread"]) == 6
    for o, d in rep["dead_decoder_channels"].items():
        assert o in rep["per_object"] and 0 <= d["total"] <= d["channels"]
        assert d["total"] == sum(v for k, v in d.items() if k.startswith("dec."))
    # a scene that does not exist: a clear error, exit 2
    assert ef.main(["--checkpoint", str(tiny_ckpt), "--dataset", tiny_ds["root"],
                    "--scene-ids", "7", "--out", str(out)]) == 2
    assert "no instance in scenes [7]" in capsys.readouterr().err


class _NoisyFinest(_CoordsFromImage):
    """Knows the coarse frequencies; the finest one is a random phase at amplitude 0.2 (what an
    unlearnt frequency looks like)."""

    def forward(self, image, obj_index):
        out = super().forward(image, obj_index)
        G = out["G"].clone()
        g = torch.Generator().manual_seed(0)
        ph = torch.rand(G.shape[0], 3, 64, 64, generator=g) * 2 * math.pi
        k = self.n_freqs - 1
        G[:, 6 * k:6 * k + 3], G[:, 6 * k + 3:6 * k + 6] = 0.2 * torch.sin(ph), 0.2 * torch.cos(ph)
        out["G"] = G
        return out


def test_decode_by_k_and_gate_see_an_unlearnt_frequency(tiny_ds, tiny_ckpt, monkeypatch):
    _use_extractor(monkeypatch, _NoisyFinest)
    rep, _ = ef.evaluate_features(tiny_ckpt, tiny_ds["root"], progress=False, n_pictures=0)
    a = rep["all"]
    by_k = a["coord_err_rel_by_k"]
    assert len(by_k) == 3 and by_k[-1] == pytest.approx(a["coord_err_rel"], abs=1e-3)
    # the random finest phase costs several % d; the first two frequencies are exact (~1 mm)
    assert by_k[2] > by_k[1] + 2.0, by_k
    assert by_k[1] < 3.0, by_k
    # the gate (amplitude 0.2 < 0.5) drops the finest frequency: as good as k = 2
    assert a["coord_err_rel_gated"] == pytest.approx(by_k[1], abs=0.05)
    assert "amplitude-gated decode" in ef.format_report(rep)
    assert "coarse p10 - p90" in ef.format_report(rep)
    for r in rep["per_object"].values():
        assert r["coarse_p10"] <= r["coarse_p90"]


def test_coarse_spread_is_the_10th_and_90th_percentile_of_the_instances():
    # 11 instances with coarse errors 0, 10, ..., 100 % d: numpy's linear percentiles are 10 and 90
    rows = {"coord_err_mm": [1.0] * 11, "coord_err_rel_by_k": [[10.0 * i, 50.0] for i in range(11)]}
    r = ef._agg(rows)
    assert (r["coarse_p10"], r["coarse_p90"]) == (10.0, 90.0)
    assert r["coord_err_rel_by_k"] == [50.0, 50.0]  # the means stay
    # every crop equally wrong: no spread
    r = ef._agg({"coord_err_mm": [1.0] * 4, "coord_err_rel_by_k": [[25.0, 1.0]] * 4})
    assert (r["coarse_p10"], r["coarse_p90"]) == (25.0, 25.0)
    assert "coarse_p10" not in ef._agg({"coord_err_mm": [1.0]})  # RGB / xyz reports: no 2^0 column


def test_per_object_table_of_a_report_without_the_spread():
    row = {"n": 3, "coord_err_rel_by_k": [20.0, 30.0], "coord_err_rel_gated": 21.0,
           "coord_err_rel": 30.0, "pe_l1": [0.5, 0.6], "pe_l1_zero": [0.63, 0.63]}
    rep = {"per_object": {"1": dict(row), "2": dict(row, coarse_p10=12.5, coarse_p90=31.0)},
           "all": dict(row, n=6)}
    lines = ef._per_object_lines(rep)
    assert lines[5].endswith("| 20.0 / 21.0 / 30.0 | - |")  # written before the spread existed
    assert lines[6].endswith("| 20.0 / 21.0 / 30.0 | 12.5 - 31.0 |")


def _report(coarse: float, gated: float, l1_0: float, n: int = 5, scenes=(1, 2)) -> dict:
    row = {"n": n, "coord_err_rel_by_k": [coarse, 30.0, 31.0], "coord_err_rel_gated": gated,
           "pe_l1": [l1_0, 0.6, 0.62]}
    return {"checkpoint": "ck.pt", "step": 10, "dataset": "d", "split": "test",
            "scene_ids": list(scenes), "feature": "pe", "n_freqs": 3, "min_amplitude": 0.8,
            "per_object": {"1": dict(row), "2": dict(row, coord_err_rel_gated=gated + 2.0)},
            "all": dict(row, n=2 * n, coord_err_rel_gated=gated + 1.0)}


def test_compare_reports_differences_and_comparability(tmp_path, capsys):
    a, b = _report(20.0, 22.0, 0.40), _report(18.5, 20.5, 0.35)
    text = ef.compare_reports([a, b], ["base", "lever"])
    rows = {line.split("|")[1].strip(): line for line in text.splitlines() if line.startswith("| ")}
    assert "20.0 / 22.0 / 0.400" in rows["1"] and "18.5 / 20.5 / 0.350" in rows["1"]
    assert rows["1"].rstrip().endswith("-1.5 / -0.050 |")  # gated 20.5 - 22.0, L1 0.35 - 0.40
    assert rows["2"].rstrip().endswith("-1.5 / -0.050 |") and "24.0" in rows["2"]
    assert rows["all"].rstrip().endswith("-1.5 / -0.050 |")
    assert "not scored on the same instances" not in text
    other = _report(18.5, 20.5, 0.35, n=4, scenes=(1,))
    text = ef.compare_reports([a, other], ["base", "lever"])
    assert "not scored on the same instances" in text
    assert "scene_ids [1, 2] vs [1]" in text and "instances per object 5/5 vs 4/4" in text
    # one folder named from two working directories is one dataset; two folders are two
    rel, ab = dict(a, dataset="data/bench"), dict(b, dataset="/work/data/bench")
    assert "not scored" in ef.compare_reports([rel, ab], ["base", "lever"])
    rel["dataset_resolved"] = ab["dataset_resolved"] = "/work/data/bench"
    assert "not scored" not in ef.compare_reports([rel, ab], ["base", "lever"])
    ab["dataset_resolved"] = "/work/data/other"
    assert "dataset_resolved /work/data/bench vs /work/data/other" in ef.compare_reports([rel, ab], ["b", "l"])
    with pytest.raises(ValueError):
        ef.compare_reports([a], ["base"])
    # the command line: folders or files, labelled by the run folder
    for name, rep in (("base", a), ("lever", b)):
        d = tmp_path / name / "train" / "features_test"
        d.mkdir(parents=True)
        (d / "features.json").write_text(json.dumps(rep))
    assert ef.main(["--compare", str(tmp_path / "base/train/features_test"),
                    str(tmp_path / "lever/train/features_test/features.json")]) == 0
    out = capsys.readouterr().out
    assert "| base: coarse / gated / 2^0 L1 | lever: coarse / gated / 2^0 L1 | d lever:" in out
    assert ef.main(["--compare", str(tmp_path / "base"), str(tmp_path / "missing")]) == 2
    assert "no features.json" in capsys.readouterr().err
    with pytest.raises(SystemExit):  # one report is nothing to compare
        ef.main(["--compare", str(tmp_path / "base/train/features_test")])
    with pytest.raises(SystemExit):  # no checkpoint and no --compare
        ef.main(["--dataset", "d"])
