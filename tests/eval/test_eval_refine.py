"""mrpe_dr.eval.refine: known perturbations have exactly their size, a head that changes nothing
reads 1.0, a head that undoes a known error reads 0, and the command writes its report."""

import json
import math

import pytest
import torch

from mrpe_dr.eval import refine as er
from mrpe_dr.geometry import IDENTITY_6D


def _poses(B=6, seed=0):
    g = torch.Generator().manual_seed(seed)
    q = torch.randn(B, 4, generator=g, dtype=torch.float64)
    q = q / q.norm(dim=-1, keepdim=True)
    w, x, y, z = q.unbind(-1)
    R = torch.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
                     2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
                     2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1).view(B, 3, 3)
    t = torch.stack([torch.rand(B, generator=g, dtype=torch.float64) * 0.2 - 0.1,
                     torch.rand(B, generator=g, dtype=torch.float64) * 0.2 - 0.1,
                     0.5 + torch.rand(B, generator=g, dtype=torch.float64)], -1)
    return R, t


@pytest.mark.parametrize("kind,comp,size", [("depth_far", "depth_rel", 0.04),
                                            ("depth_near", "depth_rel", 0.04),
                                            ("rotation", "rot_deg", 7.0),
                                            ("lateral", "lateral_mm", 6.0)])
def test_perturbation_has_exactly_the_requested_error(kind, comp, size):
    R, t = _poses()
    R2, t2 = er.perturb_pose(R, t, kind, depth=0.04, rotation_deg=7.0, lateral_mm=6.0,
                             generator=torch.Generator().manual_seed(1))
    e = er.pose_errors(R2, t2, R, t)
    torch.testing.assert_close(e[comp], torch.full((6,), size, dtype=torch.float64), atol=1e-6, rtol=0)
    for other in {"rot_deg", "lateral_mm", "depth_rel"} - {comp}:
        if kind == "lateral" and other == "depth_rel":
            continue
        assert float(e[other].abs().max()) < 1e-6, other
    # the depth scaling keeps the projection of the origin: no lateral error
    if kind.startswith("depth"):
        assert float(e["lateral_mm"].max()) < 1e-9
    # rotations stay rotations
    torch.testing.assert_close(R2 @ R2.transpose(1, 2), torch.eye(3, dtype=R2.dtype).expand(6, 3, 3))


def test_pose_errors_on_a_hand_worked_case():
    R = torch.eye(3)[None]
    a = math.radians(30.0)
    Rz = torch.tensor([[[math.cos(a), -math.sin(a), 0.0], [math.sin(a), math.cos(a), 0.0], [0.0, 0.0, 1.0]]])
    t_gt = torch.tensor([[0.0, 0.0, 1.0]])
    t = torch.tensor([[0.011, 0.0, 1.1]])  # 10 % too far, 1 cm off-axis at 1.1 m = 0.01 at 1 m
    e = er.pose_errors(Rz, t, R, t_gt)
    assert abs(float(e["rot_deg"]) - 30.0) < 1e-4
    assert abs(float(e["depth_rel"]) - 0.1) < 1e-6
    assert abs(float(e["lateral_mm"]) - 10.0) < 1e-4


class _FixedHead(torch.nn.Module):
    """A refinement head with a constant answer (v_rot, v_xyz), whatever its input."""

    def __init__(self, head, v_xyz):
        super().__init__()
        self.fc = head.fc  # so the unit hooks have something to attach to
        self.v_xyz = torch.tensor(v_xyz)

    def query_conv(self, q):  # PoseHead's interface as MRPE.refine calls it
        return None

    def forward(self, x, refs=None, r_index=None, yq=None):
        B = x.shape[0]
        return torch.tensor(IDENTITY_6D).expand(B, 6), self.v_xyz.expand(B, 3)


