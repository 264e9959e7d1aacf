"""attach(): the hook guarantees of DESIGN.md section 5, on a tiny ToMP-shaped network."""

from __future__ import annotations

import threading
from collections import OrderedDict

import pytest
import torch
from torch import nn

import fusion_adapter as fa
from fusion_adapter.errors import StateError
from tests.tiny_models import TINY_SPEC, TinySide, TinyTracker, tiny_adapter


def expected_fused(fused, images):
    """What fusion must give for ``images``: the adapter on that image's own main and side features."""
    with torch.no_grad(), fused.disabled():
        main = fused.net.head.feature_extractor(fused.net.feature_extractor(images)["layer3"])
        return fused.adapter(main, [branch(images) for branch in fused.side])


def test_detach_and_disabled_are_bit_identical(tiny_parts, images):
    net, adapter, side = tiny_parts
    net.eval()
    with torch.no_grad():
        before = net(images)
        fused = fa.attach(net, adapter, side, spec=TINY_SPEC)
        fused_out = fused(images)
        with fused.disabled():
            disabled_out = net(images)
        fused.detach()
        after = net(images)
    assert not torch.equal(fused_out, before)
    assert torch.equal(disabled_out, before)
    assert torch.equal(after, before)
    assert not net.feature_extractor._forward_hooks and not net.head.feature_extractor._forward_hooks


def test_detach_restores_flags(tiny_parts):
    net, adapter, side = tiny_parts
    net.train()
    net.head.classifier.weight.requires_grad_(False)
    fused = fa.attach(net, adapter, side, spec=TINY_SPEC)
    assert not net.training and not any(p.requires_grad for p in net.parameters())
    fused.detach()
    assert net.training and net.head.training
    assert net.feature_extractor.conv1.weight.requires_grad and not net.head.classifier.weight.requires_grad


def test_attaching_twice_is_refused_until_detached(tiny_parts):
    net, adapter, side = tiny_parts
    fused = fa.attach(net, adapter, side, spec=TINY_SPEC)
    with pytest.raises(RuntimeError, match="already has a fusion adapter"):
        fa.attach(net, tiny_adapter(), side, spec=TINY_SPEC)
    fused.detach()
    fa.attach(net, tiny_adapter(), side, spec=TINY_SPEC).detach()


def test_fused_output_is_the_adapter_on_the_images_own_features(tiny_parts, images):
    net, adapter, side = tiny_parts
    fused = fa.attach(net, adapter, side, spec=TINY_SPEC).eval()
    expected = expected_fused(fused, images)
    with torch.no_grad():
        got = net.head.feature_extractor(net.feature_extractor(images)["layer3"])
    torch.testing.assert_close(got, expected)
    fused.detach()


def test_memory_frames_replayed_in_other_batches_keep_their_own_side_features(tiny_parts):
    """pytracking's ToMP pattern: keep backbone features of memory frames, re-run the head on copies."""
    net, adapter, side = tiny_parts
    fused = fa.attach(net, adapter, side, spec=TINY_SPEC).eval()
    torch.manual_seed(3)
    frames = [torch.rand(1, 3, 32, 32) for _ in range(6)]
    memory: list[torch.Tensor] = []
    with torch.no_grad():
        for frame in frames:
            backbone = net.feature_extractor(frame)["layer3"]
            test_feat = net.head.feature_extractor(backbone)
            torch.testing.assert_close(test_feat, expected_fused(fused, frame))
            if memory:
                stored = torch.cat([m.clone() for m in reversed(memory)])  # other order, other batch size, copies
                train_feat = net.head.feature_extractor(stored)
                expected = torch.cat([expected_fused(fused, frames[i]) for i in reversed(range(len(memory)))])
                torch.testing.assert_close(train_feat, expected)
            memory.append(backbone)
    fused.detach()


def test_batched_images_split_later_keep_their_pairing(tiny_parts, images):
    net, adapter, side = tiny_parts
    fused = fa.attach(net, adapter, side, spec=TINY_SPEC).eval()
    with torch.no_grad():
        backbone = net.feature_extractor(images)["layer3"]
        reordered = net.head.feature_extractor(backbone[[2, 0]])
    expected = torch.cat([expected_fused(fused, images[i : i + 1]) for i in (2, 0)])
    torch.testing.assert_close(reordered, expected)
    fused.detach()


