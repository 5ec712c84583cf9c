"""Checkpoints: one file that carries the weights and everything needed to use them.

A checkpoint is a ``torch.save`` dict:

* ``model``: the MRPE state dict; ``model_config``: :class:`mrpe_dr.model.MRPEConfig` as a dict;
* ``obj_ids``: the BOP object ids, in the order of the AdaIN embedding rows / ``obj_index``;
* ``n_freqs``, ``feature``: the geometric feature (PE frequencies N, ``pe``/``xyz``);
* ``refs_dir``: the offline references used in training (eval reuses them by default);
* ``dataset``: the training dataset folder; ``config``: the resolved training config;
* ``step``; and for resuming: ``optimizer``, ``scheduler``.

Writes are atomic (temp file + ``os.replace``): a killed job leaves the previous checkpoint.
Loading refuses weights with NaN or inf (:func:`check_finite`): a diverged run's checkpoint is
an error naming the file and the tensor, not wrong poses or a failure deep in the estimator.
"""

from __future__ import annotations

from pathlib import Path

import torch

from .config import from_dict
from .fsio import atomic_open

__all__ = ["save_checkpoint", "load_checkpoint", "build_model", "CheckpointError",
           "check_objects", "check_finite", "first_non_finite", "PRE_OPTION_VALUES"]


class CheckpointError(ValueError):
    """A checkpoint is missing, unreadable, or does not fit the data it is used on."""


def save_checkpoint(path, state: dict) -> Path:
    with atomic_open(path) as f:
        torch.save(state, f)
    return Path(path)


def first_non_finite(state: dict) -> str | None:
    """Key of the first floating-point tensor of ``state`` (a state dict: key -> tensor) that
    holds a NaN or an inf; None when every one is finite (other entries are not looked at)."""
    for k, v in state.items():
        if torch.is_tensor(v) and v.is_floating_point() and not bool(torch.isfinite(v).all()):
            return str(k)
    return None


def check_finite(state: dict, path, what: str = "checkpoint") -> None:
    """Refuse weights with a NaN or an inf: a :class:`CheckpointError` naming ``path`` and the
    first bad tensor of ``state`` (a state dict). For every loader of weights."""
    bad = first_non_finite(state)
    if bad is not None:
        v = state[bad]
        n = int((~torch.isfinite(v)).sum())
        raise CheckpointError(
            f"{what} {path}: weight '{bad}' has {n} non-finite value(s) (NaN or inf) of "
            f"{v.numel()}; the run that wrote it diverged. Use an earlier checkpoint (e.g. "
            f"snapshots/) or train again (resume=false)")


PRE_OPTION_VALUES = {
    ("head", "fc_activation"): "relu",  # the heads were built with ReLU (default now LeakyReLU)
    ("extractor", "class_code"): "relu",  # the class code had a ReLU on the embedding
    ("extractor", "decoder_act"): "relu",  # the decoder convs ended in ReLU
}
"""``model_config`` keys added after checkpoints were first written, with the value that the
network of a checkpoint without the key was built with (so its weights mean what they did)."""


def load_checkpoint(path, map_location="cpu") -> dict:
    """An mrpe_dr checkpoint (see the module docstring) with ``_path`` added; a
    :class:`CheckpointError` naming the file when it is missing, unreadable, not an mrpe_dr
    checkpoint, or its weights are not finite."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint {path} does not exist")
    try:
        ck = torch.load(path, map_location=map_location, weights_only=False)
    except Exception as e:  # noqa: BLE001 - any unpickling error is a bad file
        raise CheckpointError(f"checkpoint {path} could not be read: {e}") from e
    for k in ("model", "model_config", "obj_ids", "n_freqs"):
        if k not in ck:
            raise CheckpointError(f"checkpoint {path}: missing field '{k}' (not an mrpe_dr checkpoint?)")
    if not isinstance(ck["model"], dict):
        raise CheckpointError(f"checkpoint {path}: field 'model' is a {type(ck['model']).__name__}, "
                              f"not a state dict (not an mrpe_dr checkpoint?)")
    check_finite(ck["model"], path)
    ck["_path"] = str(path)
    mc = ck["model_config"]
    for (section, key), value in PRE_OPTION_VALUES.items():
        sub = mc.get(section) if isinstance(mc, dict) else None
        if isinstance(sub, dict) and key not in sub:
            sub[key] = value
    return ck


def build_model(ck: dict, device="cpu"):
    """The MRPE network of a checkpoint, weights loaded, in eval mode."""
    from .model import MRPE, MRPEConfig

    cfg = from_dict(MRPEConfig, ck["model_config"], f"checkpoint {ck.get('_path', '?')}: model_config")
    model = MRPE(cfg)
    model.load_state_dict(ck["model"])
    return model.to(device).eval()


def check_objects(ck: dict, obj_ids, where: str) -> None:
    """Refuse a checkpoint that was not trained on every object of ``obj_ids``."""
    have = [int(o) for o in ck["obj_ids"]]
    missing = sorted(set(int(o) for o in obj_ids) - set(have))
    if missing:
        raise CheckpointError(
            f"checkpoint {ck.get('_path', '?')} was trained on objects {have}, but {where} has "
            f"objects {missing} it does not know; train on this dataset or pass obj_ids=... to "
            f"evaluate only the known ones")
