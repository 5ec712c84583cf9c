"""``python -m mrpe_dr.weights.ship``: make a shipped model from a trained checkpoint.

    python -m mrpe_dr.weights.ship --checkpoint CKPT [--eval-dir DIR ...] [--name procedural9]
        [--dtype fp16|bf16] [--refs DIR] [--objects-seed 0] [--train-command "just ..."]
        [--cpu "CPU the model trained on"] [--out-dir mrpe_dr/weights] [--max-mb 40]

Writes ``<out-dir>/<name>.pt`` (the checkpoint's weights in fp16 (default) or bf16, its model
config, objects, training config, step and training time, and the offline references of
``--refs`` (default: the checkpoint's ``refs_dir``) embedded, so that the model works without a
dataset; readable with ``torch.load(weights_only=True)``; refused above ``--max-mb`` MB) and the
sidecar ``<out-dir>/<name>.json``: ``command`` (this command line), ``train_command``,
``git_commit``, ``config`` (the checkpoint's resolved training config), ``train_minutes`` (the
checkpoint's ``train_time_s``), ``cpu`` (``--cpu``, else this machine's ``/proc/cpuinfo`` model
name), ``sha256`` of the .pt, ``procedural_meshes`` (``objects_seed`` and the sha256 of each
procedural object's mesh, :func:`mrpe_dr.weights.mesh_sha256`) and ``tests``: the
``metrics.json`` of every ``--eval-dir`` (``python -m mrpe_dr.eval`` output folders of this
checkpoint). Both files are written atomically (.pt first, sidecar last). The shipped file is
then checked by loading it back (:func:`mrpe_dr.weights.load_shipped`).

The rule of issue 29: replace a shipped file only when accuracy rises by 10 points or more;
every replacement stays in git history.
"""

from __future__ import annotations

import argparse
import hashlib
import io
import json
import shlex
import subprocess
import sys
from pathlib import Path

import numpy as np
import torch

from ..runs import cpu_name

__all__ = ["ship", "main", "cpu_name", "git_commit", "pack_refs", "ShipError", "DTYPES"]

DTYPES = {"fp16": torch.float16, "bf16": torch.bfloat16}
MAX_MB = 40.0


class ShipError(ValueError):
    """The checkpoint cannot be shipped (message says why)."""


def git_commit(cwd=None) -> str | None:
    """``git rev-parse HEAD`` of the repository (``-dirty`` appended when tracked files are
    modified), None outside a repository."""
    cwd = cwd or Path(__file__).resolve().parents[2]
    try:
        head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=cwd, capture_output=True,
                              text=True, timeout=20)
        if head.returncode:
            return None
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"],
                               cwd=cwd, capture_output=True, text=True, timeout=20)
        return head.stdout.strip() + ("-dirty" if dirty.stdout.strip() else "")
    except (OSError, subprocess.SubprocessError):
        return None


def pack_refs(refs_dir, obj_ids) -> dict:
    """The references folder ``refs_dir`` (``refs.json`` + npz per object) as
    ``{"meta_json": str, "objects": {obj_id: {name: tensor}}}``, loadable with
    ``weights_only=True``; :func:`mrpe_dr.weights.write_refs` writes it back."""
    from ..refs.store import load_refs_meta

    refs_dir = Path(refs_dir)
    meta = load_refs_meta(refs_dir)
    if meta.get("mesh_less"):
        raise ShipError(f"--refs {refs_dir}: mesh-less references (carved surfaces) cannot be "
                        f"shipped; use references rendered from the models")
    objects = {}
    entries = {}
    for o in obj_ids:
        e = meta["objects"].get(str(int(o)))
        if e is None:
            raise ShipError(f"--refs {refs_dir}: object {o} of the checkpoint has no "
                            f"references in {refs_dir / 'refs.json'}")
        e = {k: v for k, v in e.items() if k != "inputs"}  # the training machine's file list
        entries[str(int(o))] = e
        with np.load(refs_dir / e["file"]) as z:
            arrs = {}
            for k in z.files:
                a = z[k]
                if a.dtype.kind in "biuf":
                    arrs[k] = torch.from_numpy(np.ascontiguousarray(a))
                else:
                    arrs[k] = str(a.item() if a.ndim == 0 else a.tolist())
        objects[int(o)] = arrs
    meta = {k: v for k, v in meta.items() if k != "objects"}
    meta["objects"] = entries
    return {"meta_json": json.dumps(meta), "objects": objects}


def _read_metrics(d) -> dict:
    p = Path(d) / "metrics.json"
    if not p.is_file():
        raise ShipError(f"--eval-dir {d}: {p} does not exist (an output folder of "
                        f"`python -m mrpe_dr.eval`)")
    try:
        return json.loads(p.read_text())
    except ValueError as e:
        raise ShipError(f"--eval-dir {d}: {p} is not valid JSON: {e}") from e


