"""The encoders of the geometric feature extractor (:mod:`mrpe_dr.model.extractor`), written here
with torchvision's parameter names (no torchvision needed).

``build_encoder(cfg)(x (B,3,S,S))`` returns the list of ``(stride, feature)`` of every stage, the
last at 16x16 (:meth:`ResNetEncoder.forward`); ``feature_channels()`` their channels.

Architectures
-------------
``backbone``: ``'resnet'`` (BasicBlock ResNet of configurable depths/widths; the CPU default is
depths (2,2,2,2), widths (32,64,96,128), decoder (128,128,64,64,48,48) at 128x128: 1.6 M
parameters, 0.73 GMAC per image), ``'resnet34'`` (BasicBlock [3,4,6,3], widths 64..512) and
``'convnext_tiny'`` (depths [3,3,9,3], dims [96,192,384,768]), both with decoder
(256,256,256,256,128,128) (the paper's two, 256x256 on a GPU: 24.9 M / 32.1 M parameters, 10.9 /
12.6 GMAC per image), and ``'convnext'`` (configurable; default depths (2,2,2,2), dims
(48,96,144,192)).

Output stride. The decoder has exactly two x2 upsamplings and must end at 64x64, so the encoder
must end at 16x16: its output stride is ``S / 16`` (8 at 128, 16 at 256, 4 at 64, 32 at 512).
Stages whose downsampling would exceed it keep stride 1 and dilate their convolutions instead
(DeepLab's ``replace_stride_with_dilation``; a ConvNeXt downsampling layer then becomes a 2x2
stride-1 conv with one pixel of right/bottom zero padding and the stage's depthwise 7x7 convs are
dilated). So every stage of the ImageNet backbone runs and parameter shapes do not change:
pretrained weights load unchanged. ``S`` must be 16 * 2^k with S/16 >= 4 (the stems stride by 4).

Pretrained weights
------------------
``pretrained_path``: a local ``.pth`` (no download) holding an ImageNet state dict (optionally
wrapped in ``{'state_dict': ...}`` or ``{'model': ...}``). Our encoder modules use torchvision's
parameter names, so a torchvision ``resnet34`` / ``convnext_tiny`` state dict loads as is; the
classifier keys (``fc.*``, ``classifier.*``, ``head.*``, ``norm.*``) are dropped. The official
facebookresearch ConvNeXt checkpoint names are mapped too (see ``convert_convnext_official``):
``downsample_layers.0.{0,1}`` -> ``features.0.{0,1}``, ``downsample_layers.i.{0,1}`` ->
``features.{2i}.{0,1}``, ``stages.i.j.{dwconv,norm,pwconv1,pwconv2,gamma}`` ->
``features.{2i+1}.j.{block.0, block.2, block.3, block.5, layer_scale}`` (gamma (C,) ->
layer_scale (C,1,1)). Any encoder parameter the file lacks, or a shape mismatch, is an error.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import torch
import torch.nn as nn
import torch.nn.functional as F

if TYPE_CHECKING:
    from .extractor import ExtractorConfig

__all__ = ["BasicBlock", "ResNetEncoder", "CNBlock", "ConvNeXtEncoder", "build_encoder",
           "convert_convnext_official", "load_pretrained_encoder"]


# ----------------------------------------------------------------------------------------------
# ResNet (torchvision parameter names)


def _conv3x3(cin: int, cout: int, stride: int = 1, dilation: int = 1) -> nn.Conv2d:
    return nn.Conv2d(cin, cout, 3, stride=stride, padding=dilation, dilation=dilation, bias=False)


class BasicBlock(nn.Module):
    """ResNet BasicBlock (two 3x3 convs + identity); dilation allowed (first conv: ``dilation_in``)."""

    def __init__(self, cin: int, cout: int, stride: int = 1, dilation_in: int = 1, dilation: int = 1):
        super().__init__()
        self.conv1 = _conv3x3(cin, cout, stride, dilation_in)
        self.bn1 = nn.BatchNorm2d(cout)
        self.relu = nn.ReLU(inplace=True)
        self.conv2 = _conv3x3(cout, cout, 1, dilation)
        self.bn2 = nn.BatchNorm2d(cout)
        self.downsample = None
        if stride != 1 or cin != cout:
            self.downsample = nn.Sequential(nn.Conv2d(cin, cout, 1, stride=stride, bias=False),
                                            nn.BatchNorm2d(cout))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        idt = x if self.downsample is None else self.downsample(x)
        y = self.relu(self.bn1(self.conv1(x)))
        y = self.bn2(self.conv2(y))
        return self.relu(y + idt)


class ResNetEncoder(nn.Module):
    """BasicBlock ResNet: conv7x7/2 + maxpool/2, then 4 stages (strides 1,2,2,2 or dilated).

    ``forward(x (B,3,S,S)) -> list of (stride, feature)`` for the stem conv (stride 2) and each
    stage; the last one is at ``output_stride``. Parameter names are torchvision's.
    """

    def __init__(self, depths, widths, output_stride: int):
        super().__init__()
        c0 = widths[0]
        self.conv1 = nn.Conv2d(3, c0, 7, stride=2, padding=3, bias=False)
        self.bn1 = nn.BatchNorm2d(c0)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(3, stride=2, padding=1)
        stride, dilation, cin = 4, 1, c0
        self.strides: list[int] = []
        for i, (d, w) in enumerate(zip(depths, widths)):
            s = 1 if i == 0 else 2
            prev_dilation = dilation
            if stride * s > output_stride:  # replace the stride by a dilation
                dilation *= s
                s = 1
            stride *= s
            blocks = [BasicBlock(cin, w, s, prev_dilation, dilation)]
            blocks += [BasicBlock(w, w, 1, dilation, dilation) for _ in range(d - 1)]
            self.add_module(f"layer{i + 1}", nn.Sequential(*blocks))
            self.strides.append(stride)
            cin = w
        self.out_channels = list(widths)
        self.stem_channels = c0

    def forward(self, x: torch.Tensor) -> list[tuple[int, torch.Tensor]]:
        feats = []
        x = self.relu(self.bn1(self.conv1(x)))
        feats.append((2, x))
        x = self.maxpool(x)
        for i, s in enumerate(self.strides):
            x = getattr(self, f"layer{i + 1}")(x)
            feats.append((s, x))
        return feats

    def feature_channels(self) -> list[int]:
        """Channels of the features returned by forward, in order."""
        return [self.stem_channels] + self.out_channels


# ----------------------------------------------------------------------------------------------
# ConvNeXt (torchvision parameter names: features.{0..7}, block.{0,2,3,5}, layer_scale)


class LayerNorm2d(nn.LayerNorm):
    """LayerNorm over the channel dim of (B,C,H,W)."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = x.permute(0, 2, 3, 1)
        x = F.layer_norm(x, self.normalized_shape, self.weight, self.bias, self.eps)
        return x.permute(0, 3, 1, 2)