class MinimalTracker(nn.Module):
    """The least network with ToMP's two hook points, so a long sequence replays in a second."""

    def __init__(self) -> None:
        super().__init__()
        self.feature_extractor = nn.Conv2d(3, 4, 4, stride=4)
        self.head = nn.Module()
        self.head.feature_extractor = nn.Conv2d(4, 4, 1)


LONG_SEQUENCE = 1_000  # 60 times the cache bound: far more frames than any cache could hold unbounded


def test_bookkeeping_is_bounded_over_a_long_sequence():
    torch.manual_seed(0)
    net = MinimalTracker()
    adapter = tiny_adapter(main_dim=4, side_dims=(3,), d_model=8, num_layers=1, dim_feedforward=8, projection_dim=8)
    fused = fa.attach(net, adapter, nn.Conv2d(3, 3, 4, stride=4), spec=TINY_SPEC, cache_size=16).eval()
    hooks = fused.hooks
    initial = torch.rand(1, 3, 8, 8)
    with torch.no_grad():
        init_backbone = net.feature_extractor(initial)
        latest = init_backbone
        for step in range(LONG_SEQUENCE):
            backbone = net.feature_extractor(initial + 1e-3 * (step + 1))
            net.head.feature_extractor(torch.cat([init_backbone, latest, backbone]))
            if step % 50 == 0:
                latest = backbone
            assert len(hooks.side_cache) <= hooks.side_cache.capacity <= 16
            assert len(hooks.fused_cache) <= hooks.fused_cache.capacity <= 16
        torch.testing.assert_close(net.head.feature_extractor(init_backbone), expected_fused_minimal(fused, initial))
    assert hooks.fused_computed == LONG_SEQUENCE + 1  # one new frame each step, plus the initial frame once
    fused.detach()


def expected_fused_minimal(fused, images):
    with torch.no_grad(), fused.disabled():
        main = fused.net.head.feature_extractor(fused.net.feature_extractor(images))
        return fused.adapter(main, [branch(images) for branch in fused.side])


def test_eval_pays_the_adapter_once_per_new_frame_and_training_reuses_nothing(tiny_parts):
    net, adapter, side = tiny_parts
    fused = fa.attach(net, adapter, side, spec=TINY_SPEC).eval()
    hooks = fused.hooks
    frames = [torch.rand(1, 3, 32, 32) for _ in range(5)]
    with torch.no_grad():
        memory = net.feature_extractor(frames[0])["layer3"]
        net.head.feature_extractor(memory)
        for frame in frames[1:]:
            backbone = net.feature_extractor(frame)["layer3"]
            net.head.feature_extractor(torch.cat([memory, backbone]))
    assert hooks.fused_computed == len(frames)
    assert hooks.fused_reused == len(frames) - 1
    fused.train()
    computed = hooks.fused_computed
    backbone = net.feature_extractor(frames[1])["layer3"]
    net.head.feature_extractor(torch.cat([memory, backbone]))
    assert hooks.fused_computed == computed + 2
    fused.detach()


def test_changed_adapter_weights_are_not_served_from_the_cache(tiny_parts, images):
    net, adapter, side = tiny_parts
    fused = fa.attach(net, adapter, side, spec=TINY_SPEC).eval()
    with torch.no_grad():
        first = fused(images)
        for p in adapter.parameters():
            p.add_(0.01)
        second = fused(images)
    assert not torch.equal(first, second)
    torch.testing.assert_close(
        net.head.feature_extractor(net.feature_extractor(images)["layer3"]), expected_fused(fused, images)
    )
    fused.detach()


def test_two_fused_networks_in_one_process_do_not_mix(images):
    torch.manual_seed(0)
    parts_a = (TinyTracker(), tiny_adapter(), TinySide())
    parts_b = (TinyTracker(), tiny_adapter(), TinySide())
    fused_a = fa.attach(*parts_a, spec=TINY_SPEC).eval()
    fused_b = fa.attach(*parts_b, spec=TINY_SPEC).eval()
    with torch.no_grad():
        back_a = parts_a[0].feature_extractor(images)["layer3"]
        back_b = parts_b[0].feature_extractor(images.flip(-1))["layer3"]
        out_a = parts_a[0].head.feature_extractor(back_a)
        out_b = parts_b[0].head.feature_extractor(back_b)
    torch.testing.assert_close(out_a, expected_fused(fused_a, images))
    torch.testing.assert_close(out_b, expected_fused(fused_b, images.flip(-1)))
    fused_a.detach()
    fused_b.detach()


