"""A checkpoint with NaN / inf weights is refused by its loader, naming the file and the tensor
(issue 29), instead of a failure deep in the estimator ("R has non-finite values")."""

import pytest
import torch

from mrpe_dr.checkpoint import CheckpointError, check_finite, first_non_finite, load_checkpoint


def _poisoned(src, dst, value: float, n_bad: int = 2) -> list[str]:
    """Copy the checkpoint ``src`` to ``dst`` with ``value`` written into one element of each of
    its floating-point weights number 3, 4, ... (``n_bad`` of them); returns their keys."""
    ck = torch.load(src, weights_only=False)
    keys = [k for k, v in ck["model"].items() if v.is_floating_point()][3:3 + n_bad]
    for k in keys:
        ck["model"][k].view(-1)[-1] = value
    torch.save(ck, dst)
    return keys


@pytest.mark.parametrize("value", [float("nan"), float("inf"), float("-inf")])
def test_load_checkpoint_refuses_non_finite_weights(tiny_ckpt, tmp_path, value):
    bad = tmp_path / "diverged.pt"
    keys = _poisoned(tiny_ckpt, bad, value)
    with pytest.raises(CheckpointError) as e:
        load_checkpoint(bad)
    msg = str(e.value)
    assert str(bad) in msg and f"weight '{keys[0]}'" in msg, msg  # the first bad tensor
    assert keys[1] not in msg and "non-finite" in msg
    load_checkpoint(tiny_ckpt)  # the finite original loads


def test_first_non_finite_looks_at_floating_point_tensors_only():
    sd = {"n": torch.tensor(3), "a": torch.ones(2), "h": torch.tensor([1.0, float("inf")]).half(),
          "b": torch.tensor([float("nan")])}
    assert first_non_finite(sd) == "h"
    assert first_non_finite({"n": torch.tensor(3), "a": torch.ones(2), "x": "text"}) is None
    with pytest.raises(CheckpointError, match=r"weights\.pt: weight 'h' has 1 non-finite"):
        check_finite(sd, "weights.pt", what="pretrained weights")


def test_eval_of_a_nan_checkpoint_is_one_clean_error(tiny_ds, tiny_ckpt, tmp_path, run_eval):
    bad = tmp_path / "nan.pt"
    keys = _poisoned(tiny_ckpt, bad, float("nan"), n_bad=1)
    rc, err = run_eval("--dataset", tiny_ds["root"], "--checkpoint", bad, "--out", tmp_path / "ev",
                       "max_images=1", "n_overlays=0", "vsd=false")
    assert rc == 2 and "Traceback" not in err, err
    lines = [l for l in err.splitlines() if l.startswith("error: ")]  # one clean line
    assert len(lines) == 1 and str(bad) in lines[0] and keys[0] in lines[0], err
