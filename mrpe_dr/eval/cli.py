"""The command line of ``python -m mrpe_dr.eval``."""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from ..config import ConfigError, add_config_args, load_config
from ..data import bop
from ..runs import RunError, cli_call
from .config import DESCRIPTION, EvalConfig, EvalError
from .runner import run


_FLAGS = ("dataset", "split", "checkpoint", "results", "out", "detections", "method", "refs_dir")


def default_config() -> str | None:
    """configs/eval.yaml of the checkout, where there is one (the defaults of eval and predict)."""
    p = Path(__file__).resolve().parents[2] / "configs" / "eval.yaml"
    return str(p) if p.is_file() else None


def main(argv: list[str] | None = None) -> int:
    from ..checkpoint import CheckpointError

    parser = argparse.ArgumentParser(prog="python -m mrpe_dr.eval", description=DESCRIPTION)
    g = parser.add_argument_group("main options (same as the config keys of that name)")
    g.add_argument("--dataset", help="BOP dataset root")
    g.add_argument("--split", help="split folder (default: test)")
    g.add_argument("--checkpoint", help="model mode: the checkpoint to run")
    g.add_argument("--results", help="results mode: the BOP results CSV to score")
    g.add_argument("--out", help="output folder")
    g.add_argument("--detections", help="detections json (default: ground-truth boxes)")
    g.add_argument("--method", choices=("mrpe", "pnp"), help="mrpe (default) or pnp baseline")
    g.add_argument("--refs-dir", dest="refs_dir", help="references (default: the checkpoint's)")
    add_config_args(parser, EvalConfig, default_config=default_config())
    args = parser.parse_args(argv)
    try:
        from ..refs.store import RefsError
    except ImportError:  # pragma: no cover
        RefsError = EvalError  # noqa: N806
    t0 = time.time()
    cfg = None

    def go():
        nonlocal cfg
        cfg = load_config(EvalConfig, args.config, args.overrides)
        for k in _FLAGS:
            v = getattr(args, k)
            if v is not None:
                setattr(cfg, k, v)
        try:
            cfg.validate()
        except ValueError as e:
            raise ConfigError(f"command line: {e}") from e
        return run(cfg)

    rc, m = cli_call(go, (ConfigError, EvalError, bop.BopError, CheckpointError, RefsError,
                          RunError), "eval")
    if rc:
        return rc
    vsd = "n/a" if m["ar_vsd"] is None else f"{100 * m['ar_vsd']:.1f}"
    print(f"{cfg.out}: AR {100 * m['ar']:.1f} (VSD {vsd}, MSSD {100 * m['ar_mssd']:.1f}, "
          f"MSPD {100 * m['ar_mspd']:.1f}), ADD(-S) 0.1d {100 * m['add_s_0.1d']:.1f}, "
          f"{m['num_targets']} targets, {m['num_estimates']} estimates "
          f"[{time.time() - t0:.1f} s]")
    if m["time_per_object_s"] is not None:
        print(f"time per object {1e3 * m['time_per_object_s']:.1f} ms, per image "
              f"{1e3 * m['time_per_image_s']:.1f} ms; report: {Path(cfg.out) / 'report.md'}")
    return 0

