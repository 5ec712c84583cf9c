"""Fit test: can the extractor fit a fixed training set? Where does capacity bind? (issue 28)

    python bench/fit_test.py --name NAME [--dataset data/demo] [--per-object 256] [--objs 2]
        [--mode none|tail|decoder|extractor] [--width 1.0] [--aug] [--occlusion]
        [--steps 1500 | --minutes M]
        [--lr 1e-3] [--eval-every 250] [--out runs/fit]
    python bench/fit_test.py --name NAME --score-test [--score-items 100]
    python bench/fit_test.py --table [--out runs/fit]

Trains the feature extractor alone (the CPU default network at 128x128, fp32, feature 'pe'
with N = 5) on the feature losses ``lambda (L_G + L_E + L_M)`` over a **fixed** set of training
crops: the first ``--per-object`` instances of each object of ``train_pbr`` (dataset order,
``visib_fract >= 0.2``), cropped around the ground-truth ``bbox_visib`` without jitter, their
ground truth rendered once. ``--aug`` adds the training augmentations (dynamic zoom-in and
colour jitter, seeded per step: the set stays the same instances, the crops vary);
``--occlusion`` adds the training's occlusion paste (another crop of the batch pasted over each
with probability 0.5, seeded per step as the trainer seeds it). AdamW with
warm-up and a cosine over ``--steps`` (or over ``--minutes`` of step time), batch 16.

Every ``--eval-every`` steps and at the end it scores the **training** set itself, in eval mode
(up to 64 instances per object, fixed): per object and per frequency the masked PE L1 of G_q
(``fit`` is what the test measures: the training L1, not a test error), beside the L1 of
predicting 0. The run writes ``<out>/<name>/log.jsonl`` (one line per evaluation) and
``result.json`` (the last evaluation, the arguments, parameter count, steps, seconds, CPU), and
at every evaluation ``state.pt``: a run stopped midway resumes from its last evaluation when it
is started again with the same arguments (``--threads`` may differ);
``--score-test`` scores a run's last saved network on **held-out** images instead: the test
split's crops (``visib_fract >= 0.1``, at most ``--score-items`` drawn with seed 0, as
``eval-features --max-items`` draws them), written to ``<out>/<name>/score_test.json``: what the
fit generalises to, beside what it fits. Per object it gives the fit's pixel-weighted L1 and
eval-features' instance-weighted one (each crop's mean over its pixels, then the mean over
crops). The fit's target is the ground-truth pose as it is, also for the symmetric objects, so
on held-out images their L1 includes the symmetry's ambiguity; compare the asymmetric ones.
``--table`` prints every run of ``--out`` as a markdown table: mean L1 over objects, per
frequency, and per object. Nine objects against one at equal ``--per-object`` (``--objs 2``),
at several set sizes, widths and ``--mode``: the size at which the nine-object fit stops short
of the one-object fit is where capacity binds.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from mrpe_dr.data import bop  # noqa: E402
from mrpe_dr.data.augment import occlusion_paste  # noqa: E402
from mrpe_dr.data.dataset import QueryCropDataset, collate  # noqa: E402
from mrpe_dr.fsio import atomic_open, atomic_write_text  # noqa: E402
from mrpe_dr.geometry.encoding import positional_encoding_image  # noqa: E402
from mrpe_dr.model.extractor import ExtractorConfig, FeatureExtractor  # noqa: E402
from mrpe_dr.model.losses import feature_losses, instance_frequency_l1, per_frequency_l1  # noqa: E402
from mrpe_dr.render import FeatureRenderer  # noqa: E402
from mrpe_dr.runs import cpu_name  # noqa: E402
from mrpe_dr.data.meshes import load_meshes  # noqa: E402
from mrpe_dr.eval.data import sampled_crops  # noqa: E402
from mrpe_dr.train import OptimConfig, lr_factor  # noqa: E402
from mrpe_dr.train.config import AugConfig  # noqa: E402
from mrpe_dr.train.schedule import occlusion_generator  # noqa: E402
from mrpe_dr.train.log import advance_bar, progress_bar  # noqa: E402

N_FREQS = 5
EVAL_PER_OBJECT = 64


def choose_items(ds: QueryCropDataset, obj_ids: list[int], per_object: int) -> list[int]:
    """Indices of the first ``per_object`` instances of each object, in dataset order."""
    chosen, count = [], {o: 0 for o in obj_ids}
    for i, it in enumerate(ds.items):
        o = int(it["obj_id"])
        if count[o] < per_object:
            chosen.append(i)
            count[o] += 1
    return chosen


def scale_widths(w: float) -> dict:
    """Encoder and decoder widths of the CPU default network times ``w``."""
    from mrpe_dr.model.extractor import BACKBONE_PRESETS

    _, widths, dec = BACKBONE_PRESETS["resnet"]
    return dict(widths=tuple(max(1, round(w * x)) for x in widths),
                decoder_widths=tuple(max(1, round(w * x)) for x in dec))


class FixedSet:
    """The fixed training set: crops of ``ds`` at ``idx`` and their rendered ground truth
    (coords (N,3,64,64), amodal (N,1,64,64), modal (N,1,64,64)), and the modal mask at input
    size (``mask_in``, (N,1,128,128), what the occlusion paste cuts out); with ``aug`` the crops (and their
    ground truth) are drawn again per step from the augmenting dataset ``ds_aug``."""

    def __init__(self, ds, ds_aug, idx, renderer, aug: bool):
        self.ds, self.ds_aug, self.idx, self.renderer, self.aug = ds, ds_aug, idx, renderer, aug
        self.fixed = None if aug else self._load(ds, idx, epoch=0)

    def _load(self, ds, idx, epoch: int) -> dict:
        out = []
        for s in range(0, len(idx), 64):
            b = collate([ds[(i, epoch)] if ds.train else ds[i] for i in idx[s:s + 64]])
            gt = self.renderer.render(b["obj_id"], b["R"], b["t"], b["K"], 64, 64)
            out.append({"image": b["image"], "obj_index": b["obj_index"], "coords": gt["coords"],
                        "mask": gt["mask"], "modal": b["mask_visib"] * gt["mask"],
                        "mask_in": b["mask_visib_in"]})
        return {k: torch.cat([o[k] for o in out]) for k in out[0]}

    def batch(self, rows: np.ndarray, step: int) -> dict:
        if self.fixed is not None:
            r = torch.as_tensor(rows)
            return {k: v[r] for k, v in self.fixed.items()}
        return self._load(self.ds_aug, [self.idx[i] for i in rows], epoch=step)


def evaluate(net, data: dict, obj_ids: list[int], per_instance: bool = False) -> dict:
    """Per object: PE L1 per frequency (and of predicting 0) on ``data`` (a FixedSet.fixed);
    with ``per_instance`` also eval-features' instance-weighted mean (``pe_l1_inst``)."""
    net.eval()
    per = {}
    with torch.no_grad():
        G = torch.cat([net(data["image"][s:s + 32], data["obj_index"][s:s + 32])["G"]
                       for s in range(0, len(data["image"]), 32)])
    net.train()
    gt = positional_encoding_image(data["coords"], data["mask"], N_FREQS)
    for j, o in enumerate(obj_ids):
        r = data["obj_index"] == j
        if not bool(r.any()):
            continue
        m = data["modal"][r]
        per[str(o)] = {"pe_l1": [round(float(x), 4) for x in per_frequency_l1(G[r], gt[r], m, N_FREQS)],
                       "pe_l1_zero": [round(float(x), 4) for x in
                                      per_frequency_l1(torch.zeros_like(gt[r]), gt[r], m, N_FREQS)]}
        if per_instance:
            per[str(o)]["n"] = int(r.sum())
            per[str(o)]["pe_l1_inst"] = [round(float(x), 4) for x in
                                         instance_frequency_l1(G[r], gt[r], m, N_FREQS).mean(0)]
    mean = np.mean([p["pe_l1"] for p in per.values()], axis=0)
    return {"per_object": per, "pe_l1": [round(float(x), 4) for x in mean],
            "l1": round(float(mean.mean()), 4)}


