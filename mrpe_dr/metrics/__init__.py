"""Pose-estimation metrics with bop_toolkit's definitions (numpy, mm on the models' vertices).

- :mod:`.pose_error`: ``add``, ``adi``, ``mssd``, ``mspd``, ``re``, ``te``, ``proj``, ``vsd``.
- :mod:`.visibility`, :mod:`.misc`: visibility masks, distance images, projections.
- :mod:`.matching`: ``match_poses`` (greedy by score), ``preselect_estimates`` (top inst_count).
- :mod:`.errors`: ``calc_errors`` (bop_toolkit's ``eval_calc_errors``: pre-selection, errors with
  its shortcuts), ``normalize_errors``.
- :mod:`.scores`: ``evaluate_split`` (BOP19 AR_VSD / AR_MSSD / AR_MSPD / AR and ADD(-S)),
  ``add_s_recall`` (ADD(-S) of any estimate set), ``auc_posecnn`` (YCB-V AUC).
- :mod:`.breakdown`: where a wrong pose is wrong (symmetry-aware rotation error, lateral offset,
  depth ratio per target and as medians per object); ours, not bop_toolkit's.

The caller converts from the package's metres to mm.
"""

from .matching import match_poses, preselect_estimates
from .pose_error import add, adi, mspd, mssd, proj, re, te, vsd
from .scores import add_s_recall, auc_posecnn, evaluate_split

__all__ = [
    "add",
    "adi",
    "mssd",
    "mspd",
    "re",
    "te",
    "proj",
    "vsd",
    "match_poses",
    "preselect_estimates",
    "evaluate_split",
    "add_s_recall",
    "auc_posecnn",
]
