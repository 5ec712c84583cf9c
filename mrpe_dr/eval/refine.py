"""Does the refinement refine? The pose stages and the single-reference head's response to known
pose errors (a diagnostic beside ``eval`` and ``eval.features``).

    python -m mrpe_dr.eval.refine --checkpoint runs/bench_one/train/last.pt --dataset data/bench_one \
        [--split test] [--scene-ids 1] [--max-items 48] [--iters 3] [--out DIR]

Every ground-truth instance of the split (``visib_fract >= --min-visib``; by default only the
objects without symmetries, where a rotation error is defined without a choice) is cropped around
its ground-truth ``bbox_visib`` exactly like ``eval`` with ground-truth boxes, then:

* **stages**: the whole network (``n_iters = --iters``): the median rotation error (degrees),
  lateral error (mm: ``|t_xy / t_z - t_gt,xy / t_gt,z| t_gt,z``, the image-plane offset at the
  true depth) and relative depth error ``|t_z / t_gt,z - 1|`` of the medoid pose and of each
  refinement iteration;
* **response**: the refinement iterations alone, started from the ground-truth pose with one
  known error — depth scaled by ``1 +- --depth`` (the whole translation, so the projection stays),
  a rotation by ``--rotation-deg`` about a random axis, or a sideways shift of ``--lateral-mm``
  in the camera's xy plane — and, after each iteration, the median of that error over the
  instances relative to the start: **1.0 = the head leaves the error as it was, 0 = it removes
  it**, above 1 = it makes it worse;
* **feature or heads?**: the same stages with the extractor's outputs replaced by the ground
  truth (``G`` encoded from the coordinates rendered at the true pose, ``E = 0``, the rendered
  masks; ``--no-oracle`` skips it), and for both inputs the median rotation error of the best of
  the M candidates and of the nearest of the M references themselves (compared as allocentric
  rotations, as an identity update would carry it over): a medoid that is as wrong with the true
  feature as with the predicted one says the multi-reference head is the limit, not the feature;
  candidates no nearer than the references say the head has learnt no rotation. The ground
  truth's ``G`` is encoded at the true pose, not at a canonical symmetric one: for the
  asymmetric objects (the default) there is no choice;
* **units**: how many units of each pose head's two FC layers are positive for at least one
  input of the run (the multi-reference head over all query-reference pairs, the refinement head
  over every iteration of the stages and the response, not the ground-truth feature's
  passes): a ReLU unit that is positive for none gets no gradient and
  never comes back (see :mod:`mrpe_dr.model.heads`).

Writes ``refine.json`` and ``refine.md`` into ``--out`` (default beside the checkpoint,
``refine_<split>``).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import torch

from ..model.extractor import FEATURE_SIZE

__all__ = ["PERTURBATIONS", "rotation_error_deg", "pose_errors", "perturb_pose", "ground_truth_outputs",
           "evaluate_refinement", "run",
           "format_report", "main"]

PERTURBATIONS = ("depth_far", "depth_near", "rotation", "lateral")
"""The known errors of the response part: depth * (1 + d), depth * (1 - d), a rotation, a shift."""


def rotation_error_deg(R: torch.Tensor, R_gt: torch.Tensor) -> torch.Tensor:
    """Geodesic angle (degrees) between rotations: R, R_gt (..., 3, 3) -> (...);
    :func:`~mrpe_dr.geometry.geodesic_distance_safe` (``atan2``, accurate near 0 and 180)."""
    from ..geometry import geodesic_distance_safe

    return torch.rad2deg(geodesic_distance_safe(R_gt, R))


def pose_errors(R: torch.Tensor, t: torch.Tensor, R_gt: torch.Tensor, t_gt: torch.Tensor) -> dict:
    """Per-instance errors of poses against the ground truth: R, R_gt (B,3,3), t, t_gt (B,3) m ->
    dict of (B,) tensors ``rot_deg`` (geodesic angle), ``lateral_mm`` (image-plane offset at the
    true depth, see the module docstring) and ``depth_rel`` (``|t_z / t_gt,z - 1|``)."""
    rot = rotation_error_deg(R, R_gt)
    z, z_gt = t[..., 2], t_gt[..., 2]
    lat = (t[..., :2] / z[..., None] - t_gt[..., :2] / z_gt[..., None]).norm(dim=-1) * z_gt * 1000.0
    return {"rot_deg": rot, "lateral_mm": lat, "depth_rel": (z / z_gt - 1.0).abs()}


def _axis_angle(axis: torch.Tensor, angle: float) -> torch.Tensor:
    """Rotation matrices (B,3,3) about unit axes (B,3) by ``angle`` radians (Rodrigues)."""
    K = torch.zeros(axis.shape[0], 3, 3, dtype=axis.dtype)
    K[:, 0, 1], K[:, 0, 2], K[:, 1, 2] = -axis[:, 2], axis[:, 1], -axis[:, 0]
    K = K - K.transpose(1, 2)
    eye = torch.eye(3, dtype=axis.dtype).expand_as(K)
    return eye + math.sin(angle) * K + (1.0 - math.cos(angle)) * (K @ K)


def perturb_pose(R: torch.Tensor, t: torch.Tensor, kind: str, depth: float = 0.03,
                 rotation_deg: float = 5.0, lateral_mm: float = 5.0,
                 generator: torch.Generator | None = None):
    """The ground-truth poses R (B,3,3), t (B,3) m with one known error (``kind`` in
    :data:`PERTURBATIONS`): ``depth_far`` / ``depth_near`` scale t by ``1 +- depth``;
    ``rotation`` turns the object by ``rotation_deg`` about a random axis through its origin
    (camera frame); ``lateral`` moves it ``lateral_mm`` in a random direction of the camera's xy
    plane. Returns ``(R', t')``; :func:`pose_errors` of them is exactly that error."""
    if kind not in PERTURBATIONS:
        raise ValueError(f"unknown perturbation {kind!r} (expected one of {list(PERTURBATIONS)})")
    B = R.shape[0]
    if kind in ("depth_far", "depth_near"):
        s = 1.0 + depth if kind == "depth_far" else 1.0 - depth
        return R.clone(), t * s
    if kind == "rotation":
        ax = torch.randn(B, 3, generator=generator, dtype=R.dtype)
        ax = ax / ax.norm(dim=-1, keepdim=True)
        return _axis_angle(ax, math.radians(rotation_deg)) @ R, t.clone()
    d = torch.randn(B, 2, generator=generator, dtype=t.dtype)
    d = d / d.norm(dim=-1, keepdim=True) * (lateral_mm / 1000.0)
    t2 = t.clone()
    t2[:, :2] += d
    return R.clone(), t2


def _component(kind: str) -> str:
    return {"depth_far": "depth_rel", "depth_near": "depth_rel", "rotation": "rot_deg",
            "lateral": "lateral_mm"}[kind]


class _ActiveUnits:
    """Forward hooks on the FC activations of a pose head: which units were ever > 0."""

    def __init__(self, head: torch.nn.Module):
        self.seen: dict[int, torch.Tensor] = {}
        self.counting = True  # off: the forward passes on the ground-truth feature
        self.handles = []
        for i in (2, 4):  # fc = Flatten, Linear, act, Linear, act
            self.handles.append(head.fc[i].register_forward_hook(self._hook(i)))

    def _hook(self, i):
        def f(_m, _inp, out):
            if not self.counting:
                return
            pos = (out.detach() > 0).flatten(0, -2).any(0)
            self.seen[i] = pos if i not in self.seen else self.seen[i] | pos
        return f

    def report(self) -> dict:
        for h in self.handles:
            h.remove()
        return {f"fc{n}": [int(self.seen[i].sum()), int(self.seen[i].numel())]
                for n, i in ((1, 2), (2, 4)) if i in self.seen}


def ground_truth_outputs(net, b: dict, render_fn) -> dict:
    """The extractor's outputs as the ground truth would have them, for ``MRPE.forward(ext=)``:
    ``G`` encoded from the coordinates rendered at the true pose (``b['R'], b['t']`` with the
    64x64 crop intrinsics ``b['K']``), ``E = 0`` (no error), ``mask`` the rendered amodal mask and
    ``mask_visib`` its visible part (``b['mask_visib']``); each (B, C, 64, 64)."""
    r = render_fn(b["obj_id"], b["R"].float(), b["t"].float(), b["K"].float(), FEATURE_SIZE,
                  FEATURE_SIZE)
    mask = r["mask"].float()
    G = net.encode(r["coords"].float(), mask, b["R"].float(), b["K"].float(), r.get("color"))
    return {"G": G, "E": torch.zeros_like(G), "mask": mask,
            "mask_visib": b["mask_visib"].float() * mask}


def _candidate_errors(out: dict, refs, b: dict) -> dict:
    """Per instance (B,): rotation error (deg) of the medoid, of the best of the M candidates
    and of the nearest of the M references. A reference is compared as the candidate an
    identity update would make of it (:func:`~mrpe_dr.geometry.untangled_update` keeps the
    allocentric rotation): its allocentric rotation against the query's, so that the two
    viewing rays' difference does not count."""
    from ..geometry import egocentric_to_allocentric

    R_gt, t_gt = b["R"].float(), b["t"].float()
    rows = b["obj_index"].to(refs.R.device)
    R_ref, t_ref = refs.R[rows].to(R_gt), refs.t[rows].to(R_gt)  # (B, M, 3, 3), (B, M, 3)
    allo_ref = egocentric_to_allocentric(R_ref, t_ref)
    allo_gt = egocentric_to_allocentric(R_gt, t_gt)[:, None]
    return {"medoid_deg": rotation_error_deg(out["R_m"].float(), R_gt),
            "best_candidate_deg": rotation_error_deg(out["R_c"].float(), R_gt[:, None]).min(-1).values,
            "nearest_reference_deg": rotation_error_deg(allo_ref, allo_gt).min(-1).values}


