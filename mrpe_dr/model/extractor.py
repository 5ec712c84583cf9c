"""Geometric feature extractor (paper, "Geometric Feature Extraction"): a CNN encoder-decoder.

``FeatureExtractor(cfg)(image (B,3,S,S) in [0,1], obj_index (B,) long)`` returns, at 64x64 whatever
the input size S,

* ``G`` (B,C_g,64,64): the geometric feature, ``tanh``-bounded (PE, normalized coords and unit ray
  directions are in [-1,1]); C_g = 6N for ``feature='pe'`` (channel layout of
  ``positional_encoding``), 3 for 'xyz', 6 for 'xyz_ray' (X, Y, Z, d), 12N for 'pe_ray'
  (gamma_N(X, Y, Z, d)), 3 for 'rgb' (surface colour); see :func:`mrpe_dr.model.features.encode_geometry`;
* ``E`` (B,C_g,64,64): the predicted per-channel error ``|G - G_gt|``, ``2 * sigmoid`` so in [0,2]
  (the range of the target);
* ``mask_visib`` (B,1,64,64): modal mask M_q- (probabilities, sigmoid);
* ``mask`` (B,1,64,64): amodal mask M_q+ (probabilities).

Encoder
-------
``backbone`` picks one of the encoders of :mod:`mrpe_dr.model.encoders` (their architectures, the
output stride and the pretrained weights are described there): ``'resnet'`` (the CPU default:
depths (2,2,2,2), widths (32,64,96,128), decoder (128,128,64,64,48,48) at 128x128: 1.6 M
parameters, 0.73 GMAC per image), ``'resnet34'`` and ``'convnext_tiny'`` (the paper's two, with
decoder (256,256,256,256,128,128)), ``'convnext'`` (configurable). The encoder ends at 16x16,
whatever the input size S. The input is normalized with the ImageNet mean/std inside the
extractor.

Decoder
-------
Seven conv layers with two upsamplings: at 16x16 two 3x3 convs, bilinear x2, two 3x3 convs at
32x32, bilinear x2, two 3x3 convs at 64x64, and a final 1x1 conv to ``2*C_g + 2`` channels. Each of
the six 3x3 convs is followed by AdaIN (paper: ``alpha * (X - mu(X)) / sigma(X) + beta``,
instance-wise per-channel mean and biased std with eps 1e-5, exactly ``F.instance_norm``'s
statistics; the affine step in float32) and ReLU (``decoder_act='leaky'``: LeakyReLU(0.1), see
:class:`ExtractorConfig`). ``alpha, beta`` of every layer come from the
object class: ``nn.Embedding(n_objects, embed_dim)`` (= one-hot -> FC) -> FC -> LeakyReLU -> FC ->
LeakyReLU, then one linear layer per AdaIN layer to (alpha - 1, beta) (alpha = 1 + output, so the
class code modulates around plain instance norm), all in float32. ``class_code='relu'`` is the
code before 2026-12-18 (ReLU after the embedding and in the MLP, where a code dimension that went
negative for a class was dead for good). ``adain=False`` (ablation "w/o AdaIN") replaces every AdaIN
by a class-agnostic ``InstanceNorm2d(affine=True)``; ``obj_index`` is then ignored.
``class_head=True`` (ours, off by default) gives every class its own final 1x1 layer
(:class:`ClassOutput`), as GDR-Net / CDPN do for multi-object coordinate regression: AdaIN can
only scale and shift the last layer's channels per class, a class's own output layer can mix them.

Capacity per object (ours): ``per_object='tail'`` gives every object its own copy of the two
64x64 decoder convs, the 64x64 skip and the output layer (SurfEmb gives each object a decoder of
its own on a shared encoder: ``'decoder'``; ZebraPose / CheckerPose train a network per object:
``'extractor'``). A mixed batch runs each object's part on that object's rows only
(:func:`per_object_rows`), so the FLOPs per sample are those of the shared network; every part
can be warm-started from a shared model (:func:`expand_shared_state`). In ``'extractor'`` mode the
encoder's BatchNorm sees only its object's rows of a batch.

Skip connections (our choice, the paper is silent): with ``skips=True`` the deepest encoder feature
whose resolution is 32x32 (resp. 64x64), if there is one, is added to the decoder after the first
(resp. second) upsampling through a 1x1 conv. They carry the fine detail the high-frequency PE
channels need. For the CPU default at 128 these are ResNet layer1 (32x32) and the stem conv
(64x64); at 256 ResNet layer2 and layer1; ConvNeXt at 128 has no 64x64 feature (stem stride 4).
"""