class _Permute(nn.Module):
    def __init__(self, dims):
        super().__init__()
        self.dims = dims

    def forward(self, x):
        return x.permute(*self.dims)


class _PadConv2d(nn.Conv2d):
    """2x2 stride-1 conv that replaces a ConvNeXt downsampling: pads right/bottom by 1 first."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return super().forward(F.pad(x, (0, 1, 0, 1)))


class CNBlock(nn.Module):
    """ConvNeXt block: dw 7x7 (dilated) -> LN -> Linear 4C -> GELU -> Linear C -> layer scale + res.

    (No stochastic depth: the runs here are short.)
    """

    def __init__(self, dim: int, dilation: int = 1, layer_scale: float = 1e-6):
        super().__init__()
        self.block = nn.Sequential(
            nn.Conv2d(dim, dim, 7, padding=3 * dilation, dilation=dilation, groups=dim),
            _Permute((0, 2, 3, 1)),
            nn.LayerNorm(dim, eps=1e-6),
            nn.Linear(dim, 4 * dim),
            nn.GELU(),
            nn.Linear(4 * dim, dim),
            _Permute((0, 3, 1, 2)),
        )
        self.layer_scale = nn.Parameter(torch.full((dim, 1, 1), layer_scale))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.layer_scale * self.block(x)


class ConvNeXtEncoder(nn.Module):
    """ConvNeXt: patchify 4x4/4 stem, 4 stages separated by LN + 2x2/2 conv (or dilated).

    ``forward(x) -> list of (stride, feature)`` per stage.
    """

    def __init__(self, depths, dims, output_stride: int):
        super().__init__()
        layers: list[nn.Module] = [nn.Sequential(nn.Conv2d(3, dims[0], 4, stride=4),
                                                 LayerNorm2d(dims[0], eps=1e-6))]
        stride, dilation = 4, 1
        self.strides = []
        for i, (d, c) in enumerate(zip(depths, dims)):
            if i > 0:
                if stride * 2 > output_stride:
                    dilation *= 2
                    conv = _PadConv2d(dims[i - 1], c, 2, stride=1)
                else:
                    stride *= 2
                    conv = nn.Conv2d(dims[i - 1], c, 2, stride=2)
                layers.append(nn.Sequential(LayerNorm2d(dims[i - 1], eps=1e-6), conv))
            layers.append(nn.Sequential(*[CNBlock(c, dilation) for _ in range(d)]))
            self.strides.append(stride)
        self.features = nn.Sequential(*layers)
        self.out_channels = list(dims)
        for m in self.modules():
            if isinstance(m, (nn.Conv2d, nn.Linear)):
                nn.init.trunc_normal_(m.weight, std=0.02)
                if m.bias is not None:
                    nn.init.zeros_(m.bias)

    def forward(self, x: torch.Tensor) -> list[tuple[int, torch.Tensor]]:
        feats = []
        x = self.features[0](x)
        k = 1
        for i, s in enumerate(self.strides):
            if i > 0:
                x = self.features[k](x)
                k += 1
            x = self.features[k](x)
            k += 1
            feats.append((s, x))
        return feats

    def feature_channels(self) -> list[int]:
        return list(self.out_channels)


def build_encoder(cfg: ExtractorConfig) -> nn.Module:
    """The encoder of ``cfg`` (ResNetEncoder or ConvNeXtEncoder) at output stride S/16."""
    depths, widths, _ = cfg.resolved()
    if cfg.backbone.startswith("resnet"):
        return ResNetEncoder(depths, widths, cfg.output_stride)
    return ConvNeXtEncoder(depths, widths, cfg.output_stride)


def convert_convnext_official(sd: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """facebookresearch/ConvNeXt checkpoint names -> our (torchvision) names; others unchanged."""
    out = {}
    for k, v in sd.items():
        p = k.split(".")
        if p[0] == "downsample_layers":
            i, j = int(p[1]), p[2]
            idx = 0 if i == 0 else 2 * i
            out[".".join(["features", str(idx), j] + p[3:])] = v
        elif p[0] == "stages":
            i, j, name = int(p[1]), p[2], p[3]
            base = f"features.{2 * i + 1}.{j}"
            if name == "gamma":
                out[f"{base}.layer_scale"] = v.reshape(-1, 1, 1)
                continue
            sub = {"dwconv": "block.0", "norm": "block.2", "pwconv1": "block.3",
                   "pwconv2": "block.5"}[name]
            out[".".join([base, sub] + p[4:])] = v
        else:
            out[k] = v
    return out


def load_pretrained_encoder(encoder: nn.Module, path: str | Path) -> None:
    """Load an ImageNet state dict from local ``path`` into ``encoder`` (see module docstring).

    Raises ValueError when an encoder parameter/buffer is missing from the file or has a
    different shape.
    """
    obj = torch.load(Path(path), map_location="cpu", weights_only=True)
    for key in ("state_dict", "model"):
        if isinstance(obj, dict) and key in obj and isinstance(obj[key], dict):
            obj = obj[key]
    sd = {k.removeprefix("module."): v for k, v in obj.items()}
    if any(k.startswith(("downsample_layers.", "stages.")) for k in sd):
        sd = convert_convnext_official(sd)
    own = encoder.state_dict()
    missing = [k for k in own if k not in sd and not k.endswith("num_batches_tracked")]
    bad = [k for k in own if k in sd and sd[k].shape != own[k].shape]
    if missing or bad:
        raise ValueError(f"pretrained weights {path} do not fit the encoder: missing "
                         f"{missing[:5]}{'...' if len(missing) > 5 else ''}, shape mismatch {bad[:5]}")
    encoder.load_state_dict({k: sd[k] for k in own if k in sd}, strict=False)