def _record_stages(stage_err: dict, out: dict, R_gt, t_gt) -> None:
    stages = [("medoid", out["R_m"], out["t_m"])]
    stages += [(f"iter_{k + 1}", R, t) for k, (R, t) in enumerate(out["refined"])]
    for name, R, t in stages:
        stage_err.setdefault(name, []).append(pose_errors(R.float(), t.float(), R_gt, t_gt))


def evaluate_refinement(net, refs, batches, render_fn, iters: int = 3, depth: float = 0.03,
                        rotation_deg: float = 5.0, lateral_mm: float = 5.0, seed: int = 0,
                        oracle: bool = True) -> dict:
    """The stages, feature-or-heads, response and units parts of the report (module docstring)
    of the MRPE ``net`` with references ``refs`` on ``batches`` (an iterable of collated
    :class:`~mrpe_dr.data.dataset.QueryCropDataset` items: image, obj_index, obj_id, K, R, t,
    mask_visib) with the feature renderer ``render_fn(obj_ids, R, t, K, h, w)``. ``oracle``:
    also run the stages on the ground-truth feature (:func:`ground_truth_outputs`)."""
    net.eval()
    multi, single = _ActiveUnits(net.multi_head), _ActiveUnits(net.single_head)
    g = torch.Generator().manual_seed(seed)
    stage_err: dict[str, list[dict]] = {}
    stage_err_gt: dict[str, list[dict]] = {}
    cand: dict[str, list[dict]] = {"extractor": [], "ground_truth": []}
    resp_err: dict[str, list[list[dict]]] = {k: [] for k in PERTURBATIONS}
    n = 0
    with torch.no_grad():
        for b in batches:
            R_gt, t_gt = b["R"].float(), b["t"].float()
            out = net(b["image"], b["obj_index"], b["K"], refs, render_fn=render_fn, n_iters=iters)
            _record_stages(stage_err, out, R_gt, t_gt)
            cand["extractor"].append(_candidate_errors(out, refs, b))
            if oracle:
                multi.counting = single.counting = False  # the units are the real input's
                out_gt = net(b["image"], b["obj_index"], b["K"], refs, render_fn=render_fn,
                             n_iters=iters, ext=ground_truth_outputs(net, b, render_fn))
                multi.counting = single.counting = True
                _record_stages(stage_err_gt, out_gt, R_gt, t_gt)
                cand["ground_truth"].append(_candidate_errors(out_gt, refs, b))
            F_q = out["F_q"]  # the query feature of this forward: the extractor runs once
            for kind in PERTURBATIONS:
                R0, t0 = perturb_pose(R_gt, t_gt, kind, depth, rotation_deg, lateral_mm, g)
                steps = net.refine(F_q, b["obj_id"], R0, t0, b["K"], render_fn, iters)
                resp_err[kind].append([pose_errors(R0, t0, R_gt, t_gt)] +
                                      [pose_errors(R.float(), t.float(), R_gt, t_gt) for R, t in steps])
            n += len(R_gt)
    if n == 0:
        raise ValueError("evaluate_refinement: no instance to evaluate")

    def med(rows: list[dict], key: str) -> float:
        return float(torch.cat([r[key] for r in rows]).median())

    keys = ("rot_deg", "lateral_mm", "depth_rel")
    stages = {name: {k: round(med(rows, k), 5) for k in keys} for name, rows in stage_err.items()}
    stages_gt = {name: {k: round(med(rows, k), 5) for k in keys}
                 for name, rows in stage_err_gt.items()}
    heads = {}
    for src, rows in cand.items():
        if rows:
            heads[src] = {k: round(med(rows, k), 4) for k in rows[0]}
            heads[src]["medoid_within_15deg"] = round(float(
                (torch.cat([r["medoid_deg"] for r in rows]) <= 15.0).double().mean()), 4)
    response = {}
    for kind in PERTURBATIONS:
        comp = _component(kind)
        per_iter = list(zip(*resp_err[kind]))  # [iteration][batch]
        start = med(list(per_iter[0]), comp)
        errs = [med(list(rows), comp) for rows in per_iter]
        response[kind] = {"error": comp, "start": round(start, 5),
                          "after": [round(e, 5) for e in errs[1:]],
                          "remaining": [round(e / start, 4) if start > 0 else float("nan") for e in errs[1:]]}
    return {"n": n, "iters": iters, "stages": stages, "stages_ground_truth_feature": stages_gt,
            "feature_or_heads": heads, "response": response,
            "perturbation": {"depth": depth, "rotation_deg": rotation_deg, "lateral_mm": lateral_mm},
            "units": {"multi_head": multi.report(), "single_head": single.report()}}


