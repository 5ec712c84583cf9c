"""Capacity per object (ExtractorConfig.per_object), the class code and AdaIN's precision."""

from __future__ import annotations

import pytest
import torch

from mrpe_dr.model.extractor import (ClassEmbedding, ExtractorConfig, FeatureExtractor, adain,
                                     expand_shared_state, per_object_rows)

SMALL = dict(widths=(8, 8, 16, 16), decoder_widths=(16, 16, 8, 8, 8, 8), embed_dim=8, n_freqs=2)
MODES = ("tail", "decoder", "extractor")


def _net(per_object="none", n=3, seed=0, **kw):
    torch.manual_seed(seed)
    return FeatureExtractor(ExtractorConfig(n_objects=n, per_object=per_object, **SMALL, **kw))


def test_per_object_rows_puts_results_back_in_batch_order():
    parts = torch.nn.ModuleList(torch.nn.Identity() for _ in range(3))
    oi = torch.tensor([2, 0, 2, 1, 0])
    x = torch.arange(5.0)[:, None]
    seen = []

    def fn(part, rows):
        seen.append(rows.tolist())
        return x[rows] * 10 + oi[rows, None]  # depends on the row and on its object
    y = per_object_rows(parts, oi, fn)
    assert torch.equal(y, x * 10 + oi[:, None])
    assert seen == [[1, 4], [3], [0, 2]]  # one call per distinct object, on its rows only


@pytest.mark.parametrize("mode", ("none",) + MODES)
def test_shapes_and_ranges(mode):
    m = _net(mode)
    out = m(torch.rand(4, 3, 128, 128), torch.tensor([0, 2, 2, 1]))
    assert out["G"].shape == out["E"].shape == (4, 12, 64, 64)
    assert out["mask"].shape == out["mask_visib"].shape == (4, 1, 64, 64)
    assert out["G"].abs().max() <= 1 and 0 <= out["E"].min() and out["E"].max() <= 2
    assert all(torch.isfinite(v).all() for v in out.values())


@pytest.mark.parametrize("mode", MODES)
def test_a_row_is_computed_by_its_objects_part_alone(mode):
    """The output of a row equals that of the same row in a batch of its object only (the
    other objects' rows and parts do not touch it)."""
    m = _net(mode).eval()
    x = torch.rand(4, 3, 128, 128)
    oi = torch.tensor([1, 0, 1, 2])
    mixed = m(x, oi)["G"]
    alone = m(x[[0, 2]], oi[[0, 2]])["G"]
    assert torch.allclose(mixed[[0, 2]], alone, atol=1e-5)


@pytest.mark.parametrize("mode", MODES)
def test_a_sample_moves_only_its_objects_parameters(mode):
    m = _net(mode)
    out = m(torch.rand(2, 3, 128, 128), torch.tensor([1, 1]))
    out["G"].square().mean().backward()
    for o, part in enumerate(m.parts):
        grads = [p.grad for p in part.parameters()]
        if o == 1:
            assert all(g is not None and g.abs().sum() > 0 for g in grads if g is not None)
            assert any(g is not None for g in grads)
        else:
            assert all(g is None for g in grads), f"object {o}'s part got a gradient"


@pytest.mark.parametrize("mode", MODES)
def test_warm_started_parts_equal_the_shared_network(mode):
    shared = _net("none", seed=1).eval()
    with torch.no_grad():  # a shared model whose class codes differ clearly
        shared.embedding.embed.weight.normal_(0, 1)
    own = _net(mode, seed=2).eval()
    own.load_state_dict(expand_shared_state(shared.state_dict(), own))
    x, oi = torch.rand(5, 3, 128, 128), torch.tensor([0, 1, 2, 1, 0])
    a, b = shared(x, oi), own(x, oi)
    for k in a:
        assert torch.allclose(a[k], b[k], atol=1e-5), k


