"""The paper's ablations on the CPU demo benchmark, one by one, and their table.

    python bench/ablations.py run NAME [key=value ...]   # just ablation NAME
    python bench/ablations.py table [NAME ...]          # just ablation-table

``run`` trains ``configs/ablations/train_NAME.yaml`` (the ``just demo`` schedule with one change;
extra ``key=value`` overrides go to the trainer, e.g. ``optim.steps=2400``) into
``runs/ablations/NAME``, then evaluates it like the demo (ground-truth boxes, VSD off) on the
LM-like scene 1 and the LM-O-like scene 2 (``NAME_eval_s1``, ``NAME_eval_s2``) and measures its
feature quality (``python -m mrpe_dr.eval.features``, ``NAME_features``). Every stage resumes.
The ``refs_m1`` / ``refs_m8`` ablations first render their references (``runs/demo/refs_M1``,
``_M8``) when missing. The baseline is the demo run itself (``runs/demo``: ``just demo``; its
feature report is made on demand by ``table``).

``table`` prints one markdown row per run (baseline first): ADD(-S) 0.1d and AUC on both scenes,
median translation error (mm, all targets) and median rotation error (degrees, asymmetric objects
only) on scene 1, and from the feature report the median coordinate error (% of the diameter), the
share of pixels within 0.1 d and the modal-mask IoU.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
from mrpe_dr.demo import eval_argv  # noqa: E402
DATA = "data/demo"
ABL = Path("runs/ablations")
BASE = Path("runs/demo")
NAMES = sorted(p.stem.removeprefix("train_") for p in (ROOT / "configs/ablations").glob("train_*.yaml"))


def _py(*args: str) -> None:
    cmd = [sys.executable, *args]
    print("+", " ".join(cmd), flush=True)
    subprocess.run(cmd, cwd=ROOT, check=True)


def run(name: str, overrides: list[str]) -> None:
    cfg = ROOT / "configs/ablations" / f"train_{name}.yaml"
    if not cfg.exists():
        sys.exit(f"unknown ablation {name!r}: no {cfg.relative_to(ROOT)} (have {', '.join(NAMES)})")
    if not (ROOT / DATA / "models").exists():
        sys.exit(f"{DATA} is missing: run `just demo` first (it makes the data and the baseline)")
    for m in (1, 8):
        refs = BASE / f"refs_M{m}"
        if name == f"refs_m{m}" and not (ROOT / refs / "refs.json").exists():
            _py("-m", "mrpe_dr.refs", "--config", "configs/refs.yaml", f"dataset={DATA}",
                f"num_refs={m}", f"out={refs}")
    out = ABL / name
    _py("-m", "mrpe_dr.train", "--config", str(cfg.relative_to(ROOT)), f"out={out}", *overrides)
    for s in (1, 2):
        _py("-m", "mrpe_dr.eval", *eval_argv(DATA, out / "last.pt", f"{out}_eval_s{s}", s))
    _py("-m", "mrpe_dr.eval.features", "--checkpoint", str(out / "last.pt"), "--dataset", DATA,
        "--out", f"{out}_features")


def _rot_deg(R1: np.ndarray, R2: np.ndarray) -> float:
    c = (np.trace(R1.T @ R2) - 1) / 2
    return float(np.degrees(np.arccos(np.clip(c, -1, 1))))


def pose_errors(eval_dir: Path) -> tuple[float, float]:
    """(median translation error mm over all targets, median rotation error deg over the
    asymmetric objects) of an eval folder's results.csv against the dataset's ground truth
    (one instance per object and image, as in the demo test scenes)."""
    sys.path.insert(0, str(ROOT))
    from mrpe_dr.data import bop

    root = ROOT / DATA
    infos = bop.load_models_info(bop.models_info_path(root))
    rows, _ = bop.load_results_csv(ROOT / eval_dir / "results.csv")
    gts = {}
    te, re = [], []
    for r in rows:
        s = int(r["scene_id"])
        if s not in gts:
            gts[s] = bop.load_scene_gt(bop.scene_gt_path(root, "test", s))
        cand = [g for g in gts[s].get(int(r["im_id"]), []) if g["obj_id"] == r["obj_id"]]
        if len(cand) != 1:
            continue
        g = cand[0]
        t_e = np.asarray(r["t"], float).reshape(3)
        t_g = np.asarray(g["cam_t_m2c"], float).reshape(3)
        # results rows and GT are in BOP mm on disk; the loaders give metres
        te.append(1000.0 * np.linalg.norm(t_e - t_g))
        info = infos[r["obj_id"]]
        if not info.get("symmetries_discrete") and not info.get("symmetries_continuous"):
            re.append(_rot_deg(np.asarray(r["R"], float).reshape(3, 3), np.asarray(g["cam_R_m2c"], float)))
    return (float(np.median(te)) if te else float("nan"), float(np.median(re)) if re else float("nan"))


def _metrics(d: Path) -> dict:
    p = ROOT / d / "metrics.json"
    return json.loads(p.read_text()) if p.exists() else {}


def table(names: list[str]) -> str:
    runs = [("baseline (demo)", BASE / "eval_lm", BASE / "eval_lmo", BASE / "features_test", BASE / "train")]
    for n in names or NAMES:
        runs.append((n, Path(f"{ABL / n}_eval_s1"), Path(f"{ABL / n}_eval_s2"), Path(f"{ABL / n}_features"),
                     ABL / n))
    lines = ["| run | steps | LM ADD(-S) 0.1d | LM AUC | LM-O ADD(-S) 0.1d | LM-O AUC | LM t err (mm) | "
             "LM R err (deg, asym.) | coord err (% d) | px within 0.1 d (%) | IoU modal |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for label, e1, e2, feat, train in runs:
        m1, m2 = _metrics(e1), _metrics(e2)
        if not m1:
            continue
        ck = ROOT / train / "last.pt"
        if not (ROOT / feat / "features.json").exists() and ck.exists():
            _py("-m", "mrpe_dr.eval.features", "--checkpoint", str(train / "last.pt"), "--dataset", DATA,
                "--out", str(feat))
        f = json.loads((ROOT / feat / "features.json").read_text())["all"] if (ROOT / feat / "features.json").exists() else {}
        steps = "?"
        log = ROOT / train / "log.jsonl"
        if log.exists():
            last = log.read_text().strip().splitlines()[-1]
            steps = json.loads(last).get("step", "?")
        t_err, r_err = pose_errors(e1)

        def pct(m, k):
            return f"{100 * m[k]:.1f}" if k in m else "-"
        lines.append(f"| {label} | {steps} | {pct(m1, 'add_s_0.1d')} | {pct(m1, 'add_s_auc')} | "
                     f"{pct(m2, 'add_s_0.1d')} | {pct(m2, 'add_s_auc')} | {t_err:.1f} | {r_err:.1f} | "
                     f"{f.get('coord_err_rel', float('nan')):.1f} | {f.get('pix_within_10pct', float('nan')):.1f} | "
                     f"{f.get('iou_visib', float('nan')):.1f} |")
    return "\n".join(lines)


def main(argv: list[str]) -> int:
    if not argv or "-h" in argv or "--help" in argv or argv[0] not in ("run", "table"):
        print(__doc__ + "\nablations: " + ", ".join(NAMES))
        return 0 if argv and ("-h" in argv or "--help" in argv) else 2
    if argv[0] == "run":
        if len(argv) < 2:
            sys.exit("usage: python bench/ablations.py run NAME [key=value ...]")
        run(argv[1], argv[2:])
        return 0
    print(table(argv[1:]))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