def ship(checkpoint, eval_dirs=(), name: str = "procedural9", out_dir=None, dtype: str = "fp16",
         refs=None, objects_seed: int = 0, train_command: str | None = None,
         cpu: str | None = None, max_mb: float = MAX_MB, command: str | None = None) -> dict:
    """Write ``<out_dir>/<name>.pt`` and its sidecar (module docstring); returns the sidecar."""
    from ..checkpoint import CheckpointError, load_checkpoint
    from ..fsio import atomic_write_bytes, atomic_write_text
    from ..synth.procedural import OBJECT_NAMES
    from . import WEIGHTS_DIR, load_shipped, procedural_mesh_hashes

    if dtype not in DTYPES:
        raise ShipError(f"--dtype: expected one of {sorted(DTYPES)}, got {dtype!r}")
    out_dir = Path(out_dir) if out_dir is not None else WEIGHTS_DIR
    try:
        ck = load_checkpoint(checkpoint)  # refuses non-finite weights, naming the file
    except CheckpointError as e:
        raise ShipError(str(e)) from None
    obj_ids = [int(o) for o in ck["obj_ids"]]
    unknown = [o for o in obj_ids if o not in OBJECT_NAMES]
    if unknown:
        raise ShipError(f"--checkpoint {checkpoint}: objects {unknown} are not procedural "
                        f"objects ({sorted(OBJECT_NAMES)}); a shipped model is for the embedded "
                        f"procedural objects")
    tests = {str(d): _read_metrics(d) for d in eval_dirs}
    refs = refs if refs is not None else ck.get("refs_dir")
    if not refs or not (Path(refs) / "refs.json").is_file():
        raise ShipError(f"--refs: the references of the model are needed (embedded in the "
                        f"shipped file); {refs or 'the checkpoint records no refs_dir'} has no "
                        f"refs.json: pass --refs DIR")
    packed = pack_refs(refs, obj_ids)
    to = DTYPES[dtype]
    state = {k: (v.detach().to(to) if v.is_floating_point() else v.detach()).contiguous()
             for k, v in ck["model"].items()}
    from ..checkpoint import first_non_finite

    bad = first_non_finite(state)
    if bad is not None:  # a weight beyond fp16's range (65504)
        raise ShipError(f"--checkpoint {checkpoint}: weight '{bad}' does not fit {dtype} (it "
                        f"becomes inf or NaN); ship it with --dtype bf16")
    cfg = ck.get("config") or {}
    doc = {"model": state, "model_config": ck["model_config"], "obj_ids": obj_ids,
           "n_freqs": int(ck["n_freqs"]), "feature": ck.get("feature", "pe"),
           "dataset": str(ck.get("dataset") or ""), "config": cfg, "step": int(ck.get("step", 0)),
           "train_time_s": float(ck.get("train_time_s", 0.0)), "weights_dtype": dtype,
           "refs": packed}
    pt = out_dir / f"{name}.pt"
    buf = io.BytesIO()
    torch.save(doc, buf)
    data = buf.getvalue()
    mb = len(data) / 1e6
    if mb > max_mb:
        raise ShipError(f"{pt}: {mb:.1f} MB is over the limit of {max_mb:g} MB for a shipped "
                        f"model (issue 29); ship a smaller model (or --dtype fp16)")
    side = {
        "name": name, "file": pt.name, "sha256": hashlib.sha256(data).hexdigest(),
        "size_bytes": len(data), "weights_dtype": dtype,
        "command": command or shlex.join([sys.executable, "-m", "mrpe_dr.weights.ship",
                                          "--checkpoint", str(checkpoint)]),
        "train_command": train_command, "source_checkpoint": str(checkpoint),
        "git_commit": git_commit(), "config": cfg,
        "train_minutes": round(float(ck.get("train_time_s", 0.0)) / 60.0, 2),
        "step": int(ck.get("step", 0)), "cpu": cpu or cpu_name(), "obj_ids": obj_ids,
        "procedural_meshes": {"seed": int(objects_seed), "sha256": {
            str(k): v for k, v in procedural_mesh_hashes(objects_seed, obj_ids).items()}},
        "tests": tests,
    }
    atomic_write_bytes(pt, data)
    atomic_write_text(out_dir / f"{name}.json", json.dumps(side, indent=1) + "\n")
    load_shipped(path=pt)  # the file as a user will load it: every check
    return side


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m mrpe_dr.weights.ship",
                                 description=__doc__.split("\n\n")[0],
                                 epilog=__doc__.split("\n\n", 1)[1],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", required=True, help="the trained checkpoint (e.g. last.pt)")
    ap.add_argument("--eval-dir", action="append", default=[], metavar="DIR",
                    help="an eval output folder (metrics.json) of this checkpoint; repeatable")
    ap.add_argument("--name", default="procedural9")
    ap.add_argument("--out-dir", default=None, help="default: the package's mrpe_dr/weights/")
    ap.add_argument("--dtype", default="fp16", choices=sorted(DTYPES))
    ap.add_argument("--refs", default=None, help="references to embed (default: the checkpoint's)")
    ap.add_argument("--objects-seed", type=int, default=0,
                    help="objects_seed of the procedural objects it was trained on (default 0)")
    ap.add_argument("--train-command", default=None, help="the command that trained it")
    ap.add_argument("--cpu", default=None, help="the CPU it trained on (default: this one's)")
    ap.add_argument("--max-mb", type=float, default=MAX_MB)
    a = ap.parse_args(argv)
    from ..checkpoint import CheckpointError
    from ..refs.store import RefsError

    cmd = shlex.join([sys.executable, "-m", "mrpe_dr.weights.ship",
                      *(argv if argv is not None else sys.argv[1:])])
    try:
        side = ship(a.checkpoint, a.eval_dir, a.name, a.out_dir, a.dtype, a.refs, a.objects_seed,
                    a.train_command, a.cpu, a.max_mb, command=cmd)
    except (ShipError, CheckpointError, RefsError, OSError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    out = Path(a.out_dir) if a.out_dir else Path(__file__).resolve().parent
    print(f"wrote {out / (a.name + '.pt')} ({side['size_bytes'] / 1e6:.1f} MB, {side['weights_dtype']}, "
          f"sha256 {side['sha256'][:16]}...) and {out / (a.name + '.json')}; "
          f"{side['train_minutes']:.0f} training minutes, {len(side['tests'])} test folder(s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