from __future__ import annotations

from dataclasses import dataclass, replace
import typing
from typing import Callable, Literal

import torch
import torch.nn as nn
import torch.nn.functional as F

from ..config import check_choices
from .encoders import (ConvNeXtEncoder, ResNetEncoder, build_encoder, convert_convnext_official,
                       load_pretrained_encoder)
from .precision import compute_scope

__all__ = [
    "ExtractorConfig", "FeatureExtractor", "ClassOutput", "AdaIN", "adain", "ResNetEncoder", "ConvNeXtEncoder",
    "build_encoder", "load_pretrained_encoder", "convert_convnext_official", "FEATURE_SIZE",
    "FEATURE_TYPES", "geo_channels", "CLASS_CODES", "DECODER_ACTS", "PER_OBJECT_MODES", "per_object_rows",
    "expand_shared_state",
]

FEATURE_SIZE = 64
"""Side of every feature map the extractor outputs and the pose heads consume."""

FEATURE_TYPES = ("pe", "xyz", "xyz_ray", "pe_ray", "rgb")
"""Geometric feature types (paper, ablation I (a)): gamma_N(X,Y,Z), (X,Y,Z), (X,Y,Z,d),
gamma_N(X,Y,Z,d), with d the unit camera ray direction in the object frame, and (R,G,B), the
unlit surface colour (render-and-compare)."""


DecoderAct = Literal["relu", "leaky"]
"""Type of ``ExtractorConfig.decoder_act``."""
DECODER_ACTS = typing.get_args(DecoderAct)
"""Its choices."""

ClassCode = Literal["linear", "relu"]
"""Type of ``ExtractorConfig.class_code``."""
CLASS_CODES = typing.get_args(ClassCode)
"""Its choices."""

PerObjectMode = Literal["none", "tail", "decoder", "extractor"]
"""Type of ``ExtractorConfig.per_object``, from all shared to all per object."""
PER_OBJECT_MODES = typing.get_args(PerObjectMode)
"""Its choices."""

_FIRST_OWN_LAYER = {"none": 6, "tail": 4, "decoder": 0}
"""First decoder conv (0..5; 6: none) that each object has its own copy of, per mode."""


def geo_channels(feature: str, n_freqs: int) -> int:
    """Channels of a geometric feature type: 6N, 3, 6, 12N, 3."""
    if feature not in FEATURE_TYPES:
        raise ValueError(f"unknown geometric feature {feature!r} (expected one of {list(FEATURE_TYPES)})")
    return {"pe": 6 * n_freqs, "xyz": 3, "xyz_ray": 6, "pe_ray": 12 * n_freqs, "rgb": 3}[feature]

BACKBONE_PRESETS = {
    # backbone: (depths, widths, decoder_widths)
    "resnet": ((2, 2, 2, 2), (32, 64, 96, 128), (128, 128, 64, 64, 48, 48)),
    "resnet34": ((3, 4, 6, 3), (64, 128, 256, 512), (256, 256, 256, 256, 128, 128)),
    "convnext": ((2, 2, 2, 2), (48, 96, 144, 192), (128, 128, 64, 64, 48, 48)),
    "convnext_tiny": ((3, 3, 9, 3), (96, 192, 384, 768), (256, 256, 256, 256, 128, 128)),
}
_FIXED = ("resnet34", "convnext_tiny")  # named ImageNet architectures: depths/widths are fixed

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


