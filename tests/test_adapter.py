"""FeatureFusionAdapter: the paper's module, its ablations, and its input checks."""

from __future__ import annotations

import math
import warnings

import pytest
import torch
from torch import nn

import fusion_adapter as fa
from fusion_adapter.adapter import AdapterConfig, FusionEncoderLayer
from tests.tiny_models import tiny_adapter


def straightforward(adapter: fa.FeatureFusionAdapter, main: torch.Tensor, sides: list[torch.Tensor]) -> torch.Tensor:
    """The module as a stock post-norm encoder over [main, sides, query], read at the query afterwards."""
    b, c, h, w = main.shape
    seq = torch.stack([m.permute(0, 2, 3, 1).reshape(-1, c) for m in [main, *sides]] + [adapter.query.expand(b * h * w, -1)])
    for layer in adapter.encoder:
        seq = layer.to_standard().eval()(seq)
    out = adapter.phi(seq[-1])
    return adapter.out_norm(out.view(b, h, w, c).permute(0, 3, 1, 2))


def test_default_module_is_the_papers_size():
    adapter = fa.FeatureFusionAdapter(main_dim=256, side_dims=(256,))
    assert sum(p.numel() for p in adapter.parameters()) == 5_786_112
    cfg = adapter.config
    assert (cfg.d_model, cfg.num_layers, cfg.nhead, cfg.dim_feedforward, cfg.projection_dim) == (256, 4, 8, 2048, 1024)
    assert isinstance(adapter.out_norm, fa.nn.InstanceL2Norm)
    assert math.isclose(adapter.out_norm.scale, math.sqrt(1 / 256))


