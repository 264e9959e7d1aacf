"""Trans2Seg side branches: shapes, metadata, freezing, preprocessing, segmentron checkpoint mapping."""

from __future__ import annotations

import math
from dataclasses import replace

import pytest
import torch
import torch.nn.functional as F

import fusion_adapter as fa
from fusion_adapter.side import IMAGENET_MEAN, IMAGENET_STD, FeatureInfo, load_trans2seg, load_trans2seg_weights
from fusion_adapter.side.trans2seg import TINY, Trans2SegBranch

SEGMENTRON_VIT = "transformer_head.transformer.vit."


def test_builtins_are_registered() -> None:
    assert {"module", "onnx", "trans2seg", "trans2seg_tiny"} <= set(fa.side_branches.list())
    assert fa.side_branches.list("trans2seg*") == ["trans2seg", "trans2seg_tiny"]


def test_tiny_outputs_declared_features_and_is_frozen() -> None:
    side = fa.side_branches.create("trans2seg_tiny")
    assert side.feature_info == [FeatureInfo(128, 16, "encoder")]
    assert not side.training and all(not p.requires_grad for p in side.parameters())
    side.train()
    assert not side.training and not any(m.training for m in side.modules())
    out = side(torch.randn(2, 3, 96, 80))
    assert out.shape == (2, 128, 6, 5) and not out.requires_grad
    side.unfreeze().train()
    assert side.training and all(p.requires_grad for p in side.parameters())


def test_medium_matches_the_paper_configuration() -> None:
    side = fa.side_branches.create("trans2seg")
    shapes = {k: tuple(v.shape) for k, v in side.state_dict().items()}
    assert side.feature_info[0].channels == 256 and side.feature_info[0].stride == 16
    assert shapes["encoder.conv1.0.weight"] == (64, 3, 3, 3)          # deep stem 64-64-128
    assert shapes["encoder.conv1.6.weight"] == (128, 64, 3, 3)
    assert shapes["encoder.bn1.weight"] == (128,)
    assert shapes["encoder.layer4.2.conv3.weight"] == (2048, 512, 1, 1)
    assert shapes["vit.hybrid_embed.proj.weight"] == (256, 2048)
    assert shapes["vit.pos_embed"] == (1, 32 * 32 + 1, 256)
    assert shapes["vit.blocks_encoder.0.attn.qkv.weight"] == (768, 256)
    assert "vit.blocks_encoder.0.attn.qkv.bias" not in shapes
    assert shapes["vit.blocks_encoder.3.mlp.fc1.weight"] == (768, 256)   # MLP ratio 3
    assert "vit.blocks_encoder.4.norm1.weight" not in shapes               # 4 layers
    assert side.vit.blocks_encoder[0].attn.num_heads == 8
    assert not any(k.startswith("encoder.fc") for k in shapes)
    # output stride 16: layer4 is dilated, not strided
    assert side.encoder.layer4[0].conv2.stride == (1, 1) and side.encoder.layer4[1].conv2.dilation == (2, 2)