STATE_FILE = "state.pt"
# arguments that define a run: a resume with any of them changed would be another run
RUN_ARGS = ("dataset", "objs", "per_object", "mode", "width", "aug", "occlusion", "steps", "minutes",
            "batch", "lr", "eval_every", "seed")
# what a state saved before an argument existed ran with
ARG_DEFAULTS = {"occlusion": False}


def save_state(path: Path, a, net, opt, rng, perm, pos: int, step: int, t_train: float) -> None:
    """Write what a resume needs (network, AdamW, the sampler's generator and permutation, the
    step and the step time so far) atomically to ``path``."""
    with atomic_open(path) as f:
        torch.save({"args": {k: getattr(a, k) for k in RUN_ARGS}, "net": net.state_dict(),
                    "opt": opt.state_dict(), "rng": rng.bit_generator.state, "perm": perm,
                    "pos": pos, "step": step, "train_s": t_train}, f)


def load_state(path: Path, a) -> dict | None:
    """The state a run left at ``path``, or None when there is none; SystemExit naming the
    argument when the state belongs to a run with other arguments."""
    if not path.exists():
        return None
    st = torch.load(path, weights_only=False)
    for k in RUN_ARGS:
        saved = st["args"].get(k, ARG_DEFAULTS.get(k))
        if saved != getattr(a, k):
            raise SystemExit(f"fit-test: {path} belongs to a run with --{k.replace('_', '-')} "
                             f"{saved!r}, not {getattr(a, k)!r}; pick another --name "
                             f"or delete {path.parent}")
    return st