def run(checkpoint, dataset, split: str = "test", scene_ids=None, refs_dir=None,
        min_visib: float = 0.1, max_items: int = 48, batch: int = 16, all_objects: bool = False,
        **kw) -> dict:
    """Build the network, references, crops and renderer of ``checkpoint`` on ``dataset/split``
    and return :func:`evaluate_refinement`'s report with where it came from."""
    from ..checkpoint import CheckpointError
    from ..data.dataset import collate
    from ..data.meshes import load_meshes
    from ..model.bank import ReferenceBank
    from ..render import FeatureRenderer
    from .data import model_on_dataset, sampled_crops

    ck, obj_ids, infos, net = model_on_dataset(checkpoint, dataset)
    asym = [o for o in obj_ids if o in infos and not infos[o].get("symmetries_discrete")
            and not infos[o].get("symmetries_continuous")]
    keep = set(obj_ids if all_objects else asym)
    what = "objects" if all_objects else "asymmetric objects (--all-objects for the others)"
    ds, idx = sampled_crops(dataset, split, obj_ids, net.cfg.extractor.input_size, min_visib,
                            scene_ids, max_items, keep_objs=keep, what=what)
    refs_path = refs_dir or ck.get("refs_dir")
    if not refs_path or not Path(refs_path).is_dir():
        raise CheckpointError(f"references {refs_path!r} of {checkpoint} not found: pass --refs DIR "
                              "(the render-refs folder the model was trained with)")
    colors = None
    if net.cfg.extractor.feature == "rgb":
        from ..render.colors import SurfaceColors

        colors = SurfaceColors.from_dataset(dataset, obj_ids)
    refs = ReferenceBank.from_refs(refs_path, obj_ids, colors)
    renderer = FeatureRenderer(load_meshes(dataset, obj_ids))

    def render_fn(o, R, t, K, h, w):
        out = renderer.render(o.cpu(), R.detach().cpu().float(), t.detach().cpu().float(),
                              K.detach().cpu().float(), h, w)
        return colors.add_to(out, o.cpu()) if colors is not None else out

    batches = (collate([ds[i] for i in idx[s:s + batch]]) for s in range(0, len(idx), batch))
    rep = evaluate_refinement(net, refs, batches, render_fn, **kw)
    rep.update(checkpoint=str(checkpoint), step=int(ck.get("step", -1)), dataset=str(dataset),
               split=split, scene_ids=list(scene_ids) if scene_ids else None,
               objects=sorted(keep), refs=str(refs_path),
               fc_activation=net.cfg.head.fc_activation)
    return rep