def test_one_network_used_from_two_threads_does_not_mix(tiny_parts):
    net, adapter, side = tiny_parts
    fused = fa.attach(net, adapter, side, spec=TINY_SPEC).eval()
    torch.manual_seed(5)
    sequences = [[torch.rand(1, 3, 32, 32) for _ in range(20)] for _ in range(2)]
    results: dict[int, list[torch.Tensor]] = {0: [], 1: []}
    errors: list[BaseException] = []

    def run(index: int) -> None:
        try:
            with torch.no_grad():
                for frame in sequences[index]:
                    backbone = net.feature_extractor(frame)["layer3"]
                    results[index].append(net.head.feature_extractor(backbone))
        except BaseException as exc:  # surfaced in the main thread
            errors.append(exc)

    threads = [threading.Thread(target=run, args=(i,)) for i in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors
    for index in range(2):
        for frame, got in zip(sequences[index], results[index]):
            torch.testing.assert_close(got, expected_fused(fused, frame))
    fused.detach()


def test_frozen_parts_stay_frozen_and_only_adapter_tensors_change(tiny_parts, images):
    net, adapter, side = tiny_parts
    fused = fa.attach(net, adapter, side, spec=TINY_SPEC)
    fused.train()
    assert fused.adapter.training and not net.training and not net.feature_extractor.bn1.training and not side.training
    assert all(not p.requires_grad for p in list(net.parameters()) + list(side.parameters()))
    frozen = {**net.state_dict(), **{f"side.{k}": v for k, v in side.state_dict().items()}}
    frozen_before = {k: v.clone() for k, v in frozen.items()}
    adapter_before = {k: v.clone() for k, v in adapter.state_dict().items()}
    optimizer = torch.optim.AdamW([p for _, p in fused.trainable_parameters()], lr=1e-2)
    loss = fused(images).square().mean()
    loss.backward()
    optimizer.step()
    frozen_after = {**net.state_dict(), **{f"side.{k}": v for k, v in side.state_dict().items()}}
    for key, value in frozen_before.items():
        assert value.numpy().tobytes() == frozen_after[key].numpy().tobytes(), key
    assert any(not torch.equal(adapter_before[k], v) for k, v in adapter.state_dict().items())
    assert {n for n, _ in fused.trainable_parameters()} == {f"adapter.{n}" for n, _ in adapter.named_parameters()}
    fused.detach()


def test_trainable_parameter_report(tiny_parts):
    net, adapter, side = tiny_parts
    fused = fa.attach(net, adapter, side, spec=TINY_SPEC)
    report = fused.trainable_parameters_report()
    n_adapter = sum(p.numel() for p in adapter.parameters())
    assert f"trainable params: {n_adapter:,}" in report and "trainable%" in report
    fused.detach()


def test_attribute_access_falls_through_to_the_network(tiny_parts):
    net, adapter, side = tiny_parts
    fused = fa.attach(net, adapter, side, spec=TINY_SPEC)
    assert fused.head is net.head and fused.feature_extractor is net.feature_extractor
    assert fused.detach() is net
    with pytest.raises(StateError, match="detached"):  # nothing reached through a detached model runs unfused
        fused.head  # noqa: B018 (the attribute access is what raises)


class DictBackboneTracker(nn.Module):
    """ATOM-shaped: the backbone returns a dict and its 'layer3' entry is what gets fused."""

    def __init__(self) -> None:
        super().__init__()
        self.feature_extractor = TinyTracker().feature_extractor
        self.head = nn.Conv2d(16, 1, 1)

    def forward(self, images):
        return self.head(self.feature_extractor(images)["layer3"])


def test_one_entry_of_a_dict_output_is_replaced_and_the_rest_kept(images):
    torch.manual_seed(0)
    net = DictBackboneTracker()
    spec = fa.HookSpec("feature_extractor", "feature_extractor", feature_key="layer3")
    adapter = tiny_adapter(main_dim=16, out_norm="none")
    fused = fa.attach(net, adapter, TinySide(), spec=spec).eval()
    with torch.no_grad():
        out = net.feature_extractor(images)
        with fused.disabled():
            plain = net.feature_extractor(images)
    assert isinstance(out, OrderedDict) and list(out) == ["layer2", "layer3"]
    assert torch.equal(out["layer2"], plain["layer2"]) and not torch.equal(out["layer3"], plain["layer3"])
    fused.detach()


class TupleHead(nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.conv = nn.Conv2d(16, 8, 1)

    def forward(self, x):
        return (x.mean(), self.conv(x))


def test_one_entry_of_a_tuple_output_is_replaced(images):
    torch.manual_seed(0)
    net = TinyTracker()
    net.head.feature_extractor = TupleHead()
    spec = fa.HookSpec("feature_extractor", "head.feature_extractor", feature_key=1)
    fused = fa.attach(net, tiny_adapter(), TinySide(), spec=spec).eval()
    with torch.no_grad():
        backbone = net.feature_extractor(images)["layer3"]
        first, fused_map = net.head.feature_extractor(backbone)
        with fused.disabled():
            plain_first, plain_map = net.head.feature_extractor(backbone)
    assert torch.equal(first, plain_first) and not torch.equal(fused_map, plain_map)
    fused.detach()


def test_several_side_branches_each_feed_a_token(images):
    torch.manual_seed(0)
    net = TinyTracker()
    adapter = tiny_adapter(side_dims=(6, 3))
    fused = fa.attach(net, adapter, [TinySide(6), TinySide(3)], spec=TINY_SPEC).eval()
    with torch.no_grad():
        assert fused(images).shape == (3, 1, 4, 4)
    fused.detach()


def test_a_registered_binding_gives_the_hook_points_and_checks_dims(tiny_parts):
    net, adapter, side = tiny_parts
    binding = fa.TrackerBinding(hook_spec=TINY_SPEC, feature_dim=8, feature_stride=8, build_network=TinyTracker)
    fused = fa.attach(net, adapter, side, tracker=binding)
    assert fused.spec == TINY_SPEC
    fused.detach()
    wide = fa.TrackerBinding(hook_spec=TINY_SPEC, feature_dim=256, feature_stride=16, build_network=TinyTracker)
    with pytest.raises(ValueError, match="main_dim=256"):
        fa.attach(net, adapter, side, tracker=wide)


def test_bad_module_path_lists_close_matches(tiny_parts):
    net, adapter, side = tiny_parts
    with pytest.raises(ValueError, match="head.feature_extractor"):
        fa.attach(net, adapter, side, spec=fa.HookSpec("feature_extractor", "head.feature_extracter"))


def test_tracker_or_spec_exactly_one(tiny_parts):
    net, adapter, side = tiny_parts
    with pytest.raises(ValueError, match="exactly one"):
        fa.attach(net, adapter, side)


def test_feature_module_that_never_ran_is_reported(images):
    class SkipsHead(TinyTracker):
        def forward(self, images):
            return self.feature_extractor(images)["layer3"]

    skipping = SkipsHead()
    fused = fa.attach(skipping, tiny_adapter(), TinySide(), spec=TINY_SPEC)
    with pytest.raises(RuntimeError, match="never 'head.feature_extractor'"):
        fused(images)
    fused.detach()


def test_features_whose_image_was_never_seen_are_an_error(tiny_parts):
    net, adapter, side = tiny_parts
    fused = fa.attach(net, adapter, side, spec=TINY_SPEC)
    with pytest.raises(RuntimeError, match="never passed 'feature_extractor'"):
        net.head.feature_extractor(torch.rand(1, 16, 4, 4))
    fused.detach()


def test_channel_mismatch_names_the_fix(images):
    net = TinyTracker(dim=8)
    fused = fa.attach(net, tiny_adapter(main_dim=8, side_dims=(4,)), TinySide(6), spec=TINY_SPEC)
    with pytest.raises(ValueError, match=r"side_dims=\(6,\)"):
        fused(images)
    fused.detach()


def test_side_branch_with_wrong_batch_cannot_be_paired(images):
    class OneMap(nn.Module):
        def forward(self, x):
            return torch.zeros(1, 6, 4, 4)

    fused = fa.attach(TinyTracker(), tiny_adapter(), OneMap(), spec=TINY_SPEC)
    with pytest.raises(ValueError, match="one map per image"):
        fused(images)
    fused.detach()


def test_non_finite_fused_output_raises(tiny_parts, images):
    net, adapter, side = tiny_parts
    fused = fa.attach(net, adapter, side, spec=TINY_SPEC)
    with torch.no_grad():
        adapter.phi[0].weight[0, 0] = float("nan")
    with pytest.raises(FloatingPointError, match="NaN/Inf"):
        fused(images)
    fused.detach()


def test_compiled_networks_are_refused(tiny_parts):
    net, adapter, side = tiny_parts
    with pytest.raises(TypeError, match="attach the adapter first"):
        fa.attach(torch.compile(net), adapter, side, spec=TINY_SPEC)


class TimmFeatureInfo:
    """timm's FeatureInfo object: channels() and reduction() per output."""

    def channels(self) -> list[int]:
        return [5]

    def reduction(self) -> list[int]:
        return [4]


@pytest.mark.parametrize(
    "declared",
    [
        [{"num_chs": 5, "reduction": 4, "module": "layer1"}],  # timm's list of dicts
        TimmFeatureInfo(),  # timm's object
        [fa.side.FeatureInfo(5, 4)],  # ours
    ],
    ids=["timm-dicts", "timm-object", "feature-info"],
)
def test_side_branches_that_declare_feature_info_are_checked_at_attach(tiny_parts, declared):
    net, adapter, side = tiny_parts
    side.feature_info = declared
    with pytest.raises(ValueError, match=r"side_dims=\(5,\)"):
        fa.attach(net, adapter, side, spec=TINY_SPEC)
    side.feature_info = [{"num_chs": 6, "reduction": 4}]  # what the adapter expects: attach goes ahead
    fa.attach(net, adapter, side, spec=TINY_SPEC).detach()


def test_an_adapter_must_write_features_of_the_norm_the_head_reads(tiny_parts):
    net, _, side = tiny_parts
    binding = fa.TrackerBinding(
        hook_spec=TINY_SPEC, feature_dim=8, feature_stride=8, build_network=TinyTracker, feature_norm_scale=0.125
    )
    assert binding.output_norm_scale == 0.125
    with pytest.raises(ValueError, match=r"scale 0\.353553 but .* scale 0\.125.*out_norm_scale=0\.125"):
        fa.attach(net, tiny_adapter(), side, tracker=binding)  # default scale sqrt(1/8)
    fa.attach(net, tiny_adapter(out_norm_scale=0.125), side, tracker=binding).detach()
    fa.attach(net, tiny_adapter(out_norm="none"), side, tracker=binding).detach()  # no norm: nothing to match


class DictHead(nn.Module):
    """A head feature module that returns a one-entry dict, as some trackers' feature blocks do."""

    def __init__(self) -> None:
        super().__init__()
        self.conv = nn.Conv2d(16, 8, 1)

    def forward(self, x: torch.Tensor) -> dict:
        return {"features": self.conv(x)}


def test_a_one_entry_dict_output_needs_no_key_in_the_hooks_and_the_export_path_alike(images):
    from fusion_adapter.export import FusedFeaturePath

    torch.manual_seed(0)
    net = TinyTracker()
    net.head.feature_extractor = DictHead()
    net.head.forward = lambda feat: net.head.feature_extractor(feat)["features"]
    adapter = tiny_adapter().eval()
    fused = fa.attach(net, adapter, TinySide(), spec=TINY_SPEC).eval()
    with torch.no_grad():
        hooked = net.head.feature_extractor(net.feature_extractor(images)["layer3"])["features"]
        direct = FusedFeaturePath.from_fused(fused, backbone_key="layer3")(images)
    torch.testing.assert_close(direct, hooked)
    fused.detach()


def test_adapters_for_raw_features_end_without_the_l2_norm(tiny_parts):
    net, _, side = tiny_parts
    raw = fa.TrackerBinding(
        hook_spec=TINY_SPEC, feature_dim=8, feature_stride=8, build_network=TinyTracker, feature_norm="none"
    )
    assert raw.adapter_defaults() == {"main_dim": 8, "out_norm": "none"} and raw.output_norm_scale is None
    with pytest.raises(ValueError, match="raw features.*out_norm='none'"):
        fa.attach(net, tiny_adapter(), side, tracker=raw)
    side.feature_info = [{"num_chs": 6, "reduction": 4}]
    adapter = fa.FeatureFusionAdapter.for_tracker(raw, side, d_model=16, num_layers=1, nhead=2, dim_feedforward=32)
    assert adapter.config.out_norm == "none" and adapter.config.side_dims == (6,)
    fa.attach(net, adapter, side, tracker=raw).detach()
    with pytest.raises(ValueError, match="feature_norm must be one of"):
        fa.TrackerBinding(hook_spec=TINY_SPEC, feature_dim=8, feature_stride=8, build_network=TinyTracker,
                          feature_norm="instance")
