"""The hook contract for one-stream trackers: the image input the side branch sees (``HookSpec.image_input``) and a
token sequence's map part (``HookSpec.feature_tokens``), on a toy network with OSTrack's call pattern
(``backbone(z=template, x=search)`` -> ``(tokens, aux)``, a head reading the last tokens as a map)."""

from __future__ import annotations

import pytest
import torch
from torch import nn

import fusion_adapter as fa
from fusion_adapter.errors import UnknownNameError
from fusion_adapter.export import FusedFeaturePath, export_fused_path_onnx, onnx_session, run_onnx
from tests.tiny_models import TinySide, tiny_adapter

DIM = 8
SEARCH_TOKENS = 16  # 16 x 16 search images in 4 x 4 patches


class JointBackbone(nn.Module):
    """Template and search patches through one mixing layer: the search tokens depend on the template."""

    def __init__(self) -> None:
        super().__init__()
        self.patch = nn.Conv2d(3, DIM, 4, stride=4)
        self.mix = nn.Linear(DIM, DIM)
        self.norm = nn.LayerNorm(DIM)

    def forward(self, z: torch.Tensor, x: torch.Tensor, scale: float = 1.0) -> tuple[torch.Tensor, dict]:
        tokens = torch.cat([self.patch(z).flatten(2).transpose(1, 2), self.patch(x).flatten(2).transpose(1, 2)], 1)
        tokens = tokens + scale * self.mix(tokens.mean(dim=1, keepdim=True))
        return self.norm(tokens), {"attn": None}


