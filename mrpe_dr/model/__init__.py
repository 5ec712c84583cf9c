"""The MRPE network (PyTorch): feature extractor with AdaIN, pose heads, the chained module, losses.

* :mod:`.extractor` — ``FeatureExtractor(ExtractorConfig)``: image (B,3,S,S) + object index ->
  G, E, modal/amodal masks at 64x64.
* :mod:`.heads` — ``PoseHead``: concat(F_q, F_r or F_m) at 64x64 -> (v_rot (B,6), v_xyz (B,3)).
* :mod:`.features` — ``encode_geometry`` / ``decode_geometry``: coordinate images <-> geometric
  features (the target of G_q, the content of G_r and G_m).
* :mod:`.bank` — ``ReferenceBank``: the M offline references per object (``from_refs``).
* :mod:`.mrpe` — ``MRPE(MRPEConfig)``: extractor -> multi-reference head + Algorithm 1 -> medoid
  -> single-reference iterations with a render callable.
* :mod:`.losses` — ``mrpe_loss`` / ``MRPELoss(LossConfig)``: lambda (L_G + L_E + L_M) + grid losses.
"""

from .extractor import ExtractorConfig, FeatureExtractor, adain
from .heads import PoseHead, PoseHeadConfig, multi_reference_channels, single_reference_channels
from .losses import LossConfig, MRPELoss, feature_losses, masked_l1, mrpe_loss, pose_loss
from .bank import ReferenceBank
from .features import decode_geometry, encode_geometry, needs_rays, resize_to_features
from .mrpe import MRPE, MRPEConfig

__all__ = [
    "ExtractorConfig", "FeatureExtractor", "adain",
    "PoseHead", "PoseHeadConfig", "multi_reference_channels", "single_reference_channels",
    "MRPE", "MRPEConfig", "ReferenceBank", "encode_geometry", "decode_geometry", "needs_rays",
    "resize_to_features",
    "LossConfig", "MRPELoss", "mrpe_loss", "feature_losses", "masked_l1", "pose_loss",
]