def _setup(tiny_ds, tiny_ckpt):
    from mrpe_dr.checkpoint import build_model, load_checkpoint
    from mrpe_dr.data.dataset import QueryCropDataset, collate
    from mrpe_dr.render import FeatureRenderer
    from mrpe_dr.data.meshes import load_meshes
    from mrpe_dr.model.bank import ReferenceBank

    ck = load_checkpoint(tiny_ckpt)
    net = build_model(ck)
    ds = QueryCropDataset(tiny_ds["root"], "test", [1, 2], input_size=net.cfg.extractor.input_size,
                          train=False)
    ds.items = [it for it in ds.items if it["obj_id"] == 1][:4]
    refs = ReferenceBank.from_refs(ck["refs_dir"], [1, 2])
    rend = FeatureRenderer(load_meshes(tiny_ds["root"], [1, 2]))

    def render_fn(o, R, t, K, h, w):
        return rend.render(o.cpu(), R.float(), t.float(), K.float(), h, w)

    return net, refs, [collate([ds[i] for i in range(len(ds))])], render_fn


def test_a_head_that_changes_nothing_reads_one_and_one_that_undoes_the_depth_reads_zero(tiny_ds, tiny_ckpt):
    net, refs, batches, render_fn = _setup(tiny_ds, tiny_ckpt)
    net.single_head = _FixedHead(net.single_head, [0.0, 0.0, 0.0])
    rep = er.evaluate_refinement(net, refs, batches, render_fn, iters=2, depth=0.03)
    assert rep["n"] == 4 and list(rep["stages"]) == ["medoid", "iter_1", "iter_2"]
    for kind, r in rep["response"].items():
        assert r["remaining"] == pytest.approx([1.0, 1.0], abs=1e-4), kind
    assert rep["stages"]["iter_2"] == pytest.approx(rep["stages"]["medoid"], abs=1e-4)
    assert rep["response"]["depth_far"]["start"] == pytest.approx(0.03, abs=1e-6)
    # v_z = 1/1.03 - 1 undoes the +3 % depth in one iteration; the second overshoots by as much
    v = 1.0 / 1.03 - 1.0
    net.single_head = _FixedHead(net.single_head, [0.0, 0.0, v])
    rep = er.evaluate_refinement(net, refs, batches, render_fn, iters=2, depth=0.03)
    far = rep["response"]["depth_far"]["remaining"]
    assert far[0] == pytest.approx(0.0, abs=1e-4)
    assert far[1] == pytest.approx(abs(1.0 + v - 1.0) / 0.03, abs=1e-3)
    near = rep["response"]["depth_near"]["remaining"]  # 0.97 * (1 + v) is worse than 0.97
    assert near[0] == pytest.approx(abs(0.97 * (1 + v) - 1.0) / 0.03, abs=1e-3) and near[0] > 1.0
    assert rep["units"]["multi_head"]["fc1"][1] == net.cfg.head.fc_dims[0]


def test_command_writes_the_report(tiny_ds, tiny_ckpt, tmp_path, capsys):
    out = tmp_path / "refine"
    assert er.main(["--checkpoint", str(tiny_ckpt), "--dataset", tiny_ds["root"], "--iters", "2",
                    "--max-items", "3", "--out", str(out)]) == 0
    rep = json.loads((out / "refine.json").read_text())
    assert rep["objects"] == [1] and rep["n"] == 3 and rep["iters"] == 2
    assert set(rep["response"]) == set(er.PERTURBATIONS)
    for head in ("multi_head", "single_head"):
        for layer, (active, width) in rep["units"][head].items():
            assert 0 <= active <= width
    text = capsys.readouterr().out
    assert "| depth +3 % |" in text and (out / "refine.md").is_file()
    # only symmetric objects asked for: a clear error naming the split
    assert er.main(["--checkpoint", str(tiny_ckpt), "--dataset", tiny_ds["root"], "--scene-ids", "99",
                    "--out", str(tmp_path / "x")]) == 2
    assert "no instance" in capsys.readouterr().err


