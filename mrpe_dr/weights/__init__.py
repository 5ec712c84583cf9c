"""Shipped models (issue 29 item 1): weights that come with the package, checked before use.

A shipped model ``NAME`` is two files in this folder:

* ``NAME.pt``: a ``torch.save`` dict readable with ``torch.load(weights_only=True)`` (tensors,
  strings, numbers, lists and dicts only): the fields of an mrpe_dr checkpoint
  (:mod:`mrpe_dr.checkpoint`: ``model`` (weights stored in fp16 or bf16), ``model_config``,
  ``obj_ids``, ``n_freqs``, ``feature``, ``config``, ``step``, ``train_time_s``, ...) and the
  offline references it is meant to be used with (``refs``: ``meta_json``, the references'
  ``refs.json`` as a string, and ``objects``: ``{obj_id: {array name: tensor}}``), so that it
  works on a fresh clone without a dataset;
* ``NAME.json``: the sidecar: how it was made (``command``, ``git_commit``, ``config``,
  ``train_minutes``, ``cpu``), ``sha256`` of ``NAME.pt``, the test numbers, and
  ``procedural_meshes``: ``{"seed", "sha256": {obj_id: hash}}``, the hash of each embedded
  procedural object (:func:`mesh_sha256`) the model was trained on.

:func:`load_shipped` checks all of it: the file's sha256 against the sidecar (a mismatch names
the file, the expected and the actual hash), finite weights
(:func:`mrpe_dr.checkpoint.check_finite`), and that :func:`mrpe_dr.synth.procedural_objects`
still generates bit-identical meshes (a model is refused, naming the objects that differ, when
the generator changed). It returns a normal checkpoint dict (float32 weights) for
:func:`mrpe_dr.checkpoint.build_model`; :func:`write_checkpoint` writes one as a checkpoint file
(for ``init_from`` or ``--checkpoint``) and :func:`materialize` does that once into the cache
(``~/.cache/mrpe_dr``, or ``$MRPE_DR_CACHE``) with the references and the objects' BOP
``models/`` folder beside it, for ``python -m mrpe_dr.predict``'s defaults.

Make one with ``python -m mrpe_dr.weights.ship --checkpoint CKPT`` (``just ship-model``).
"""

from __future__ import annotations

import functools
import hashlib
import json
import os
from pathlib import Path

import numpy as np
import torch

from ..checkpoint import CheckpointError, check_finite
from ..runs import file_sha256  # noqa: F401 - re-exported: the sidecar hash is this one

__all__ = ["ShippedModelError", "WEIGHTS_DIR", "DEFAULT_NAME", "shipped_path", "sidecar_path",
           "has_shipped", "load_shipped", "mesh_sha256", "procedural_mesh_hashes",
           "check_meshes", "file_sha256", "write_checkpoint", "write_refs", "materialize",
           "procedural_models_dir", "cache_dir", "read_sidecar", "NO_SHIPPED_HINT"]

WEIGHTS_DIR = Path(__file__).resolve().parent
DEFAULT_NAME = "procedural9"
NO_SHIPPED_HINT = ("make one with `just ship-model --checkpoint CKPT` (python -m "
                   "mrpe_dr.weights.ship) from a trained checkpoint, e.g. runs/bench_long/train/last.pt")


class ShippedModelError(CheckpointError):
    """A shipped model is absent, damaged, or does not fit the procedural objects of this
    version."""


def shipped_path(name: str = DEFAULT_NAME) -> Path:
    return WEIGHTS_DIR / f"{name}.pt"


def sidecar_path(name: str = DEFAULT_NAME) -> Path:
    return WEIGHTS_DIR / f"{name}.json"


def has_shipped(name: str = DEFAULT_NAME) -> bool:
    """Whether this version carries the shipped model ``name`` (its ``.pt`` file)."""
    return shipped_path(name).is_file()




# ----------------------------------------------------------------------------------------------
# the procedural objects' meshes
# ----------------------------------------------------------------------------------------------

def mesh_sha256(vertices, faces) -> str:
    """sha256 of a mesh as :func:`mrpe_dr.synth.procedural_objects` generates it: the vertices
    rounded to whole micrometres as little-endian int64 (C order), then the faces as
    little-endian int64. Micrometres, not the float64 bits: numpy's sin / cos / exp differ in
    the last bits between CPUs (its AVX-512 kernels are not its AVX2 ones), which moves a vertex
    by ~1e-17 m; a generator change moves them by far more than 1 um."""
    h = hashlib.sha256()
    um = np.rint(np.asarray(vertices, dtype=np.float64) * 1e6)
    h.update(np.ascontiguousarray(um, dtype="<i8").tobytes())
    h.update(np.ascontiguousarray(faces, dtype="<i8").tobytes())
    return h.hexdigest()