def format_report(rep: dict) -> str:
    """Markdown tables of the report."""
    p = rep["perturbation"]
    lines = [f"refinement: {rep['checkpoint']} (step {rep['step']}, FC activation "
             f"{rep['fc_activation']}), {rep['dataset']} / {rep['split']}"
             f"{' scenes ' + str(rep['scene_ids']) if rep['scene_ids'] else ''}, objects "
             f"{rep['objects']}, {rep['n']} instances", "",
             "| stage | rotation (deg) | lateral (mm) | depth |z/z_gt - 1| |", "|---|---|---|---|"]
    for name, e in rep["stages"].items():
        lines.append(f"| {name} | {e['rot_deg']:.2f} | {e['lateral_mm']:.2f} | {e['depth_rel']:.4f} |")
    if rep.get("stages_ground_truth_feature"):
        lines += ["", "the same stages with the ground-truth feature in place of the extractor's:",
                  "", "| stage | rotation (deg) | lateral (mm) | depth |z/z_gt - 1| |",
                  "|---|---|---|---|"]
        for name, e in rep["stages_ground_truth_feature"].items():
            lines.append(f"| {name} | {e['rot_deg']:.2f} | {e['lateral_mm']:.2f} | "
                         f"{e['depth_rel']:.4f} |")
    if rep.get("feature_or_heads"):
        lines += ["", "feature or heads? median rotation error (deg) of the multi-reference stage "
                  "(uniformly random rotations: ~132 for one, ~86 / 68 / 54 for the best of 4 / 8 "
                  "/ 16):", "",
                  "| feature | medoid | best of the M candidates | nearest of the M references "
                  "| medoid within 15 deg (%) |", "|---|---|---|---|---|"]
        for src, e in rep["feature_or_heads"].items():
            lines.append(f"| {src.replace('_', ' ')} | {e['medoid_deg']:.1f} | "
                         f"{e['best_candidate_deg']:.1f} | {e['nearest_reference_deg']:.1f} | "
                         f"{100 * e['medoid_within_15deg']:.1f} |")
    lines += ["", "response from the ground truth with one known error (median remaining share "
              "after each iteration; 1.0 = left as it was, 0 = removed):", "",
              "| start error | " + " | ".join(f"iter {k + 1}" for k in range(rep["iters"])) + " |",
              "|---|" + "---|" * rep["iters"]]
    label = {"depth_far": f"depth +{100 * p['depth']:g} %", "depth_near": f"depth -{100 * p['depth']:g} %",
             "rotation": f"rotation {p['rotation_deg']:g} deg", "lateral": f"lateral {p['lateral_mm']:g} mm"}
    for kind, r in rep["response"].items():
        lines.append(f"| {label[kind]} | " + " | ".join(f"{x:.3f}" for x in r["remaining"]) + " |")
    u = rep["units"]
    lines += ["", "FC units positive for some input (of the layer's width): " + "; ".join(
        f"{h.replace('_', ' ')} " + ", ".join(f"{k} {a}/{b}" for k, (a, b) in v.items())
        for h, v in u.items())]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m mrpe_dr.eval.refine", formatter_class=argparse.RawDescriptionHelpFormatter,
        description="Does a checkpoint's refinement refine? Pose errors per stage, the refinement "
                    "head's response to known pose errors, and its live FC units.",
        epilog=__doc__.split("\n\n", 2)[2])
    p.add_argument("--checkpoint", required=True, help="training checkpoint (last.pt)")
    p.add_argument("--dataset", required=True, help="BOP dataset folder with ground truth")
    p.add_argument("--split", default="test", help="split with ground truth (default test)")
    p.add_argument("--scene-ids", type=int, nargs="*", default=None, help="only these scenes")
    p.add_argument("--refs", default=None, help="references folder (default: the checkpoint's)")
    p.add_argument("--min-visib", type=float, default=0.1, help="skip less visible instances")
    p.add_argument("--max-items", type=int, default=48, help="sample at most this many instances (0: all)")
    p.add_argument("--all-objects", action="store_true",
                   help="also the symmetric objects (their rotation errors ignore the symmetry)")
    p.add_argument("--iters", type=int, default=3, help="refinement iterations (default 3)")
    p.add_argument("--depth", type=float, default=0.03, help="relative depth error (default 0.03)")
    p.add_argument("--rotation-deg", type=float, default=5.0, help="rotation error (default 5)")
    p.add_argument("--lateral-mm", type=float, default=5.0, help="sideways error (default 5 mm)")
    p.add_argument("--no-oracle", action="store_true",
                   help="skip the stages on the ground-truth feature (feature or heads?)")
    p.add_argument("--batch", type=int, default=16)
    p.add_argument("--seed", type=int, default=0, help="seed of the rotation axes and shifts")
    p.add_argument("--out", default=None, help="output folder (default <checkpoint dir>/refine_<split>)")
    a = p.parse_args(argv)
    from ..checkpoint import CheckpointError
    from ..data.bop import BopError
    from ..fsio import atomic_write_text

    if a.iters < 1:
        p.error("--iters must be >= 1")
    try:
        rep = run(a.checkpoint, a.dataset, a.split, a.scene_ids, a.refs, a.min_visib, a.max_items,
                  a.batch, a.all_objects, iters=a.iters, depth=a.depth, rotation_deg=a.rotation_deg,
                  lateral_mm=a.lateral_mm, seed=a.seed, oracle=not a.no_oracle)
    except (CheckpointError, BopError, FileNotFoundError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    out = Path(a.out) if a.out else Path(a.checkpoint).parent / f"refine_{a.split}"
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out / "refine.json", json.dumps(rep, indent=1))
    text = format_report(rep)
    atomic_write_text(out / "refine.md", text + "\n")
    print(text)
    print(f"\nwrote {out / 'refine.json'}, {out / 'refine.md'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