class _ConstMultiHead(torch.nn.Module):
    """A multi-reference head that ignores its input: every candidate is its reference's pose."""

    def __init__(self, head):
        super().__init__()
        self.fc = head.fc

    def prepare(self, F):
        return F

    def forward(self, F_q, F_r, r_index=None):
        n = F_q.shape[0] * F_r.shape[1]
        return torch.tensor(IDENTITY_6D).expand(n, 6), torch.zeros(n, 3)


def test_ground_truth_outputs_decode_to_the_rendered_coordinates(tiny_ds, tiny_ckpt):
    from mrpe_dr.model.extractor import FEATURE_SIZE

    net, refs, batches, render_fn = _setup(tiny_ds, tiny_ckpt)
    b = batches[0]
    ext = er.ground_truth_outputs(net, b, render_fn)
    r = render_fn(b["obj_id"], b["R"], b["t"], b["K"], FEATURE_SIZE, FEATURE_SIZE)
    m = r["mask"] > 0.5
    assert m.sum() > 100 and float(ext["E"].abs().max()) == 0.0
    dec = net.decode(ext["G"])  # the PE of the rendered coordinates decodes back to them
    # away from the box's faces (|x| = 1 wraps round to -1 in the lowest frequency)
    inner = m[:, 0] & (r["coords"].abs().amax(1) < 0.999)
    err = (dec - r["coords"]).abs().amax(1)[inner]
    assert inner.sum() > 100 and float(err.max()) < 1e-3
    with torch.no_grad():
        real = net.extractor(b["image"], b["obj_index"])
    for k, v in real.items():  # what the extractor returns, in shape and dtype
        assert ext[k].shape == v.shape and ext[k].dtype == v.dtype, k
    assert set(ext) == set(real)
    vis = ext["mask_visib"]  # the visible part of the amodal mask, and not all of it here
    assert bool((vis <= ext["mask"]).all()) and 0 < float(vis.sum()) <= float(ext["mask"].sum())


def test_forward_takes_given_extractor_outputs(tiny_ds, tiny_ckpt):
    net, refs, batches, render_fn = _setup(tiny_ds, tiny_ckpt)
    b = batches[0]
    ext = er.ground_truth_outputs(net, b, render_fn)

    def no_extractor(*a, **k):
        raise AssertionError("the extractor ran although its outputs were given")

    net.eval()
    net.extractor.forward = no_extractor
    with torch.no_grad():
        out = net(b["image"], b["obj_index"], b["K"], refs, n_iters=0, ext=ext)
    C = ext["G"].shape[1]
    torch.testing.assert_close(out["F_q"][:, :C], ext["G"])
    torch.testing.assert_close(out["F_q"][:, C:2 * C], ext["E"])


def test_feature_or_heads_with_a_head_that_ignores_the_feature(tiny_ds, tiny_ckpt):
    """A head blind to its input gives the same poses on both features, and its candidates are
    the references (as near as the nearest reference, up to the allocentric correction)."""
    net, refs, batches, render_fn = _setup(tiny_ds, tiny_ckpt)
    net.multi_head = _ConstMultiHead(net.multi_head)
    rep = er.evaluate_refinement(net, refs, batches, render_fn, iters=1)
    own, gt = rep["feature_or_heads"]["extractor"], rep["feature_or_heads"]["ground_truth"]
    assert own == pytest.approx(gt, abs=1e-4)
    assert rep["stages_ground_truth_feature"]["medoid"] == pytest.approx(rep["stages"]["medoid"],
                                                                         abs=1e-4)
    # an identity update keeps each reference's allocentric rotation: the best candidate is
    # the nearest reference, compared allocentrically, up to the angle between the candidate's
    # ray (the reference's crop pixel, v_xy = 0) and the true one (a few pixels of the crop)
    assert own["best_candidate_deg"] == pytest.approx(own["nearest_reference_deg"], abs=2.0)
    text = er.format_report(dict(rep, checkpoint="x", step=0, dataset="d", split="test",
                                 scene_ids=None, objects=[1], fc_activation="relu"))
    assert "| ground truth |" in text and "nearest of the M references" in text