def object_ids(root, objs: str) -> list[int]:
    """``--objs`` as a list (default: every object of the dataset's models_info)."""
    return ([int(x) for x in objs.split(",")] if objs
            else sorted(bop.load_models_info(bop.models_info_path(root))))


def build_net(obj_ids: list[int], mode: str, width: float) -> FeatureExtractor:
    """The CPU default extractor for ``obj_ids`` with ``--mode`` and ``--width``."""
    return FeatureExtractor(ExtractorConfig(n_objects=len(obj_ids), n_freqs=N_FREQS, per_object=mode,
                                            **scale_widths(width)))


def score_test(a) -> int:
    """``--score-test``: run ``a.name``'s last saved network on the test split's crops; writes
    ``score_test.json`` (the step, the crops per object, the per-object L1s and their means)."""
    path = Path(a.out) / a.name / STATE_FILE
    if not path.exists():
        raise SystemExit(f"fit-test: {path} does not exist: run --name {a.name} first")
    st = torch.load(path, weights_only=False)
    ra = st["args"]
    obj_ids = object_ids(ra["dataset"], ra["objs"])
    net = build_net(obj_ids, ra["mode"], ra["width"])
    net.load_state_dict(st["net"])
    if a.threads:
        torch.set_num_threads(a.threads)
    ds, idx = sampled_crops(ra["dataset"], "test", obj_ids, 128, 0.1, max_items=a.score_items)
    data = FixedSet(ds, None, idx, FeatureRenderer(load_meshes(ra["dataset"], obj_ids)), aug=False).fixed
    r = evaluate(net, data, obj_ids, per_instance=True)
    r["pe_l1_inst"] = [round(float(x), 4) for x in
                       np.mean([p["pe_l1_inst"] for p in r["per_object"].values()], axis=0)]
    res = {"name": a.name, "step": st["step"], "split": "test", "items": len(idx), **r}
    atomic_write_text(path.parent / "score_test.json", json.dumps(res, indent=1))
    print(f"{a.name} at step {st['step']}, {len(idx)} test crops: L1 {r['l1']:.4f} per freq "
          + " / ".join(f"{x:.3f}" for x in r["pe_l1"]) + "; per crop "
          + " / ".join(f"{x:.3f}" for x in r["pe_l1_inst"]) + f" -> {path.parent / 'score_test.json'}")
    return 0


