"""The do-no-harm forms of the adapter (residual="zero" / "gated"): start at the frozen features, learn a change,
and stay readable by (and refused by) the releases that know them."""

from __future__ import annotations

import pytest
import torch

import fusion_adapter as fa
from fusion_adapter.adapter import CONFIG_VERSION, AdapterConfig

OPTIONS = dict(d_model=16, num_layers=1, nhead=2, dim_feedforward=32, projection_dim=32)


def _adapter(residual: str, out_norm: str = "l2", **options) -> fa.FeatureFusionAdapter:
    torch.manual_seed(0)
    return fa.FeatureFusionAdapter(12, (8,), residual=residual, out_norm=out_norm, **{**OPTIONS, **options}).eval()


def _inputs(seed: int = 1) -> tuple[torch.Tensor, list[torch.Tensor]]:
    generator = torch.Generator().manual_seed(seed)
    main = fa.nn.InstanceL2Norm(scale=(1 / 12) ** 0.5)(torch.randn(2, 12, 5, 6, generator=generator))
    return main, [torch.randn(2, 8, 3, 3, generator=generator)]


@pytest.mark.parametrize("residual", ["zero", "gated"])
def test_a_residual_adapter_starts_at_the_frozen_features(residual):
    main, sides = _inputs()
    assert torch.allclose(_adapter(residual)(main, sides), main, atol=1e-6)  # up to the output norm's rounding
    raw = torch.relu(torch.randn(2, 12, 5, 6))
    assert torch.equal(_adapter(residual, out_norm="none")(raw, sides), raw)  # ATOM's raw features: exactly
    assert not torch.allclose(_adapter("none")(main, sides), main, atol=1e-2)  # the paper's module replaces them


@pytest.mark.parametrize("residual", ["zero", "gated"])
def test_a_residual_adapter_learns_a_change(residual):
    adapter = _adapter(residual).train()
    main, sides = _inputs()
    target = torch.roll(main, 1, dims=-1)
    optimizer = torch.optim.Adam(adapter.parameters(), lr=1e-2)
    losses = []
    for _ in range(20):
        loss = (adapter(main, sides) - target).pow(2).mean()
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        losses.append(loss.item())
    assert losses[-1] < 0.8 * losses[0]


def test_a_closed_gate_gives_the_frozen_features_back_whatever_the_change():
    adapter = _adapter("gated")
    main, sides = _inputs()
    with torch.no_grad():
        torch.nn.init.normal_(adapter.phi[2].weight)
        assert not torch.allclose(adapter(main, sides), main, atol=1e-3)
        adapter.gate[2].bias.fill_(-60.0)   # sigmoid(-60) ~ 1e-26: the gate shuts every pixel
    assert torch.allclose(adapter(main, sides), main, atol=1e-6)


def test_residual_forms_are_recorded_as_version_2_and_paper_forms_as_before():
    paper = AdapterConfig(main_dim=12, side_dims=(8,)).to_dict()
    assert "residual" not in paper and paper["version"] == 1   # written as releases before the option wrote it
    gated = _adapter("gated").config
    data = gated.to_dict()
    assert data["residual"] == "gated" and data["version"] == 2 == CONFIG_VERSION
    assert AdapterConfig.from_dict(data) == gated
    assert AdapterConfig.from_dict(paper).residual == "none"
    with pytest.raises(fa.FusionAdapterError, match="upgrade fusion-adapter"):
        AdapterConfig.from_dict({**data, "version": CONFIG_VERSION + 1})
    with pytest.raises(fa.FusionAdapterError, match="unknown residual"):
        AdapterConfig(main_dim=12, residual="skip")
    with pytest.raises(fa.FusionAdapterError, match='needs projection="mlp"'):
        AdapterConfig(main_dim=16, d_model=16, residual="zero", projection="none")


def test_a_gated_adapter_saves_and_loads_with_the_same_outputs(tmp_path):
    adapter = _adapter("gated")
    with torch.no_grad():
        torch.nn.init.normal_(adapter.phi[2].weight, std=0.1)
    main, sides = _inputs()
    fa.save_adapter(tmp_path / "gated", adapter)
    loaded, _ = fa.load_adapter(tmp_path / "gated")
    assert loaded.config.residual == "gated"
    assert torch.equal(loaded.eval()(main, sides), adapter(main, sides))
    gate_macs = 2 * (adapter.gate[0].in_features * 16 + 16) * 5 * 6
    assert adapter.flops(5, 6) == _adapter("zero").flops(5, 6) + gate_macs