def _reference_encoder(branch: Trans2SegBranch, x: torch.Tensor) -> torch.Tensor:
    """Trans2Seg's encoder written out from the paper's description, with the branch's weights."""
    sd = branch.state_dict()
    c4 = branch.encoder(x)["layer4"]
    n, _, h, w = c4.shape
    d, heads = branch.config.embed_dim, branch.config.num_heads
    tokens = c4.flatten(2).transpose(1, 2) @ sd["vit.hybrid_embed.proj.weight"].T + sd["vit.hybrid_embed.proj.bias"]
    tokens = torch.cat([sd["vit.cls_token"].expand(n, 1, d), tokens], 1)
    grid = branch.vit.pos_grid
    pos = sd["vit.pos_embed"][:, 1:].reshape(1, grid, grid, d).permute(0, 3, 1, 2)
    pos = F.interpolate(pos, (h, w), mode="bilinear", align_corners=True).flatten(2).transpose(1, 2)
    tokens = tokens + torch.cat([sd["vit.pos_embed"][:, :1], pos], 1)
    for i in range(branch.config.depth):
        p = f"vit.blocks_encoder.{i}."
        y = F.layer_norm(tokens, (d,), sd[p + "norm1.weight"], sd[p + "norm1.bias"])
        q, k, v = (y @ sd[p + "attn.qkv.weight"].T).split(d, dim=-1)
        split = lambda t: t.reshape(n, -1, heads, d // heads).transpose(1, 2)  # noqa: E731
        attn = (split(q) @ split(k).transpose(-1, -2) / math.sqrt(d // heads)).softmax(-1)
        mixed = (attn @ split(v)).transpose(1, 2).reshape(n, -1, d)
        tokens = tokens + mixed @ sd[p + "attn.proj.weight"].T + sd[p + "attn.proj.bias"]
        y = F.layer_norm(tokens, (d,), sd[p + "norm2.weight"], sd[p + "norm2.bias"])
        y = F.gelu(y @ sd[p + "mlp.fc1.weight"].T + sd[p + "mlp.fc1.bias"]) @ sd[p + "mlp.fc2.weight"].T
        tokens = tokens + y + sd[p + "mlp.fc2.bias"]
    tokens = F.layer_norm(tokens, (d,), sd["vit.norm.weight"], sd["vit.norm.bias"])[:, 1:]
    return tokens.reshape(n, h, w, d).permute(0, 3, 1, 2)


def test_encoder_computes_trans2seg_encoder() -> None:
    torch.manual_seed(0)
    branch = Trans2SegBranch(TINY)
    x = torch.randn(2, 3, 64, 96)
    with torch.no_grad():
        assert torch.allclose(branch.forward_features(x), _reference_encoder(branch, x), atol=1e-5)


def test_preprocessing_undoes_tracker_norm_and_resizes() -> None:
    branch = Trans2SegBranch(
        TINY, tracker_mean=(0.5, 0.5, 0.5), tracker_std=(0.5, 0.5, 0.5), input_size=(64, 64)
    )
    images = torch.rand(1, 3, 32, 48) * 2 - 1
    rgb = images * 0.5 + 0.5
    own = (rgb - torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1)) / torch.tensor(IMAGENET_STD).view(1, 3, 1, 1)
    pre = branch.preprocess(images)
    assert pre.shape == (1, 3, 64, 64)
    assert torch.allclose(Trans2SegBranch(TINY, tracker_mean=(0.5,) * 3, tracker_std=(0.5,) * 3).preprocess(images), own, atol=1e-6)
    with pytest.raises(ValueError, match=r"\(B, 3, H, W\)"):
        branch(torch.randn(1, 1, 32, 32))


def _segmentron_state_dict(branch: Trans2SegBranch) -> dict[str, torch.Tensor]:
    """The branch's weights under Trans2Seg/segmentron names, plus decoder, classifier and DDP prefix."""
    state = {}
    for key, value in branch.state_dict().items():
        name = SEGMENTRON_VIT + key[len("vit.") :] if key.startswith("vit.") else key
        state["module." + name] = value.clone()
    d = branch.config.embed_dim
    state["module." + SEGMENTRON_VIT + "cls_embed"] = torch.zeros(1, 12, d)
    state["module." + SEGMENTRON_VIT + "blocks_decoder.0.attn.fc_q.weight"] = torch.zeros(d, d)
    state["module.transformer_head.lay1.conv.weight"] = torch.zeros(4)
    state["module.transformer_head.pred.weight"] = torch.zeros(1, 64, 1, 1)
    state["module.encoder.fc.weight"] = torch.zeros(1000, 4 * 8 * branch.config.base_width)
    return state


def test_loads_segmentron_checkpoint_and_ignores_decoder(tmp_path) -> None:
    torch.manual_seed(1)
    source = Trans2SegBranch(TINY)
    path = tmp_path / "trans2seg.pth"
    torch.save({"state_dict": _segmentron_state_dict(source)}, path)
    side = fa.side_branches.create("trans2seg_tiny", checkpoint=path)
    images = torch.randn(1, 3, 64, 64)
    assert torch.equal(side(images), source(images))
    target = Trans2SegBranch(TINY)
    report = load_trans2seg_weights(target, _segmentron_state_dict(source))
    assert report.ok and len(report.loaded) == len(target.state_dict())
    assert len(report.ignored["decoder"]) == 4 and report.ignored["classifier"] == ["module.encoder.fc.weight"]
    assert "decoder" in str(report) and "on purpose" in str(report)
    assert side.load_report is not None and "ignored 4 decoder" in str(side.load_report)
    assert not target.training and not any(p.requires_grad for p in target.parameters())


def test_load_errors_name_the_keys() -> None:
    source = _segmentron_state_dict(Trans2SegBranch(TINY))
    missing = {k: v for k, v in source.items() if "blocks_encoder.1." not in k}
    with pytest.raises(ValueError, match=r"missing \d+ keys.*blocks_encoder\.1\..*strict=False"):
        load_trans2seg_weights(Trans2SegBranch(TINY), missing)
    report = load_trans2seg_weights(Trans2SegBranch(TINY), missing, strict=False)
    assert report.missing and all("blocks_encoder.1." in k for k in report.missing)
    extra = {**source, "module.something_else.weight": torch.zeros(2)}
    with pytest.raises(ValueError, match="unexpected 1 keys: module.something_else.weight"):
        load_trans2seg_weights(Trans2SegBranch(TINY), extra)
    with pytest.raises(ValueError, match="shape mismatch.*use 'trans2seg' for medium"):
        load_trans2seg_weights(Trans2SegBranch(replace(TINY, base_width=8)), source)


def test_positional_embedding_of_another_resolution_is_adopted() -> None:
    source = Trans2SegBranch(replace(TINY, pos_grid=8))
    target = Trans2SegBranch(TINY)
    report = load_trans2seg_weights(target, source.state_dict())
    assert report.ok and target.vit.pos_grid == 8
    images = torch.randn(1, 3, 160, 160)
    assert torch.equal(target(images), source(images))


def test_safetensors_roundtrip_keeps_config(tmp_path) -> None:
    config = replace(TINY, embed_dim=64, depth=1)
    branch = Trans2SegBranch(config)
    path = branch.save(tmp_path / "side.safetensors", extra={"seg_head.weight": torch.ones(1, 64, 1, 1)}, miou=0.5)
    loaded = load_trans2seg(path)
    assert loaded.config == config and loaded.frozen
    images = torch.randn(1, 3, 64, 64)
    assert torch.equal(loaded(images), branch(images))
    with pytest.raises(ValueError, match="shape mismatch"):
        fa.side_branches.create("trans2seg_tiny", checkpoint=path)


def test_backbone_only_resnet_checkpoint_fills_the_encoder() -> None:
    source = Trans2SegBranch(TINY)
    resnet = {k[len("encoder.") :]: v for k, v in source.state_dict().items() if k.startswith("encoder.")}
    resnet["fc.weight"] = torch.zeros(1000, 512)
    target = Trans2SegBranch(TINY)
    report = load_trans2seg_weights(target, resnet, strict=False)
    assert report.ignored["classifier"] == ["fc.weight"] and not report.unexpected
    assert report.missing and all(k.startswith("vit.") for k in report.missing)
    assert torch.equal(target.encoder.layer4[0].conv1.weight, source.encoder.layer4[0].conv1.weight)