def run(a) -> int:
    if a.threads:
        torch.set_num_threads(a.threads)
    torch.manual_seed(a.seed)
    root = a.dataset
    obj_ids = object_ids(root, a.objs)
    renderer = FeatureRenderer(load_meshes(root, obj_ids))
    ds = QueryCropDataset(root, "train_pbr", obj_ids, min_visib_fract=0.2, train=False)
    ds_aug = QueryCropDataset(root, "train_pbr", obj_ids, min_visib_fract=0.2, train=True, seed=a.seed)
    idx = choose_items(ds, obj_ids, a.per_object)
    counts = {o: sum(1 for i in idx if int(ds.items[i]["obj_id"]) == o) for o in obj_ids}
    print(f"fit-test {a.name}: {len(idx)} crops ({counts}), mode {a.mode}, width {a.width}, "
          f"aug {a.aug}, occlusion {a.occlusion}", flush=True)
    data = FixedSet(ds, ds_aug, idx, renderer, a.aug)
    ev_rows = [i for j, o in enumerate(obj_ids)
               for i in [k for k, g in enumerate(idx) if int(ds.items[g]["obj_id"]) == o][:EVAL_PER_OBJECT]]
    ev = data.fixed if data.fixed is not None else data._load(ds, idx, 0)
    ev = {k: v[torch.as_tensor(ev_rows)] for k, v in ev.items()}
    net = build_net(obj_ids, a.mode, a.width)
    n_params = sum(p.numel() for p in net.parameters())
    opt = torch.optim.AdamW(net.parameters(), lr=a.lr, weight_decay=1e-4)
    ocfg = OptimConfig(lr=a.lr, steps=a.steps, warmup_steps=50)
    out = Path(a.out) / a.name
    out.mkdir(parents=True, exist_ok=True)
    log = out / "log.jsonl"
    rng = np.random.default_rng(a.seed)
    perm, pos, step, t_train = rng.permutation(len(idx)), 0, 0, 0.0
    state, last = load_state(out / STATE_FILE, a), {}
    if state is None:
        log.write_text("")
    else:
        net.load_state_dict(state["net"])
        opt.load_state_dict(state["opt"])
        rng.bit_generator.state = state["rng"]
        perm, pos, step, t_train = state["perm"], state["pos"], state["step"], state["train_s"]
        keep = [ln for ln in log.read_text().splitlines() if ln and json.loads(ln)["step"] <= step]
        atomic_write_text(log, "".join(ln + "\n" for ln in keep))
        last = json.loads(keep[-1]) if keep else {}
        print(f"{a.name}: resumed at step {step} ({t_train / 60:.1f} min) from {out / STATE_FILE}",
              flush=True)
    budget = 60.0 * a.minutes

    def done() -> bool:
        return step >= a.steps or (budget > 0 and t_train >= budget)

    bar = progress_bar(a.steps, step, budget, t_train, f"fit {a.name}")
    try:
        while not done():
            t0 = time.perf_counter()
            if pos + a.batch > len(perm):
                perm, pos = rng.permutation(len(idx)), 0
            rows = perm[pos:pos + a.batch] if len(perm) >= a.batch else rng.choice(len(idx), a.batch)
            pos += a.batch
            b = data.batch(rows, step)
            f = lr_factor(ocfg, step, t_train / budget if budget > 0 else None)
            for g in opt.param_groups:
                g["lr"] = a.lr * f
            image, modal = b["image"], b["modal"]
            if a.occlusion:  # as the trainer does it (one rank): another crop over half the queries
                image, modal, _ = occlusion_paste(image, b["mask_in"], modal, occlusion_generator(a.seed, step),
                                                  prob=AugConfig().occlusion_prob)
            o = net(image, b["obj_index"])
            G_gt = positional_encoding_image(b["coords"], b["mask"], N_FREQS)
            L_G, L_E, L_M = feature_losses(o["G"], o["E"], o["mask_visib"], o["mask"], G_gt, modal, b["mask"])
            opt.zero_grad(set_to_none=True)
            (20.0 * (L_G + L_E + L_M)).backward()
            gn = torch.nn.utils.clip_grad_norm_(net.parameters(), 10.0)
            opt.step()
            step += 1
            t_train += time.perf_counter() - t0
            advance_bar(bar, budget, t_train)
            if step % 10 == 0:
                bar.set_postfix(L_G=f"{float(L_G.detach()):.3f}", min=f"{t_train / 60:.1f}")
            if step % a.eval_every == 0 or done():
                r = evaluate(net, ev, obj_ids)
                last = {"step": step, "train_s": round(t_train, 1), "lr": a.lr * f,
                        "L_G_batch": round(float(L_G.detach()), 4), "grad_norm": round(float(gn), 3), **r}
                with open(log, "a") as fh:
                    fh.write(json.dumps(last) + "\n")
                save_state(out / STATE_FILE, a, net, opt, rng, perm, pos, step, t_train)
                bar.write(f"{a.name} step {step} ({t_train / 60:.1f} min): L1 {r['l1']:.4f} per freq "
                          + " / ".join(f"{x:.3f}" for x in r["pe_l1"]), file=sys.stdout)
                sys.stdout.flush()  # a log file must show it now, not at exit
    finally:
        bar.close()
    result = {"name": a.name, "args": vars(a), "obj_ids": obj_ids, "counts": counts,
              "n_params": n_params, "cpu": cpu_name(), "torch": torch.__version__, **last}
    atomic_write_text(out / "result.json", json.dumps(result, indent=1))
    print(f"wrote {out / 'result.json'}")
    return 0