def test_encoder_layer_computes_what_the_standard_layer_computes():
    torch.manual_seed(0)
    layer = FusionEncoderLayer(32, 4, 64, dropout=0.0).eval()
    for p in layer.parameters():
        nn.init.normal_(p, std=0.2)
    tokens = torch.randn(3, 50, 32)
    expected = layer.to_standard()(tokens)
    torch.testing.assert_close(layer(tokens), expected, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(layer(tokens, read_only=2), expected[2], atol=1e-5, rtol=1e-5)


def test_adapter_matches_a_straightforward_encoder():
    torch.manual_seed(0)
    adapter = fa.FeatureFusionAdapter(main_dim=16, side_dims=(16,), d_model=16, nhead=2, dim_feedforward=32, num_layers=3).eval()
    main, side = torch.randn(2, 16, 5, 4), torch.randn(2, 16, 5, 4)
    with torch.no_grad():
        torch.testing.assert_close(adapter(main, [side]), straightforward(adapter, main, [side]), atol=1e-5, rtol=1e-4)


def test_output_lives_in_the_instance_l2_space():
    adapter = tiny_adapter().eval()
    out = adapter(torch.randn(3, 8, 4, 4), [torch.randn(3, 6, 7, 9)])
    assert out.shape == (3, 8, 4, 4)
    norms = out.flatten(1).norm(dim=1)
    torch.testing.assert_close(norms, torch.full((3,), (8 ** -0.5) * math.sqrt(8 * 16)), rtol=1e-4, atol=1e-4)


def test_several_side_streams_of_any_size_and_width():
    adapter = fa.FeatureFusionAdapter(main_dim=12, side_dims=(5, 7, 16), d_model=16, nhead=4, dim_feedforward=16, num_layers=1).eval()
    assert adapter.config.num_tokens == 5
    out = adapter(torch.randn(2, 12, 6, 6), [torch.randn(2, 5, 3, 3), torch.randn(2, 7, 12, 10), torch.randn(2, 16, 6, 6)])
    assert out.shape == (2, 12, 6, 6) and torch.isfinite(out).all()


def test_pixels_and_images_are_fused_independently():
    adapter = tiny_adapter().eval()
    main, side = torch.randn(2, 8, 4, 4), torch.randn(2, 6, 4, 4)
    joint = adapter(main, [side])
    alone = adapter(main[1:], [side[1:]])
    torch.testing.assert_close(joint[1:], alone, atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize(
    "options",
    [dict(use_query=False), dict(projection="none", main_dim=16), dict(fusion="ffn"), dict(out_norm="instance"), dict(out_norm="none")],
    ids=["no-query", "no-projection", "ffn", "instance-norm", "no-norm"],
)
def test_ablations_run_and_learn(options):
    main_dim = options.pop("main_dim", 8)
    adapter = tiny_adapter(main_dim=main_dim, **options)
    out = adapter(torch.randn(2, main_dim, 4, 4), [torch.randn(2, 6, 4, 4)])
    out.square().mean().backward()
    assert all(p.grad is not None for p in adapter.parameters())


def test_no_query_has_no_query_token_and_no_projection_has_no_phi():
    assert tiny_adapter(use_query=False).query is None
    assert tiny_adapter(use_query=False).config.num_tokens == 2
    assert tiny_adapter(projection="none", main_dim=16).phi is None


def test_ffn_fusion_matches_the_transformer_parameter_count():
    for main_dim, sides in ((256, (256,)), (256, (256, 64))):
        transformer = fa.FeatureFusionAdapter(main_dim, sides)
        ffn = fa.FeatureFusionAdapter(main_dim, sides, fusion="ffn")
        n_t = sum(p.numel() for p in transformer.parameters())
        n_f = sum(p.numel() for p in ffn.parameters())
        assert abs(n_f - n_t) / n_t < 0.01
        assert len(ffn.ffn.layers) == 8


def test_side_only_mode_ignores_the_main_features():
    adapter = tiny_adapter(main_dim=8, side_only=True).eval()
    side = [torch.randn(2, 6, 4, 4)]
    torch.testing.assert_close(adapter(torch.randn(2, 8, 4, 4), side), adapter(torch.zeros(2, 8, 4, 4), side))
    adapter.side_only = False
    assert not torch.allclose(adapter(torch.randn(2, 8, 4, 4), side), adapter(torch.zeros(2, 8, 4, 4), side))


def test_dropout_only_in_training():
    adapter = tiny_adapter(dropout=0.5)
    main, side = torch.randn(1, 8, 4, 4), [torch.randn(1, 6, 4, 4)]
    torch.manual_seed(0)
    a = adapter(main, side)
    b = adapter(main, side)
    assert not torch.allclose(a, b)
    adapter.eval()
    torch.testing.assert_close(adapter(main, side), adapter(main, side))


def test_initialisation_is_xavier_with_zero_biases():
    adapter = fa.FeatureFusionAdapter(main_dim=256, side_dims=(256,))
    weight = adapter.encoder[0].linear1.weight
    bound = math.sqrt(6 / (weight.shape[0] + weight.shape[1]))
    assert weight.abs().max() <= bound and weight.abs().max() > 0.9 * bound
    assert all(not torch.any(m.bias) for m in adapter.modules() if isinstance(m, nn.Linear))


@pytest.mark.parametrize(
    "main, sides, message",
    [
        (torch.randn(2, 5, 4, 4), [torch.randn(2, 6, 4, 4)], "main_dim=8"),
        (torch.randn(2, 8, 4), [torch.randn(2, 6, 4, 4)], "(B,C,h,w)"),
        (torch.randn(2, 8, 4, 4), [torch.randn(2, 6, 4, 4)] * 2, "1 side stream"),
        (torch.randn(2, 8, 4, 4), [torch.randn(3, 6, 4, 4)], "same images"),
        (torch.randn(2, 8, 4, 4), [torch.randn(2, 4, 4, 4)], "side_dims=(4,)"),
        (torch.randn(2, 8, 4, 4), [torch.randn(2, 6, 0, 4)], "non-empty"),
    ],
    ids=["main-channels", "main-rank", "stream-count", "batch", "side-channels", "empty-side"],
)
def test_bad_inputs_name_the_problem(main, sides, message):
    with pytest.raises(ValueError, match=message.replace("(", r"\(").replace(")", r"\)")):
        tiny_adapter()(main, sides)


def test_sides_must_be_a_list():
    with pytest.raises(TypeError, match="list"):
        tiny_adapter()(torch.randn(1, 8, 4, 4), torch.randn(1, 6, 4, 4))


@pytest.mark.parametrize(
    "options, message",
    [
        (dict(d_model=30, nhead=8), "divisible"),
        (dict(fusion="lstm"), "unknown fusion"),
        (dict(projection="none"), "d_model == main_dim"),
        (dict(side_dims=()), "at least one"),
        (dict(out_norm="batch"), "unknown out_norm"),
    ],
)
def test_bad_configs_are_refused(options, message):
    kwargs = dict(main_dim=8, side_dims=(8,), d_model=16, nhead=2)
    kwargs.update(options)
    with pytest.raises(ValueError, match=message):
        fa.FeatureFusionAdapter(**kwargs)


def test_config_round_trips_and_reads_forward_compatibly():
    adapter = tiny_adapter(use_query=False)
    data = adapter.config.to_dict()
    assert data["version"] == 1 and data["side_dims"] == [6]
    assert AdapterConfig.from_dict(data) == adapter.config
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        AdapterConfig.from_dict({**data, "future_option": 3})
    assert "future_option" in str(caught[0].message)
    with pytest.raises(ValueError, match="upgrade fusion-adapter"):
        AdapterConfig.from_dict({**data, "version": 99})


def test_options_come_from_adapter_config_in_one_place():
    config = fa.AdapterConfig(main_dim=16, side_dims=(8, 4), d_model=32, num_layers=1, nhead=4, dim_feedforward=64)
    built = fa.FeatureFusionAdapter(config=config)
    assert built.config == config
    assert fa.FeatureFusionAdapter(16, (8, 4), d_model=32, num_layers=1, nhead=4, dim_feedforward=64).config == config
    with pytest.raises(TypeError, match=r"unknown adapter option\(s\) \['d_modle'\]"):
        fa.FeatureFusionAdapter(16, (8,), d_modle=32)
    with pytest.raises(TypeError, match="not both"):
        fa.FeatureFusionAdapter(16, config=config)