class OneStream(nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.backbone = JointBackbone()
        self.head = nn.Conv2d(DIM, 1, 1)

    def forward(self, template: torch.Tensor, search: torch.Tensor, scale: float = 1.0) -> dict:
        tokens, aux = self.backbone(z=template, x=search, scale=scale)
        search_map = tokens[:, -SEARCH_TOKENS:].transpose(1, 2).reshape(tokens.shape[0], DIM, 4, 4)
        return {"score": self.head(search_map), "backbone_feat": tokens, **aux}


SPEC = fa.HookSpec(
    "backbone", "backbone", feature_key=0, image_input="x", feature_tokens=fa.TokenMap(start=-16, height=4, width=4)
)


def _fused(seed: int = 0) -> tuple[OneStream, fa.FusedModel]:
    torch.manual_seed(seed)
    net = OneStream().eval()
    return net, fa.attach(net, tiny_adapter(main_dim=DIM, out_norm="none"), TinySide(), spec=SPEC)


def _images(batch: int = 2, seed: int = 1) -> tuple[torch.Tensor, torch.Tensor]:
    generator = torch.Generator().manual_seed(seed)
    return torch.randn(batch, 3, 8, 8, generator=generator), torch.randn(batch, 3, 16, 16, generator=generator)


def test_hook_spec_dicts_stay_compatible_with_files_written_before():
    old = {"image_module": "feature_extractor", "feature_module": "head.feature_extractor", "feature_key": None}
    spec = fa.HookSpec.from_dict(old)
    assert spec == fa.HookSpec("feature_extractor", "head.feature_extractor")
    assert spec.to_dict() == old  # two-stream specs write the three keys they always wrote
    assert fa.HookSpec.from_dict(SPEC.to_dict()) == SPEC
    assert SPEC.to_dict()["feature_tokens"] == {"start": -16, "height": 4, "width": 4}
    assert fa.HookSpec.from_dict({**old, "a_later_field": 1}) == spec
    assert fa.HookSpec("a", "b", feature_tokens={"start": 0, "height": 2, "width": 3}).feature_tokens.length == 6


def test_only_the_map_tokens_are_fused_and_disabled_or_detached_is_bit_identical():
    torch.manual_seed(0)
    reference = OneStream().eval()
    net, fused = _fused()
    net.load_state_dict(reference.state_dict())
    template, search = _images()
    with torch.no_grad():
        plain = reference(template, search)
        out = fused(template, search)
        with fused.disabled():
            disabled = fused(template, search)
    assert torch.equal(out["backbone_feat"][:, :4], plain["backbone_feat"][:, :4])  # template tokens untouched
    assert not torch.allclose(out["backbone_feat"][:, 4:], plain["backbone_feat"][:, 4:])
    assert not torch.allclose(out["score"], plain["score"])
    for key in ("score", "backbone_feat"):
        assert torch.equal(disabled[key], plain[key])
    fused.detach()
    with torch.no_grad():
        after = net(template, search)
    assert torch.equal(after["backbone_feat"], plain["backbone_feat"])


def test_the_side_branch_sees_the_named_input_passed_by_keyword_or_by_position():
    net, fused = _fused()
    fused.eval()
    seen = []
    fused.side[0].register_forward_hook(lambda module, args, output: seen.append(args[0].shape))
    template, search = _images()
    with torch.no_grad():
        by_keyword = fused.hooks.net.backbone(z=template, x=search)
        by_position = fused.hooks.net.backbone(template, search)
    assert seen == [search.shape, search.shape]
    assert torch.equal(by_keyword[0], by_position[0])


def test_a_cached_fused_result_is_reused_only_for_the_same_template_and_options():
    net, fused = _fused()
    fused.eval()
    template, search = _images(batch=1)
    other_template, _ = _images(batch=1, seed=5)
    with torch.no_grad():
        first = fused(template, search)["backbone_feat"]
        again = fused(template, search)["backbone_feat"]
        assert fused.hooks.fused_reused == 1
        changed = fused(other_template, search)["backbone_feat"]
        scaled = fused(template, search, scale=0.5)["backbone_feat"]
        with fused.disabled():
            plain_changed = net(other_template, search)["backbone_feat"]
            plain_scaled = net(template, search, scale=0.5)["backbone_feat"]
    assert fused.hooks.fused_reused == 1 and fused.hooks.fused_computed == 3
    assert torch.equal(first, again)
    # a stale result (the first template's search tokens) would leave these equal to `first`
    assert torch.equal(changed[:, :4], plain_changed[:, :4]) and not torch.equal(changed[:, 4:], first[:, 4:])
    assert torch.equal(scaled[:, :4], plain_scaled[:, :4]) and not torch.equal(scaled[:, 4:], first[:, 4:])


def test_stacked_aux_channels_of_the_named_input_go_to_the_side_branch_only():
    class AuxSide(TinySide):
        side_input = "aux"
        aux_channels = 1

        def __init__(self) -> None:
            super().__init__()
            self.conv = nn.Conv2d(1, 6, 3, stride=4, padding=1)

    torch.manual_seed(0)
    net = OneStream().eval()
    fused = fa.attach(net, tiny_adapter(main_dim=DIM, out_norm="none"), AuxSide(), spec=SPEC)
    template, search = _images()
    stacked = torch.cat([search, torch.rand(2, 1, 16, 16)], dim=1)
    with torch.no_grad():
        with fused.disabled():
            assert torch.equal(fused(template, stacked)["score"], net(template, search)["score"])
        fused_out = fused(template, stacked)["score"]
    assert not torch.allclose(fused_out, fused.detach()(template, search)["score"])


def test_hook_spec_errors_name_the_fix():
    torch.manual_seed(0)
    with pytest.raises(UnknownNameError, match="parameters: z, x, scale"):
        fa.attach(
            OneStream(),
            tiny_adapter(main_dim=DIM, out_norm="none"),
            TinySide(),
            spec=fa.HookSpec("backbone", "backbone", 0, image_input="search", feature_tokens=SPEC.feature_tokens),
        )
    wrong = fa.HookSpec("backbone", "backbone", 0, image_input="x", feature_tokens=fa.TokenMap(4, 8, 8))
    fused = fa.attach(OneStream(), tiny_adapter(main_dim=DIM, out_norm="none"), TinySide(), spec=wrong)
    with pytest.raises(fa.FusionAdapterError, match="has 20 tokens, but HookSpec.feature_tokens reads 64"):
        fused(*_images())
    fused.detach()
    untokened = fa.HookSpec("backbone", "backbone", 0, image_input="x")
    fused = fa.attach(OneStream(), tiny_adapter(main_dim=DIM, out_norm="none"), TinySide(), spec=untokened)
    with pytest.raises(fa.FusionAdapterError, match="set HookSpec.feature_tokens"):
        fused(*_images())


def test_the_explicit_fused_path_takes_the_other_backbone_inputs_and_exports(tmp_path):
    net, fused = _fused()
    fused.eval()
    template, search = _images()
    with torch.no_grad():
        hooked = fused(template, search)["backbone_feat"]
        path = FusedFeaturePath.from_fused(fused, backbone_inputs=("z",)).eval()
        direct = path(search, template)
    assert torch.allclose(direct, hooked, atol=1e-6)
    with pytest.raises(fa.FusionAdapterError, match=r"backbone inputs \['z'\]"):
        export_fused_path_onnx(path, tmp_path / "x.onnx", image_size=(16, 16), batch=2)
    out = export_fused_path_onnx(path, tmp_path / "fused.onnx", image_size=(16, 16), batch=2,
                                 backbone_inputs={"z": template})  # fmt: skip
    session = onnx_session(out)
    assert [i.name for i in session.get_inputs()] == ["images", "z"]
    three = _images(batch=3, seed=9)
    with torch.no_grad():
        expected = path(three[1], three[0])
    assert torch.allclose(run_onnx(session, [three[1], three[0]]), expected, atol=1e-4)


class ListEncoder(nn.Module):
    """SeqTrack's encoder layout: ``encoder(images_list)`` (templates, then the search image) -> ``[xz]``, the search
    tokens first."""

    def __init__(self) -> None:
        super().__init__()
        self.backbone = JointBackbone()

    def forward(self, images_list: list[torch.Tensor]) -> list[torch.Tensor]:
        tokens, _ = self.backbone(z=images_list[0], x=images_list[-1])
        return [torch.cat([tokens[:, 4:], tokens[:, :4]], dim=1)]


def test_a_list_of_images_and_search_tokens_first_bind_with_the_same_spec():
    torch.manual_seed(0)
    net = nn.ModuleDict({"encoder": ListEncoder()}).eval()
    spec = fa.HookSpec("encoder", "encoder", feature_key=0, image_input=("images_list", -1),
                       feature_tokens=fa.TokenMap(start=0, height=4, width=4))  # fmt: skip
    assert fa.HookSpec.from_dict(spec.to_dict()) == spec and spec.to_dict()["image_input"] == ["images_list", -1]
    fused = fa.attach(net, tiny_adapter(main_dim=DIM, out_norm="none"), TinySide(), spec=spec).eval()
    template, search = _images()
    with torch.no_grad():
        with fused.disabled():
            plain = net.encoder([template, search])[0]
        out = net.encoder([template, search])[0]
        again = net.encoder([template, search])[0]
        other = net.encoder([_images(seed=4)[0], search])[0]
    assert torch.equal(out[:, 16:], plain[:, 16:]) and not torch.allclose(out[:, :16], plain[:, :16])
    assert torch.equal(again, out) and fused.hooks.fused_reused == 2  # both samples of the same list: reused
    assert not torch.equal(other[:, :16], out[:, :16])  # another template in the list: computed anew