def table(root: Path) -> str:
    """Markdown table of every run's result.json under ``root``."""
    rows = []
    for p in sorted(root.glob("*/result.json")):
        r = json.loads(p.read_text())
        a = r["args"]
        per = " ".join(f"{o}:{np.mean(v['pe_l1']):.3f}" for o, v in r["per_object"].items())
        aug = ("yes" if a["aug"] else "no") + (" + occlusion" if a.get("occlusion") else "")
        rows.append(f"| {r['name']} | {len(r['obj_ids'])} | {a['per_object']} | {a['mode']} | {a['width']} | "
                    f"{aug} | {r['n_params'] / 1e6:.2f} | {r['step']} | "
                    f"{r['train_s'] / 60:.1f} | **{r['l1']:.4f}** | "
                    + " / ".join(f"{x:.3f}" for x in r["pe_l1"]) + f" | {per} |")
    head = ("| run | objects | crops / object | mode | width | aug | params (M) | steps | min | "
            "train PE L1 | per frequency 2^0..2^4 | per object |\n|---|---|---|---|---|---|---|---|---|---|---|---|")
    return head + "\n" + "\n".join(rows)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter,
                                epilog=__doc__.split("\n\n", 2)[2])
    p.add_argument("--name", help="run name (folder under --out)")
    p.add_argument("--dataset", default="data/demo", help="BOP dataset with train_pbr")
    p.add_argument("--objs", default="", help="comma-separated object ids (default: all)")
    p.add_argument("--per-object", type=int, default=256, help="training crops per object")
    p.add_argument("--mode", default="none", choices=["none", "tail", "decoder", "extractor"],
                   help="model.extractor.per_object")
    p.add_argument("--width", type=float, default=1.0, help="encoder and decoder width multiplier")
    p.add_argument("--aug", action="store_true", help="dynamic zoom-in and colour jitter per step")
    p.add_argument("--occlusion", action="store_true",
                   help="the training's occlusion paste per step (probability 0.5)")
    p.add_argument("--steps", type=int, default=1500, help="training steps (the cosine's length)")
    p.add_argument("--minutes", type=float, default=0.0, help="budget of step time (0: --steps)")
    p.add_argument("--batch", type=int, default=16)
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--eval-every", type=int, default=250)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=0,
                   help="torch threads (0: torch's default); 1 lets two runs share 2 cores "
                        "without waiting on each other's OpenMP barriers")
    p.add_argument("--out", default="runs/fit")
    p.add_argument("--table", action="store_true", help="print the table of the runs in --out")
    p.add_argument("--score-test", action="store_true",
                   help="score run --name's last saved network on the test split's crops")
    p.add_argument("--score-items", type=int, default=100,
                   help="at most this many test crops, drawn with seed 0 (0: all)")
    a = p.parse_args(argv)
    if a.table:
        print(table(Path(a.out)))
        return 0
    if not a.name:
        p.error("--name is required (or --table)")
    return score_test(a) if a.score_test else run(a)


if __name__ == "__main__":
    sys.exit(main())