@functools.lru_cache(maxsize=8)
def _mesh_hashes(seed: int, ids: tuple) -> tuple:
    from ..synth.procedural import procedural_objects

    objs = procedural_objects(int(seed), list(ids) if ids else None)
    return tuple((int(o), mesh_sha256(ob.mesh.vertices, ob.mesh.faces)) for o, ob in objs.items())


def procedural_mesh_hashes(seed: int = 0, obj_ids=None) -> dict[int, str]:
    """``{obj_id: mesh_sha256}`` of the embedded procedural objects (all nine by default) that
    this version generates with ``objects_seed = seed`` (cached per process: ~5 s)."""
    ids = tuple(sorted(int(o) for o in obj_ids)) if obj_ids is not None else ()
    return dict(_mesh_hashes(int(seed), ids))


def check_meshes(recorded: dict, seed: int, where) -> None:
    """Refuse a model whose procedural objects (``recorded``: ``{obj_id: sha256}``) are not
    bit-identical to the ones this version generates: a :class:`ShippedModelError` naming them."""
    from ..synth.procedural import OBJECT_NAMES

    rec = {int(k): str(v) for k, v in recorded.items()}
    unknown = sorted(o for o in rec if o not in OBJECT_NAMES)
    now = procedural_mesh_hashes(seed, [o for o in rec if o in OBJECT_NAMES])
    differ = sorted(o for o in now if now[o] != rec[o])
    if differ or unknown:
        names = ", ".join([f"{o} ({OBJECT_NAMES[o]})" for o in differ]
                          + [f"{o} (no such procedural object)" for o in unknown])
        raise ShippedModelError(
            f"shipped model {where} was trained on procedural objects (objects_seed {seed}) "
            f"that this version no longer generates bit-identically: object(s) {names} differ "
            f"(mrpe_dr/synth/procedural.py changed). The model is refused; train a new one on "
            f"these objects (`just demo --from-scratch`, or ship a new model)")


# ----------------------------------------------------------------------------------------------
# loading
# ----------------------------------------------------------------------------------------------

def _no_model(path: Path) -> ShippedModelError:
    return ShippedModelError(f"no shipped model in this version: {path} does not exist; "
                             f"{NO_SHIPPED_HINT}")


def read_sidecar(path) -> dict:
    path = Path(path)
    side = path.with_suffix(".json")
    if not side.is_file():
        raise ShippedModelError(f"shipped model {path}: its sidecar {side} is missing (written "
                                f"by `just ship-model` beside the .pt)")
    try:
        meta = json.loads(side.read_text())
    except ValueError as e:
        raise ShippedModelError(f"shipped model sidecar {side}: not valid JSON: {e}") from e
    for k in ("sha256", "procedural_meshes"):
        if k not in meta:
            raise ShippedModelError(f"shipped model sidecar {side}: missing field '{k}'")
    return meta


def load_shipped(name: str = DEFAULT_NAME, path=None, check_mesh_hashes: bool = True) -> dict:
    """The shipped model ``name`` (or the file ``path``, its sidecar beside it) as a checkpoint
    dict usable by :func:`mrpe_dr.checkpoint.build_model` (float32 weights), with ``_path``,
    ``shipped`` (the sidecar) and ``refs`` (the embedded references, or None) added.

    Raises :class:`ShippedModelError`: no such file ("no shipped model in this version"), the
    sidecar missing, the sha256 not the sidecar's, an unreadable file, non-finite weights, or
    procedural objects that differ from the ones it was trained on."""
    path = Path(path) if path is not None else shipped_path(name)
    if not path.is_file():
        raise _no_model(path)
    meta = read_sidecar(path)
    actual = file_sha256(path)
    if actual != meta["sha256"]:
        raise ShippedModelError(f"shipped model {path}: sha256 mismatch: the sidecar "
                                f"{path.with_suffix('.json')} expects {meta['sha256']}, the file "
                                f"has {actual} (damaged or replaced without its sidecar; "
                                f"restore it with git, or ship it again)")
    try:
        ck = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # noqa: BLE001 - any unpickling error is a bad file
        raise ShippedModelError(f"shipped model {path} could not be read with "
                                f"torch.load(weights_only=True): {e}") from e
    for k in ("model", "model_config", "obj_ids", "n_freqs"):
        if not isinstance(ck, dict) or k not in ck:
            raise ShippedModelError(f"shipped model {path}: missing field '{k}'")
    try:
        check_finite(ck["model"], path, what="shipped model")
    except CheckpointError as e:
        raise ShippedModelError(str(e)) from None
    ck["model"] = {k: (v.float() if torch.is_tensor(v) and v.is_floating_point() else v)
                   for k, v in ck["model"].items()}
    if check_mesh_hashes:
        pm = meta["procedural_meshes"]
        check_meshes(pm.get("sha256", {}), int(pm.get("seed", 0)), path)
    ck.setdefault("refs", None)
    ck["refs_dir"] = None  # the training machine's folder; see write_refs / materialize
    ck["shipped"] = meta
    ck["_path"] = str(path)
    return ck