@dataclass
class ExtractorConfig:
    """Feature extractor (encoder-decoder with AdaIN). Defaults: the CPU model at 128x128."""

    backbone: str = "resnet"
    """Encoder: 'resnet' / 'convnext' (configurable depths, widths), 'resnet34', 'convnext_tiny'."""
    depths: tuple[int, ...] | None = None
    """Blocks per encoder stage (4 stages); None: the backbone's preset (resnet: 2,2,2,2)."""
    widths: tuple[int, ...] | None = None
    """Channels per encoder stage; None: the backbone's preset (resnet: 32,64,96,128)."""
    decoder_widths: tuple[int, ...] | None = None
    """Channels of the six 3x3 decoder convs (16,16,32,32,64,64 px); None: the backbone's preset."""
    input_size: int = 128
    """Side S of the square query crop; the encoder's output stride is S/16."""
    feature: str = "pe"
    """Geometric feature: 'pe' (gamma_N(X,Y,Z), 6N ch), 'xyz' (3), 'xyz_ray' (6), 'pe_ray' (12N), 'rgb' (3)."""
    n_freqs: int = 5
    """N, number of positional-encoding frequencies (used by the features 'pe' and 'pe_ray')."""
    n_objects: int = 1
    """Number of object classes (rows of the AdaIN class embedding); obj_index is in [0, n)."""
    adain: bool = True
    """Class-conditioned AdaIN in the decoder; False: class-agnostic InstanceNorm (ablation)."""
    embed_dim: int = 64
    """Width of the class-embedding FC subnetwork that produces the AdaIN alpha, beta."""
    skips: bool = True
    """Add encoder features at 32x32 and 64x64 into the decoder (1x1 conv); our addition."""
    class_head: bool = False
    """One final 1x1 output layer per object class (GDR-Net/CDPN style) instead of one shared by
    all; False: the shared layer (the paper). Same FLOPs; n_objects x the layer's parameters."""
    class_code: ClassCode = "linear"
    """How the class code feeds the AdaIN MLP: 'linear' (the embedding straight into the first
    FC, LeakyReLU(0.1) in the MLP: no code dimension can die), 'relu' (ReLU on the embedding and
    in the MLP, the code before 2026-12-18: a dimension that goes negative for a class never gets
    a gradient again; checkpoints written before the key existed load as 'relu')."""
    decoder_act: DecoderAct = "relu"
    """Activation after each decoder AdaIN: 'relu' (the paper), 'leaky' (LeakyReLU(0.1)). With
    ReLU, a class whose beta pushes a channel below 0 on every pixel passes that channel no
    gradient for that class: on bench-lm ~25 % of the 480 decoder channels (43 % of the second
    16x16 conv's) are off per class from step ~1500 on. With 'leaky' they stay off (the loss
    prefers them so) and G_q gains 0.3 % d (issue 28, docs/results.md). No parameters: a
    checkpoint of either loads into the other."""
    per_object: PerObjectMode = "none"
    """Capacity of each object's own: 'none' (one network for all, the paper), 'tail' (every
    object its own copy of the two 64x64 decoder convs, their skip and the output layer, SurfEmb-
    style), 'decoder' (its own decoder on a shared encoder), 'extractor' (its own extractor). A
    batch runs each object's part on that object's rows: FLOPs per sample stay those of one
    network; parameters of the part x n_objects. The CPU configs (configs/train.yaml, demo, bench)
    set 'tail' (issue 28, docs/results.md)."""
    pretrained_path: str | None = None
    """Local ImageNet state dict for the encoder (torchvision names or official ConvNeXt)."""

    def validate(self) -> None:
        """Raise ValueError naming the key for an invalid combination (called by the config loader
        and by ``FeatureExtractor``)."""
        check_choices(self)
        if self.backbone not in BACKBONE_PRESETS:
            raise ValueError(f"key 'backbone': expected one of {list(BACKBONE_PRESETS)}, "
                             f"got {self.backbone!r}")
        if self.feature not in FEATURE_TYPES:
            raise ValueError(f"key 'feature': expected one of {list(FEATURE_TYPES)}, got {self.feature!r}")
        d, w, dw = self.resolved()
        if self.backbone in _FIXED:
            pd, pw, _ = BACKBONE_PRESETS[self.backbone]
            if tuple(d) != pd or tuple(w) != pw:
                raise ValueError(f"key 'depths'/'widths': backbone {self.backbone!r} is fixed to "
                                 f"depths {list(pd)}, widths {list(pw)}; use 'resnet'/'convnext'")
        if len(d) != 4 or len(w) != 4 or min(d) < 1 or min(w) < 1:
            raise ValueError("keys 'depths'/'widths': need 4 positive values each")
        if len(dw) != 6 or min(dw) < 1:
            raise ValueError("key 'decoder_widths': need 6 positive values")
        s = self.input_size
        if s < 64 or s % 16 or (s // 16) & (s // 16 - 1):
            raise ValueError(f"key 'input_size': must be 16 * 2^k >= 64 (64, 128, 256, 512), got {s}")
        if self.n_freqs < 1 or self.n_objects < 1 or self.embed_dim < 1:
            raise ValueError("keys 'n_freqs', 'n_objects', 'embed_dim' must be >= 1")
        if self.per_object != "none" and self.class_head:
            raise ValueError("keys 'per_object'/'class_head': a per-object part has its own output "
                             "layer already; set class_head=false")

    def __post_init__(self) -> None:
        for k in ("depths", "widths", "decoder_widths"):
            v = getattr(self, k)
            if v is not None:
                setattr(self, k, tuple(int(x) for x in v))

    def resolved(self) -> tuple[tuple[int, ...], tuple[int, ...], tuple[int, ...]]:
        """(depths, widths, decoder_widths) with the backbone's presets filled in."""
        pd, pw, pdw = BACKBONE_PRESETS.get(self.backbone, BACKBONE_PRESETS["resnet"])
        return (self.depths or pd, self.widths or pw, self.decoder_widths or pdw)

    @property
    def geo_channels(self) -> int:
        """Channels of G (and of E): 6N 'pe', 3 'xyz', 6 'xyz_ray', 12N 'pe_ray', 3 'rgb'."""
        return geo_channels(self.feature, self.n_freqs)

    @property
    def output_stride(self) -> int:
        """Encoder output stride S/16, so that two x2 upsamplings reach 64x64."""
        return self.input_size // 16

    @classmethod
    def paper_resnet34(cls, **kw) -> "ExtractorConfig":
        """The paper's ResNet34 extractor at 256x256 (GPU)."""
        return cls(backbone="resnet34", input_size=256, **kw)

    @classmethod
    def paper_convnext_tiny(cls, **kw) -> "ExtractorConfig":
        """The paper's ConvNeXt-Tiny extractor at 256x256 (GPU)."""
        return cls(backbone="convnext_tiny", input_size=256, **kw)


# ----------------------------------------------------------------------------------------------
# AdaIN


def adain(x: torch.Tensor, alpha: torch.Tensor, beta: torch.Tensor, eps: float = 1e-5) -> torch.Tensor:
    """``alpha * (x - mu(x)) / sigma(x) + beta``; x (B,C,H,W), alpha/beta (B,C) -> (B,C,H,W).

    mu, sigma: per-sample per-channel mean and biased std over H,W; sigma = sqrt(var + eps).
    The normalisation is ``F.instance_norm`` (exactly these statistics; one fused kernel, ~3x
    faster forward + backward on CPU than the same formula written out with mean and var).
    The affine step runs in float32 whatever ``x``'s dtype (under bf16 autocast an alpha near 1
    would move in steps of 0.4-0.8 %); the result has ``x``'s dtype.
    """
    xn = F.instance_norm(x, eps=eps)
    y = alpha[:, :, None, None].float() * xn.float() + beta[:, :, None, None].float()
    return y.to(x.dtype)


class AdaIN(nn.Module):
    """AdaIN layer; ``forward(x (B,C,H,W), alpha (B,C), beta (B,C))``."""

    def __init__(self, eps: float = 1e-5):
        super().__init__()
        self.eps = eps

    def forward(self, x: torch.Tensor, alpha: torch.Tensor, beta: torch.Tensor) -> torch.Tensor:
        return adain(x, alpha, beta, self.eps)


class ClassEmbedding(nn.Module):
    """Object class -> (alpha_i (B,C_i), beta_i (B,C_i)) for each AdaIN layer i.

    ``code='linear'``: ``nn.Embedding`` (= one-hot x FC) -> FC -> LeakyReLU(0.1) -> FC ->
    LeakyReLU(0.1) -> per-layer FC to 2*C_i, so every code dimension passes a gradient;
    ``code='relu'``: ReLU after the embedding and in the MLP (the code before 2026-12-18).
    alpha = 1 + first half, beta = second half. Always computed in float32 (autocast off).
    """

    def __init__(self, n_objects: int, embed_dim: int, channels: list[int], code: str = "linear"):
        super().__init__()
        self.code = code
        self.embed = nn.Embedding(n_objects, embed_dim)

        def act() -> nn.Module:
            return nn.ReLU() if code == "relu" else nn.LeakyReLU(0.1)
        # index 0 (no parameters) keeps the state-dict keys of both codes equal
        self.mlp = nn.Sequential(nn.ReLU() if code == "relu" else nn.Identity(),
                                 nn.Linear(embed_dim, embed_dim), act(),
                                 nn.Linear(embed_dim, embed_dim), act())
        self.heads = nn.ModuleList(nn.Linear(embed_dim, 2 * c) for c in channels)
        self.channels = list(channels)

    def hidden(self, obj_index: torch.Tensor) -> torch.Tensor:
        """The MLP's output (B, embed_dim) that the per-layer heads read, in float32."""
        with torch.autocast(device_type=obj_index.device.type, enabled=False):
            return self.mlp(self.embed(obj_index))

    def forward(self, obj_index: torch.Tensor) -> list[tuple[torch.Tensor, torch.Tensor]]:
        h = self.hidden(obj_index)
        out = []
        with torch.autocast(device_type=obj_index.device.type, enabled=False):
            for head, c in zip(self.heads, self.channels):
                ab = head(h)
                out.append((1.0 + ab[:, :c], ab[:, c:]))
        return out


# ----------------------------------------------------------------------------------------------
# The extractor


class _DecoderConv(nn.Module):
    """3x3 conv -> AdaIN (or InstanceNorm) -> ReLU (``act='leaky'``: LeakyReLU(0.1))."""

    def __init__(self, cin: int, cout: int, use_adain: bool, act: DecoderAct = "relu"):
        super().__init__()
        self.conv = nn.Conv2d(cin, cout, 3, padding=1, bias=False)
        self.slope = 0.1 if act == "leaky" else 0.0
        self.use_adain = use_adain
        self.norm = AdaIN() if use_adain else nn.InstanceNorm2d(cout, affine=True)

    def forward(self, x: torch.Tensor, ab: tuple[torch.Tensor, torch.Tensor] | None) -> torch.Tensor:
        x = self.conv(x)
        x = self.norm(x, *ab) if self.use_adain else self.norm(x)
        return F.leaky_relu(x, self.slope) if self.slope else F.relu(x)


class ClassOutput(nn.Module):
    """A 1x1 conv with its own weights per object class: ``(B,C,H,W), (B,) long -> (B,O,H,W)``.

    ``out[b] = W[obj[b]] @ x[b] + bias[obj[b]]`` per pixel: each class gets the output layer a
    shared ``nn.Conv2d(C, O, 1)`` would be, initialised like one (uniform in +-1/sqrt(C)), at the
    cost of one batched matrix product (the FLOPs of the shared layer).
    """

    def __init__(self, n_classes: int, cin: int, cout: int):
        super().__init__()
        bound = 1.0 / cin ** 0.5
        self.weight = nn.Parameter(torch.empty(n_classes, cout, cin).uniform_(-bound, bound))
        self.bias = nn.Parameter(torch.empty(n_classes, cout).uniform_(-bound, bound))

    def forward(self, x: torch.Tensor, obj_index: torch.Tensor) -> torch.Tensor:
        b, c, h, w = x.shape
        y = torch.bmm(self.weight[obj_index].to(x.dtype), x.reshape(b, c, h * w))
        return (y + self.bias[obj_index].to(x.dtype)[:, :, None]).reshape(b, -1, h, w)


def per_object_rows(parts: nn.ModuleList, obj_index: torch.Tensor,
                    fn: Callable[[nn.Module, torch.Tensor], torch.Tensor]) -> torch.Tensor:
    """Run each object's own part on its rows: ``fn(parts[o], rows_o)`` for every distinct ``o``
    of ``obj_index`` (B,) long, ``rows_o`` (B_o,) long the batch rows of object o; the results
    (B_o, ...) are put back in batch order -> (B, ...). Differentiable; FLOPs of one pass over B.
    """
    objs = torch.unique(obj_index).tolist()
    rows = [torch.nonzero(obj_index == o).squeeze(1) for o in objs]
    outs = [fn(parts[o], r) for o, r in zip(objs, rows)]
    if len(outs) == 1:
        return outs[0]
    order = torch.cat(rows)
    inverse = torch.empty_like(order)
    inverse[order] = torch.arange(len(order), device=order.device)
    return torch.cat(outs)[inverse]


class _RowsOf:
    """``feats[i][rows]`` on demand (a per-object part slices only the features it reads)."""

    def __init__(self, feats: list[torch.Tensor], rows: torch.Tensor):
        self.feats, self.rows = feats, rows

    def __getitem__(self, i: int) -> torch.Tensor:
        return self.feats[i][self.rows]


def _upsample(y: torch.Tensor) -> torch.Tensor:
    return F.interpolate(y, scale_factor=2, mode="bilinear", align_corners=False)


class _DecoderLayers(nn.Module):
    """Decoder convs ``first..5`` (``dec``, a list of 6 with ``nn.Identity`` before ``first``, so
    the state-dict keys keep the layer numbers), the skips they read and the output layer: an
    object's own part (``per_object`` 'tail' / 'decoder')."""

    def __init__(self, first: int, cin: list[int], dec: tuple[int, ...], use_adain: bool,
                 skips: dict[int, int], c_out: int, act: DecoderAct = "relu"):
        super().__init__()
        self.dec = nn.ModuleList(nn.Identity() if i < first
                                 else _DecoderConv(cin[i], dec[i], use_adain, act)
                                 for i in range(6))
        self.skip32 = nn.Conv2d(skips[32], dec[1], 1) if 32 in skips and first <= 2 else None
        self.skip64 = nn.Conv2d(skips[64], dec[3], 1) if 64 in skips and first <= 4 else None
        self.out = nn.Conv2d(dec[5], c_out, 1)


class FeatureExtractor(nn.Module):
    """MRPE feature extractor; see the module docstring.

    ``forward(image (B,3,S,S) float in [0,1], obj_index (B,) long) -> dict(G (B,C_g,64,64),
    E (B,C_g,64,64) in [0,2], mask_visib (B,1,64,64) in [0,1], mask (B,1,64,64) in [0,1])``.

    ``per_object`` other than 'none': ``parts[o]`` is object o's own part (decoder layers from
    the first own one on, their skips, the output layer; or a whole one-class extractor), run
    on the batch rows of object o (:func:`per_object_rows`); the shared layers before it run on
    the whole batch. :func:`expand_shared_state` warm-starts the parts from a shared model.
    """

    def __init__(self, cfg: ExtractorConfig | None = None):
        super().__init__()
        cfg = cfg or ExtractorConfig()
        cfg.validate()
        self.cfg = cfg
        self.parts = None
        g = cfg.geo_channels
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)
        if cfg.per_object == "extractor":  # one whole one-class extractor per object
            one = replace(cfg, per_object="none", n_objects=1)
            self.parts = nn.ModuleList(FeatureExtractor(one) for _ in range(cfg.n_objects))
            self.encoder = self.embedding = self.out = self.skip32 = self.skip64 = None
            return
        _, _, dec = cfg.resolved()
        self.encoder = build_encoder(cfg)
        if cfg.pretrained_path:
            load_pretrained_encoder(self.encoder, cfg.pretrained_path)

        # which encoder features (by index in the encoder's output list) feed the decoder
        s = cfg.input_size
        strides = self._encoder_strides()
        chans = self.encoder.feature_channels()
        self._top = len(strides) - 1
        assert s // strides[self._top] == 16, (s, strides)
        self._skip_idx: dict[int, int] = {}
        skip_cin: dict[int, int] = {}  # resolution -> input channels of its skip conv
        if cfg.skips:
            for res in (32, 64):
                idx = [i for i, st in enumerate(strides) if s // st == res]
                if idx:
                    self._skip_idx[res] = idx[-1]
                    skip_cin[res] = chans[idx[-1]]
        self._first_own = _FIRST_OWN_LAYER[cfg.per_object]
        first = self._first_own
        cin = [chans[self._top], dec[0], dec[1], dec[2], dec[3], dec[4]]
        self.dec = nn.ModuleList(_DecoderConv(cin[i], dec[i], cfg.adain, cfg.decoder_act)
                                 if i < first else nn.Identity() for i in range(6))
        # the shared skips / output layer (those of the own part live in parts[o])
        self.skip32 = nn.Conv2d(skip_cin[32], dec[1], 1) if 32 in skip_cin and first > 2 else None
        self.skip64 = nn.Conv2d(skip_cin[64], dec[3], 1) if 64 in skip_cin and first > 4 else None
        self.out = None
        if first < 6:
            self.parts = nn.ModuleList(_DecoderLayers(first, cin, dec, cfg.adain, skip_cin, 2 * g + 2,
                                                      cfg.decoder_act)
                                       for _ in range(cfg.n_objects))
        elif cfg.class_head:
            self.out = ClassOutput(cfg.n_objects, dec[5], 2 * g + 2)
        else:
            self.out = nn.Conv2d(dec[5], 2 * g + 2, 1)
        self.embedding = (ClassEmbedding(cfg.n_objects, cfg.embed_dim, list(dec), cfg.class_code)
                          if cfg.adain else None)

    def _encoder_strides(self) -> list[int]:
        if isinstance(self.encoder, ResNetEncoder):
            return [2] + list(self.encoder.strides)
        return list(self.encoder.strides)

    precision: str = "fp32"
    """Resolved compute precision, 'fp32' or 'bf16' (:mod:`mrpe_dr.model.precision`; set by MRPE)."""
    channels_last: bool = False
    """Run the convolutions in NHWC memory order (set by MRPE, with the weights converted)."""

    def forward(self, image: torch.Tensor, obj_index: torch.Tensor) -> dict[str, torch.Tensor]:
        cfg = self.cfg
        b, _, h, w = image.shape
        if h != cfg.input_size or w != cfg.input_size:
            raise ValueError(f"FeatureExtractor expects {cfg.input_size}x{cfg.input_size} input "
                             f"(config input_size), got {h}x{w}")
        with compute_scope(self.precision, image.device):
            x = (image - self.mean) / self.std
            if self.channels_last:
                x = x.contiguous(memory_format=torch.channels_last)
            o = self.raw_output(x, obj_index)
            g = cfg.geo_channels
            out = {
                "G": torch.tanh(o[:, :g]),
                "E": 2.0 * torch.sigmoid(o[:, g:2 * g]),
                "mask_visib": torch.sigmoid(o[:, 2 * g:2 * g + 1]),
                "mask": torch.sigmoid(o[:, 2 * g + 1:2 * g + 2]),
            }
        return {k: v.float().contiguous() for k, v in out.items()}

    def raw_output(self, x: torch.Tensor, obj_index: torch.Tensor) -> torch.Tensor:
        """The output layer's pre-activations (B, 2C_g+2, 64, 64) of normalised images (B,3,S,S)."""
        if self.cfg.per_object == "extractor":
            zeros = torch.zeros_like(obj_index)
            return per_object_rows(self.parts, obj_index,
                                   lambda part, rows: part.raw_output(x[rows], zeros[rows]))
        feats = [f for _, f in self.encoder(x)]
        ab = self.embedding(obj_index) if self.embedding is not None else [None] * 6
        y = self._decode(self, range(self._first_own), feats[self._top], feats, ab)
        if self.parts is None:
            return self.out(y, obj_index) if self.cfg.class_head else self.out(y)

        def own(part: _DecoderLayers, rows: torch.Tensor) -> torch.Tensor:
            ab_rows = [None if a is None else (a[0][rows], a[1][rows]) for a in ab]
            z = self._decode(part, range(self._first_own, 6), y[rows], _RowsOf(feats, rows), ab_rows)
            return part.out(z)
        return per_object_rows(self.parts, obj_index, own)

    def _decode(self, owner: nn.Module, layers: range, y: torch.Tensor, feats, ab) -> torch.Tensor:
        """Decoder convs ``layers`` of ``owner`` (this extractor or a part): x2 upsampling before
        convs 2 and 4, each followed by the owner's skip of that resolution if it has one."""
        for i in layers:
            if i in (2, 4):
                y = _upsample(y)
                skip = owner.skip32 if i == 2 else owner.skip64
                if skip is not None:
                    y = y + skip(feats[self._skip_idx[32 if i == 2 else 64]])
            y = owner.dec[i](y, ab[i])
        return y


def expand_shared_state(shared: dict[str, torch.Tensor], extractor: FeatureExtractor,
                        prefix: str = "") -> dict[str, torch.Tensor]:
    """A state dict for ``extractor`` (any ``per_object`` mode) from the state dict of a shared
    extractor (``per_object='none'``, ``class_head=False``, same widths and objects): every
    object's own part starts as a copy of the shared layers it replaces (a one-class extractor of
    'extractor' mode gets the shared class code's row of its object), so the warm-started model
    computes what the shared one did. Keys outside the extractor (``prefix`` marks those inside,
    e.g. ``'extractor.'`` in an MRPE state dict) are passed through; raises ValueError naming a
    key it cannot fill."""
    out = {k: v for k, v in shared.items() if not k.startswith(prefix)}
    for key, ref in extractor.state_dict().items():
        src, rows = key, None
        if key.startswith("parts."):
            _, o, rest = key.split(".", 2)
            src = rest
            if rest.startswith("embedding.embed."):
                rows = slice(int(o), int(o) + 1)
        v = shared.get(prefix + src)
        if v is not None and rows is not None:
            v = v[rows]
        if v is None or v.shape != ref.shape:
            got = "missing" if v is None else f"shape {tuple(v.shape)}"
            raise ValueError(f"expand_shared_state: {prefix + key} needs {prefix + src} of shape "
                             f"{tuple(ref.shape)} from the shared model ({got}); the shared model "
                             f"must have the same widths, objects and no class_head")
        out[prefix + key] = v.clone()
    return out