def test_warm_start_inside_an_mrpe_state_dict_and_its_errors():
    shared, own = _net("none"), _net("tail")
    sd = {f"extractor.{k}": v for k, v in shared.state_dict().items()}
    sd["multi_head.w"] = torch.ones(1)
    out = expand_shared_state(sd, own, prefix="extractor.")
    assert torch.equal(out["multi_head.w"], torch.ones(1))
    assert torch.equal(out["extractor.parts.2.dec.5.conv.weight"], sd["extractor.dec.5.conv.weight"])
    assert "extractor.dec.5.conv.weight" not in out
    wider = FeatureExtractor(ExtractorConfig(n_objects=3, per_object="tail",
                                             **{**SMALL, "decoder_widths": (16, 16, 8, 8, 8, 12)}))
    with pytest.raises(ValueError, match=r"parts\.0\.dec\.5\.conv\.weight.*shape"):
        expand_shared_state(shared.state_dict(), wider)


def test_per_object_is_validated():
    with pytest.raises(ValueError, match="per_object"):
        ExtractorConfig(per_object="head").validate()
    with pytest.raises(ValueError, match="class_head"):
        ExtractorConfig(per_object="tail", class_head=True).validate()


def test_class_code_has_no_dead_dimension_at_init():
    """'linear': every embedding dimension passes a gradient to its class's row (no ReLU on the
    embedding); the old 'relu' code loses the dimensions that start negative."""
    torch.manual_seed(0)
    for code, all_live in (("linear", True), ("relu", False)):
        emb = ClassEmbedding(9, 64, [16, 8], code)
        oi = torch.arange(9)
        sum(a.sum() + b.sum() for a, b in emb(oi)).backward()
        live = (emb.embed.weight.grad != 0).sum(dim=1)  # per class
        assert bool((live == 64).all()) == all_live, (code, live.tolist())


def test_class_code_and_adain_stay_float32_under_bf16_autocast():
    emb = ClassEmbedding(3, 8, [4])
    with torch.autocast("cpu", dtype=torch.bfloat16):
        (alpha, beta), = emb(torch.tensor([0, 2]))
        x = torch.randn(2, 4, 5, 5).bfloat16()
        y = adain(x, alpha, beta)
    assert alpha.dtype == beta.dtype == torch.float32
    assert y.dtype == torch.bfloat16
    # the affine step in float32, rounded once at the end: equal to the float64 formula
    # rounded to bf16 (a bf16 alpha = 1 + 1e-3 would be 1 exactly)
    alpha = torch.full((2, 4), 1.0 + 1e-3)
    y = adain(x, alpha, beta.detach())
    ref = alpha.double()[..., None, None] * torch.nn.functional.instance_norm(x.double(), eps=1e-5) \
        + beta.detach().double()[..., None, None]
    assert torch.allclose(y.double(), ref, rtol=8e-3, atol=8e-3)
    assert not torch.equal(alpha.bfloat16().float(), alpha)


def test_old_checkpoints_load_with_the_relu_code(tmp_path):
    from mrpe_dr.checkpoint import load_checkpoint

    ck = {"model": {}, "model_config": {"extractor": {"n_objects": 2}, "head": {}},
          "obj_ids": [1, 2], "n_freqs": 5}
    torch.save(ck, tmp_path / "old.pt")
    assert load_checkpoint(tmp_path / "old.pt")["model_config"]["extractor"]["class_code"] == "relu"


def test_decoder_activity_finds_a_channel_dead_for_one_class():
    from mrpe_dr.model.diagnostics import DecoderActivity, class_code_stats

    x, oi = torch.rand(4, 3, 128, 128), torch.tensor([0, 1, 0, 1])
    for mode in ("none", "tail"):
        m = _net(mode, n=2).eval()
        layer = m.dec[5] if mode == "none" else m.parts[1].dec[5]

        def kill(_m, _inp, y):  # channel 3 is 0 on the rows of class 1 (all rows of part 1)
            y = y.clone()
            rows = (oi == 1) if mode == "none" else slice(None)
            y[rows, 3] = 0.0
            return y
        layer.register_forward_hook(kill)  # before DecoderActivity's hooks: they see its output
        act = DecoderActivity(m)
        act.set_batch(oi)
        with torch.no_grad():
            m(x, oi)
        dead = act.dead_channels()
        act.close()
        assert dead[1]["dec.5"] == dead[0]["dec.5"] + 1, (mode, dead)
        assert dead[1]["total"] == sum(v for k, v in dead[1].items() if k.startswith("dec."))
        stats = class_code_stats(m)
        assert stats["live_code_dims"] == [8, 8] and len(stats["alpha_spread"]) == 6