# ----------------------------------------------------------------------------------------------
# turning it into files: a checkpoint, its references, the objects' models
# ----------------------------------------------------------------------------------------------

def write_checkpoint(ck: dict, path, refs_dir=None) -> Path:
    """A normal mrpe_dr checkpoint file (float32 weights) of the loaded shipped model ``ck``,
    for ``init_from=`` or ``--checkpoint``; ``refs_dir``: its references folder (atomic)."""
    from ..checkpoint import save_checkpoint

    st = {k: v for k, v in ck.items() if not k.startswith("_") and k not in ("refs", "shipped")}
    st["refs_dir"] = str(refs_dir) if refs_dir is not None else None
    st["shipped_from"] = ck.get("_path")
    return save_checkpoint(path, st)


def write_refs(refs: dict, out_dir) -> Path:
    """Write embedded references (``{"meta_json", "objects"}``) as a references folder
    (``refs.json`` + ``refs/obj_XXXXXX.npz``) that :func:`mrpe_dr.refs.render_refs.load_refs`
    reads; refs.json last, each file atomically."""
    from ..fsio import atomic_write_npz, atomic_write_text

    out_dir = Path(out_dir)
    meta = json.loads(refs["meta_json"])
    for oid, arrs in refs["objects"].items():
        entry = meta["objects"][str(int(oid))]
        atomic_write_npz(out_dir / entry["file"], {
            k: (v.numpy() if torch.is_tensor(v) else np.asarray(v)) for k, v in arrs.items()})
    atomic_write_text(out_dir / "refs.json", json.dumps(meta, indent=1))
    return out_dir


def cache_dir() -> Path:
    """Where materialised shipped models and generated models folders go: ``$MRPE_DR_CACHE``,
    else ``$XDG_CACHE_HOME/mrpe_dr``, else ``~/.cache/mrpe_dr``."""
    if os.environ.get("MRPE_DR_CACHE"):
        return Path(os.environ["MRPE_DR_CACHE"])
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "mrpe_dr"


def procedural_models_dir(seed: int = 0, cache=None) -> Path:
    """The BOP ``models/`` folder of the nine procedural objects (``objects_seed = seed``), as
    the demo's synthesizer writes it (:func:`mrpe_dr.synth.procedural.export_models`),
    generated once into the cache."""
    from ..synth.procedural import export_models, procedural_objects

    root = Path(cache or cache_dir()) / "procedural_models" / f"seed{int(seed)}"
    models = root / "models"
    stamp = root / "hashes.json"
    want = {str(k): v for k, v in procedural_mesh_hashes(seed).items()}
    if models.is_dir() and stamp.is_file():
        try:
            if json.loads(stamp.read_text()) == want:
                return models
        except ValueError:
            pass
    from ..fsio import atomic_write_text

    export_models(procedural_objects(int(seed)), root)
    atomic_write_text(stamp, json.dumps(want, indent=1))
    return models


@functools.lru_cache(maxsize=4)
def _materialize(path: str, cache: str) -> tuple[str, str | None]:
    p = Path(path)
    sha = read_sidecar(p)["sha256"]
    root = Path(cache) / p.stem / sha[:16]
    ckpt, done = root / "checkpoint.pt", root / "done.json"
    ck = load_shipped(path=p)  # every check, even when the cache is there
    seed = int(ck["shipped"]["procedural_meshes"].get("seed", 0))
    models = procedural_models_dir(seed, cache)
    if not (ckpt.is_file() and done.is_file()):
        from ..fsio import atomic_write_text

        refs_dir = None
        if ck.get("refs"):
            refs_dir = write_refs(ck["refs"], root / "refs")
        write_checkpoint(ck, ckpt, refs_dir)
        atomic_write_text(done, json.dumps({"sha256": sha, "source": str(p)}))
    return str(ckpt), str(models)


def materialize(name: str = DEFAULT_NAME, path=None, cache=None) -> tuple[Path, Path]:
    """``(checkpoint file, models folder)`` of the shipped model, written once into the cache
    (after every check of :func:`load_shipped`): the float32 checkpoint with its embedded
    references beside it (``refs_dir``), and the procedural objects' BOP ``models/`` folder."""
    path = Path(path) if path is not None else shipped_path(name)
    if not path.is_file():
        raise _no_model(path)
    ck, models = _materialize(str(path.resolve()), str(Path(cache or cache_dir()).resolve()))
    return Path(ck), Path(models)
