"""``python -m mrpe_dr.refs``: offline references for a BOP dataset (``just render-refs``)."""

from __future__ import annotations

import argparse
import sys

DESCRIPTION = """\
Offline references of MRPE for a BOP dataset.

For every object, M training samples of the split are chosen by farthest point sampling of their
rotations (geodesic distance; start: the most visible sample; only samples with
visib_fract >= min_visib_fract and bbox_obj inside the image). For each: the 64x64 zoom-in crop of
its image (square box of crop_scale x bbox_obj), the K of that crop, the normalised object
coordinates rendered with Mitsuba at (K_r, R_r, t_r), the amodal mask (render) and the modal mask
(dataset mask_visib, cropped, intersected with the render).

Output folder (key 'out'): refs/obj_XXXXXX.npz (arrays), refs/obj_XXXXXX.png (contact sheet),
refs.json (N, M, dataset, split, config, per-object input hashes), config.yaml. A rerun skips
objects whose references are up to date (same config, same inputs); force=true redoes them.
mesh_less=true carves a visual hull from the reference masks (mask/) and renders it instead of the
mesh (refs/obj_XXXXXX_carved.ply).

examples:
  python -m mrpe_dr.refs --config configs/refs.yaml dataset=data/synth
  python -m mrpe_dr.refs --config configs/refs.yaml dataset=data/synth num_refs=8 out=runs/refs/m8
  python -m mrpe_dr.refs --config configs/refs_meshless.yaml dataset=data/synth
"""


def main(argv: list[str] | None = None) -> int:
    from ..config import ConfigError, add_config_args, load_config
    from ..data.bop import BopError
    from .render_refs import RefsConfig, RefsError

    parser = argparse.ArgumentParser(prog="python -m mrpe_dr.refs", description=DESCRIPTION)
    add_config_args(parser, RefsConfig, default_config="configs/refs.yaml")
    args = parser.parse_args(argv)
    from .. import runs
    from . import render_refs

    def go():
        cfg = load_config(RefsConfig, args.config, args.overrides)
        return render_refs.build_references(cfg)

    rc, summary = runs.cli_call(go, (ConfigError, RefsError, BopError, runs.RunError),
                                "render-refs")
    if rc:
        return rc
    out = summary["out"]
    print(f"references in {out}: rendered {len(summary['rendered'])} object(s) "
          f"{summary['rendered']}, up to date {len(summary['skipped'])} {summary['skipped']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
