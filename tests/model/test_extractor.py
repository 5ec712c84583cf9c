"""Feature extractor: shapes, ranges, output stride, AdaIN, pretrained loading, config validation."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from mrpe_dr.config import ConfigError, from_dict
from mrpe_dr.model import MRPEConfig
from mrpe_dr.model.extractor import (ConvNeXtEncoder, ExtractorConfig, FeatureExtractor, adain,
                                     build_encoder, load_pretrained_encoder)


def _check_outputs(out, B, C):
    assert set(out) == {"G", "E", "mask_visib", "mask"}
    assert out["G"].shape == (B, C, 64, 64)
    assert out["E"].shape == (B, C, 64, 64)
    assert out["mask_visib"].shape == (B, 1, 64, 64)
    assert out["mask"].shape == (B, 1, 64, 64)
    assert out["G"].abs().max() <= 1.0
    assert out["E"].min() >= 0.0 and out["E"].max() <= 2.0
    for k in ("mask", "mask_visib"):
        assert out[k].min() >= 0.0 and out[k].max() <= 1.0
    for v in out.values():
        assert torch.isfinite(v).all()


def test_cpu_default_shapes_and_ranges():
    cfg = ExtractorConfig(n_objects=3)
    assert (cfg.backbone, cfg.input_size, cfg.geo_channels, cfg.output_stride) == ("resnet", 128, 30, 8)
    m = FeatureExtractor(cfg)
    out = m(torch.rand(2, 3, 128, 128), torch.tensor([0, 2]))
    _check_outputs(out, 2, 30)
    with pytest.raises(ValueError, match="128x128"):
        m(torch.rand(1, 3, 256, 256), torch.tensor([0]))


def test_xyz_feature_and_other_freqs():
    m = FeatureExtractor(ExtractorConfig(feature="xyz", decoder_widths=(16,) * 6, widths=(8, 8, 16, 16)))
    _check_outputs(m(torch.rand(1, 3, 128, 128), torch.tensor([0])), 1, 3)
    m = FeatureExtractor(ExtractorConfig(n_freqs=3, decoder_widths=(16,) * 6, widths=(8, 8, 16, 16)))
    _check_outputs(m(torch.rand(1, 3, 128, 128), torch.tensor([0])), 1, 18)


@pytest.mark.parametrize("backbone", ["resnet", "convnext"])
@pytest.mark.parametrize("size", [64, 128, 256])
def test_encoder_ends_at_16x16(backbone, size):
    """Output stride S/16: two x2 upsamplings reach 64x64 whatever the input size."""
    cfg = ExtractorConfig(backbone=backbone, input_size=size, widths=(8, 8, 8, 8))
    enc = build_encoder(cfg)
    with torch.no_grad():
        feats = enc(torch.rand(1, 3, size, size))
    assert feats[-1][1].shape[-2:] == (16, 16)
    assert feats[-1][0] == size // 16
    for s, f in feats:  # the recorded strides are the true ones
        assert f.shape[-1] == size // s


def _n(module):
    return sum(p.numel() for p in module.parameters())


@pytest.mark.parametrize("which", ["resnet34", "convnext_tiny"])
def test_paper_backbones(which):
    """The paper's encoders: torchvision's parameter counts (no classifier), output shapes at 256."""
    cfg = ExtractorConfig.paper_resnet34() if which == "resnet34" else ExtractorConfig.paper_convnext_tiny()
    m = FeatureExtractor(cfg)
    # torchvision resnet34: 21,797,672 - fc 513,000; convnext_tiny: 28,589,128 - classifier 770,536
    expected = {"resnet34": 21_284_672, "convnext_tiny": 27_818_592}[which]
    assert _n(m.encoder) == expected
    with torch.no_grad():
        out = m(torch.rand(1, 3, 256, 256), torch.tensor([0]))
    _check_outputs(out, 1, 30)


def test_adain_hand_check():
    """alpha = 1, beta = 0 is instance norm (hand-computed); alpha, beta scale and shift it."""
    torch.manual_seed(0)
    x = torch.randn(2, 5, 7, 6) * 3 + 1
    mu = x.mean(dim=(2, 3), keepdim=True)
    var = ((x - mu) ** 2).mean(dim=(2, 3), keepdim=True)  # biased
    hand = (x - mu) / torch.sqrt(var + 1e-5)
    ones, zeros = torch.ones(2, 5), torch.zeros(2, 5)
    torch.testing.assert_close(adain(x, ones, zeros), hand)
    torch.testing.assert_close(adain(x, ones, zeros), F.instance_norm(x, eps=1e-5))
    a, b = torch.rand(2, 5) + 0.5, torch.randn(2, 5)
    torch.testing.assert_close(adain(x, a, b), a[:, :, None, None] * hand + b[:, :, None, None])
    y = adain(x, ones, zeros)
    torch.testing.assert_close(y.mean(dim=(2, 3)), zeros, atol=1e-5, rtol=0)
    torch.testing.assert_close(y.std(dim=(2, 3), unbiased=False), ones, atol=1e-4, rtol=0)


def test_adain_depends_on_class_and_ablation_does_not():
    torch.manual_seed(0)
    small = dict(n_objects=4, widths=(8, 16, 16, 16), decoder_widths=(16,) * 6)
    m = FeatureExtractor(ExtractorConfig(**small)).eval()
    img = torch.rand(1, 3, 128, 128).expand(2, 3, 128, 128)
    with torch.no_grad():
        out = m(img, torch.tensor([1, 3]))
        same = m(img, torch.tensor([1, 1]))
    assert (out["G"][0] - out["G"][1]).abs().max() > 1e-3
    torch.testing.assert_close(same["G"][0], same["G"][1])
    m = FeatureExtractor(ExtractorConfig(adain=False, **small)).eval()
    assert m.embedding is None
    with torch.no_grad():
        out = m(img, torch.tensor([1, 3]))
    torch.testing.assert_close(out["G"][0], out["G"][1])


def test_adain_class_embedding_reaches_every_layer():
    """alpha, beta of every decoder layer change with the class (one FC head per AdaIN layer)."""
    m = FeatureExtractor(ExtractorConfig(n_objects=2, widths=(8, 8, 8, 8), decoder_widths=(8,) * 6))
    ab = m.embedding(torch.tensor([0, 1]))
    assert len(ab) == 6
    for (a, b), c in zip(ab, (8,) * 6):
        assert a.shape == b.shape == (2, c)
        assert (a[0] - a[1]).abs().max() > 0 and (b[0] - b[1]).abs().max() > 0


def test_pretrained_torchvision_names(tmp_path):
    cfg = ExtractorConfig(widths=(8, 8, 16, 16), decoder_widths=(8,) * 6)
    src = build_encoder(cfg)
    for p in src.parameters():
        p.data.normal_()
    sd = dict(src.state_dict())
    sd["fc.weight"], sd["fc.bias"] = torch.zeros(1000, 16), torch.zeros(1000)  # classifier: dropped
    path = tmp_path / "r.pth"
    torch.save(sd, path)
    m = FeatureExtractor(ExtractorConfig(widths=(8, 8, 16, 16), decoder_widths=(8,) * 6,
                                         pretrained_path=str(path)))
    for k, v in src.state_dict().items():
        torch.testing.assert_close(m.encoder.state_dict()[k], v)
    del sd["layer2.0.conv1.weight"]
    torch.save({"state_dict": sd}, path)
    with pytest.raises(ValueError, match="layer2.0.conv1.weight"):
        load_pretrained_encoder(build_encoder(cfg), path)


def _to_official(sd):
    """Our (torchvision) ConvNeXt names -> facebookresearch names (the inverse of the loader's map)."""
    out = {}
    for k, v in sd.items():
        p = k.split(".")
        i = int(p[1])
        if i == 0 or i % 2 == 0:
            out[".".join(["downsample_layers", str(i // 2), p[2]] + p[3:])] = v
        else:
            st, j = (i - 1) // 2, p[2]
            if p[3] == "layer_scale":
                out[f"stages.{st}.{j}.gamma"] = v.reshape(-1)
                continue
            name = {"0": "dwconv", "2": "norm", "3": "pwconv1", "5": "pwconv2"}[p[4]]
            out[".".join(["stages", str(st), j, name] + p[5:])] = v
    out["head.weight"] = torch.zeros(1000, 8)
    return out


def test_pretrained_convnext_official_names(tmp_path):
    enc = ConvNeXtEncoder((1, 1, 2, 1), (8, 8, 16, 16), output_stride=8)
    for p in enc.parameters():
        p.data.normal_()
    path = tmp_path / "c.pth"
    torch.save({"model": _to_official(enc.state_dict())}, path)
    fresh = ConvNeXtEncoder((1, 1, 2, 1), (8, 8, 16, 16), output_stride=8)
    load_pretrained_encoder(fresh, path)
    x = torch.rand(1, 3, 128, 128)
    with torch.no_grad():
        torch.testing.assert_close(fresh(x)[-1][1], enc(x)[-1][1])


def test_config_validation_through_loader():
    cfg = from_dict(MRPEConfig, {"extractor": {"backbone": "resnet34", "input_size": 256}})
    assert cfg.extractor.resolved()[0] == (3, 4, 6, 3)
    with pytest.raises(ConfigError, match="input_size"):
        from_dict(MRPEConfig, {"extractor": {"input_size": 100}})
    with pytest.raises(ConfigError, match="backbone"):
        from_dict(MRPEConfig, {"extractor": {"backbone": "vgg"}})
    with pytest.raises(ConfigError, match="fixed"):
        from_dict(MRPEConfig, {"extractor": {"backbone": "resnet34", "depths": [1, 1, 1, 1]}})
    with pytest.raises(ConfigError, match="feature"):
        from_dict(MRPEConfig, {"extractor": {"feature": "depth"}})
    with pytest.raises(ConfigError, match="unknown key"):
        from_dict(MRPEConfig, {"extractor": {"widht": 3}})


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_class_output_is_a_conv_per_class(dtype):
    """ClassOutput == nn.functional.conv2d with the sample's class weights; gradients reach only
    the classes in the batch."""
    from mrpe_dr.model.extractor import ClassOutput

    torch.manual_seed(0)
    head = ClassOutput(4, 5, 3).to(dtype)
    x = torch.randn(3, 5, 6, 7, dtype=dtype)
    obj = torch.tensor([2, 0, 2])
    y = head(x, obj)
    assert y.shape == (3, 3, 6, 7)
    for b in range(3):
        ref = F.conv2d(x[b:b + 1], head.weight[obj[b]][:, :, None, None], head.bias[obj[b]])
        torch.testing.assert_close(y[b:b + 1], ref)
    y.sum().backward()
    g = head.weight.grad.abs().sum(dim=(1, 2))
    assert g[0] > 0 and g[2] > 0 and g[1] == 0 and g[3] == 0
    # channels_last input gives the same result
    torch.testing.assert_close(head(x.contiguous(memory_format=torch.channels_last), obj), y)
    if dtype == torch.float64:
        assert torch.autograd.gradcheck(lambda a: head(a, obj), (x[:, :, :2, :2].clone().requires_grad_(),))


def test_class_head_extractor():
    """class_head=True: same output shapes; the output layer differs per class even where AdaIN
    gives two classes the same modulation (the embedding zeroed)."""
    torch.manual_seed(0)
    small = dict(n_objects=3, widths=(8, 8, 16, 16), decoder_widths=(8,) * 6, class_head=True)
    m = FeatureExtractor(ExtractorConfig(**small)).eval()
    _check_outputs(m(torch.rand(2, 3, 128, 128), torch.tensor([0, 2])), 2, 30)
    for p in m.embedding.parameters():
        p.data.zero_()
    img = torch.rand(1, 3, 128, 128).expand(2, 3, 128, 128)
    with torch.no_grad():
        out = m(img, torch.tensor([0, 1]))
    assert (out["G"][0] - out["G"][1]).abs().max() > 1e-3
    shared = FeatureExtractor(ExtractorConfig(**{**small, "class_head": False}))
    n_out = lambda mod: sum(p.numel() for p in mod.out.parameters())  # noqa: E731
    assert n_out(m) == 3 * n_out(shared)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_decoder_act_leaky_hand_check(dtype):
    """A decoder conv ends in max(y, 0) ('relu') or max(y, 0.1 y) ('leaky') of the AdaIN output y,
    with the same weights (the option has no parameters)."""
    from mrpe_dr.model.extractor import _DecoderConv

    torch.manual_seed(0)
    relu = _DecoderConv(4, 6, True, "relu").to(dtype)
    leaky = _DecoderConv(4, 6, True, "leaky").to(dtype)
    leaky.load_state_dict(relu.state_dict())
    x = torch.randn(2, 4, 8, 8, dtype=dtype)
    a, b = 1 + 0.3 * torch.randn(2, 6, dtype=dtype), torch.randn(2, 6, dtype=dtype)
    h = relu.conv(x)
    mu, sd = h.mean(dim=(2, 3), keepdim=True), h.var(dim=(2, 3), unbiased=False, keepdim=True)
    y = a[:, :, None, None] * (h - mu) / torch.sqrt(sd + 1e-5) + b[:, :, None, None]
    assert (y < 0).any() and (y > 0).any()
    tol = dict(rtol=1e-5, atol=1e-6)  # AdaIN's affine step runs in float32 for every dtype
    torch.testing.assert_close(relu(x, (a, b)), y.clamp(min=0), **tol)
    torch.testing.assert_close(leaky(x, (a, b)), torch.where(y > 0, y, 0.1 * y), **tol)


def test_decoder_act_leaky_passes_gradient_to_a_dead_channel():
    """A class whose beta holds a channel below 0 on every pixel: with ReLU the channel's conv
    weights get no gradient from that class's rows, with LeakyReLU 1/10 of the linear one."""
    from mrpe_dr.model.extractor import _DecoderConv

    torch.manual_seed(0)
    x = torch.randn(3, 4, 8, 8)
    a, b = torch.ones(3, 5), torch.full((3, 5), 50.0)  # channels 1..4 on everywhere
    b[:, 0] = -50.0  # channel 0 off for every row (instance-normed values are within +-8 at 64 px)
    grads = {}
    for act in ("relu", "leaky"):
        torch.manual_seed(1)
        m = _DecoderConv(4, 5, True, act)
        m(x, (a, b)).sum().backward()
        grads[act] = m.conv.weight.grad
    assert grads["relu"][0].abs().max() == 0
    assert grads["leaky"][0].abs().max() > 0
    torch.testing.assert_close(grads["leaky"][1:], grads["relu"][1:])  # channels on everywhere: the same


def test_decoder_act_state_dicts_interchange():
    small = dict(n_objects=2, widths=(8, 8, 8, 8), decoder_widths=(8,) * 6)
    for mode in ("none", "tail"):
        relu = FeatureExtractor(ExtractorConfig(per_object=mode, **small))
        leaky = FeatureExtractor(ExtractorConfig(per_object=mode, decoder_act="leaky", **small))
        leaky.load_state_dict(relu.state_dict())  # strict: no key added or missing
        assert all(c.slope == 0.1 for c in leaky.modules() if hasattr(c, "slope"))
    with pytest.raises(ConfigError, match="decoder_act"):
        from_dict(MRPEConfig, {"extractor": {"decoder_act": "gelu"}})
