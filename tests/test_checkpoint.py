"""save_adapter / load_adapter: adapter-only, atomic, strict, never unpickling."""

from __future__ import annotations

import json

import pytest
import torch

import fusion_adapter as fa
from fusion_adapter.checkpoint import CONFIG_FILE, WEIGHTS_FILE
from tests.tiny_models import TINY_SPEC, TinySide, TinyTracker, tiny_adapter

BINDING = fa.TrackerBinding(hook_spec=TINY_SPEC, feature_dim=8, feature_stride=8, build_network=TinyTracker)


@pytest.fixture
def tiny_side_registered():
    fa.register_side_branch("tiny_side", TinySide)
    yield "tiny_side"
    fa.side_branches.unregister("tiny_side")


@pytest.fixture
def saved(tmp_path, tiny_side_registered):
    torch.manual_seed(0)
    adapter = tiny_adapter(use_query=False).eval()
    side = fa.side_branches.create("tiny_side", channels=6)
    fa.save_adapter(tmp_path / "ckpt", adapter, tracker=BINDING, side=side, epochs=3)
    return adapter, tmp_path / "ckpt"


def test_round_trip_gives_the_same_function_and_description(saved):
    adapter, directory = saved
    loaded, info = fa.load_adapter(directory)
    main, side = torch.randn(2, 8, 4, 4), [torch.randn(2, 6, 4, 4)]
    torch.testing.assert_close(loaded.eval()(main, side), adapter(main, side), rtol=0, atol=0)
    assert info.config == adapter.config and info.library_version == fa.__version__
    assert info.hook_spec == TINY_SPEC and info.feature_dim == 8
    assert info.side == "tiny_side" and info.side_config == {"channels": 6} and info.extra == {"epochs": 3}


def test_directory_holds_only_the_adapter(saved):
    _, directory = saved
    assert sorted(p.name for p in directory.iterdir()) == [CONFIG_FILE, WEIGHTS_FILE]
    description = json.loads((directory / CONFIG_FILE).read_text())
    assert description["library_version"] == fa.__version__ and description["adapter"]["use_query"] is False


def test_truncated_weights_are_refused(saved):
    _, directory = saved
    path = directory / WEIGHTS_FILE
    path.write_bytes(path.read_bytes()[:-100])
    with pytest.raises(ValueError, match="truncated or corrupted"):
        fa.load_adapter(directory)


def test_corrupted_weights_without_checksum_are_refused(saved):
    _, directory = saved
    description = json.loads((directory / CONFIG_FILE).read_text())
    del description["weights_sha256"]
    (directory / CONFIG_FILE).write_text(json.dumps(description))
    (directory / WEIGHTS_FILE).write_bytes(b"\x00" * 64)
    with pytest.raises(ValueError, match="records no weights_sha256.*verify=False"):
        fa.load_adapter(directory)  # without a checksum nothing loads unless asked for explicitly
    with pytest.raises(ValueError, match="not a readable safetensors file"):
        fa.load_adapter(directory, verify=False)


def test_newer_format_is_refused(saved):
    _, directory = saved
    description = json.loads((directory / CONFIG_FILE).read_text())
    description["format_version"] = 2
    (directory / CONFIG_FILE).write_text(json.dumps(description))
    with pytest.raises(ValueError, match="upgrade fusion-adapter"):
        fa.load_adapter(directory)


def test_weights_that_do_not_fit_the_config_are_refused(saved):
    _, directory = saved
    description = json.loads((directory / CONFIG_FILE).read_text())
    description["adapter"]["num_layers"] = 3
    description.pop("weights_sha256")
    (directory / CONFIG_FILE).write_text(json.dumps(description))
    with pytest.raises(ValueError, match="missing"):
        fa.load_adapter(directory, verify=False)


def test_missing_files_say_what_a_checkpoint_holds(tmp_path):
    with pytest.raises(FileNotFoundError, match="adapter.json"):
        fa.load_adapter(tmp_path)


def test_another_tracker_is_refused_at_load_and_at_attach(tmp_path):
    fa.register_tracker("tiny_ckpt_test", BINDING)
    try:
        fa.save_adapter(tmp_path, tiny_adapter(), tracker="tiny_ckpt_test")
        with pytest.raises(ValueError, match="not 'tomp50'"):
            fa.load_adapter(tmp_path, tracker="tomp50")
        adapter, info = fa.load_adapter(tmp_path)
        assert info.tracker == "tiny_ckpt_test"
        fa.register_tracker("tiny_ckpt_other", BINDING)
        with pytest.raises(ValueError, match="trained for tracker 'tiny_ckpt_test'"):
            fa.attach(TinyTracker(), adapter, TinySide(), tracker="tiny_ckpt_other")
        fa.attach(TinyTracker(), adapter, TinySide(), tracker="tiny_ckpt_test").detach()
    finally:
        fa.trackers.unregister("tiny_ckpt_test")
        if "tiny_ckpt_other" in fa.trackers.list():
            fa.trackers.unregister("tiny_ckpt_other")


def test_a_failed_write_leaves_the_previous_checkpoint_intact(saved, monkeypatch):
    adapter, directory = saved
    before = {p.name: p.read_bytes() for p in directory.iterdir()}

    def explode(*args, **kwargs):
        raise OSError("disk full")

    monkeypatch.setattr("fusion_adapter.checkpoint.os.replace", explode)
    with pytest.raises(OSError, match="disk full"):
        fa.save_adapter(directory, tiny_adapter(), tracker=BINDING)
    assert {p.name: p.read_bytes() for p in directory.iterdir()} == before


def test_extra_must_be_json(tmp_path):
    with pytest.raises(TypeError, match="JSON-serialisable"):
        fa.save_adapter(tmp_path, tiny_adapter(), losses=torch.zeros(2))


def test_load_fused_rebuilds_network_side_and_hooks(tmp_path):
    torch.manual_seed(0)
    fa.register_tracker("tiny_fused_test", BINDING)
    fa.register_side_branch("tiny_side_fused_test", TinySide)
    try:
        adapter = tiny_adapter().eval()
        side = fa.side_branches.create("tiny_side_fused_test", channels=6)
        fa.save_adapter(tmp_path, adapter, tracker="tiny_fused_test", side=side)
        net, side = TinyTracker(), TinySide()
        fused = fa.load_fused(tmp_path, net=net, side=side)
        images = torch.rand(2, 3, 32, 32)
        with torch.no_grad():
            out = fused(images)
            with fused.disabled():
                plain = net(images)
        assert out.shape == plain.shape and not torch.equal(out, plain)
        fused.detach()
        rebuilt = fa.load_fused(tmp_path)
        assert isinstance(rebuilt.net, TinyTracker) and isinstance(rebuilt.side[0], TinySide)
        rebuilt.detach()
    finally:
        fa.trackers.unregister("tiny_fused_test")
        fa.side_branches.unregister("tiny_side_fused_test")


def test_a_hand_saved_adapter_rebuilds_its_trained_side_branch(tmp_path):
    """Regression: save_adapter(side="trans2seg_tiny") without its settings made load_fused rebuild the branch
    untrained, silently. The branch now records how it was built."""
    torch.manual_seed(0)
    side = fa.side_branches.create("trans2seg_tiny", pretrained=True)
    adapter = fa.FeatureFusionAdapter(64, (128,), d_model=32, num_layers=1, nhead=4, dim_feedforward=64)
    fa.save_adapter(tmp_path / "a", adapter, tracker="tomp_tiny", side=side)
    info = fa.load_adapter(tmp_path / "a")[1]
    assert info.side == "trans2seg_tiny" and info.side_config == {"pretrained": True}
    rebuilt = fa.load_fused(tmp_path / "a", pretrained=True)
    for (name, a), (_, b) in zip(side.state_dict().items(), rebuilt.side[0].state_dict().items(), strict=True):
        assert torch.equal(a, b), name
    rebuilt.detach()

    from fusion_adapter.side.trans2seg import TINY, Trans2SegBranch

    by_hand = Trans2SegBranch(TINY)
    fa.save_adapter(tmp_path / "b", adapter, tracker="tomp_tiny", side=by_hand)
    with pytest.raises(ValueError, match="cannot rebuild.*pass side="):
        fa.load_fused(tmp_path / "b")
    with pytest.raises(TypeError, match="pass the side-branch module itself"):
        fa.save_adapter(tmp_path / "c", adapter, side="trans2seg_tiny")


def test_load_fused_refuses_frozen_weights_other_than_the_training_runs(tmp_path):
    """Regression: load_fused(dir) without pretrained=True built a randomly initialised tomp_tiny (another one in
    every process) and fused it silently, although adapter.json records the digest of the frozen parts."""
    from fusion_adapter.state_dict import combined_digest, frozen_part_checksums

    torch.manual_seed(0)
    net = fa.trackers.create("tomp_tiny", pretrained=True)
    side = fa.side_branches.create("trans2seg_tiny", pretrained=True)
    adapter = fa.FeatureFusionAdapter(64, (128,), d_model=32, num_layers=1, nhead=4, dim_feedforward=64)
    digest = combined_digest(frozen_part_checksums(net, side))
    fa.save_adapter(tmp_path, adapter, tracker="tomp_tiny", side=side, frozen_sha256=digest)
    with pytest.raises(ValueError, match=r"not the ones this adapter was trained with.*pretrained=True"):
        fa.load_fused(tmp_path)
    with pytest.raises(ValueError, match="the net= you passed differs"):
        fa.load_fused(tmp_path, net=fa.trackers.create("tomp_tiny"))
    fa.load_fused(tmp_path, pretrained=True).detach()
    fa.load_fused(tmp_path, net=net).detach()
    fa.load_fused(tmp_path, verify=False).detach()


def test_checkpoint_files_are_readable_by_others(saved):
    """Regression: mkstemp's private 0600 mode leaked into every atomically written file."""
    _, directory = saved
    for path in directory.iterdir():
        assert path.stat().st_mode & 0o044 == 0o044, path


def test_adapters_trained_by_earlier_releases_still_verify():
    """Regression: SideBranch gained aux-normalisation buffers for every branch, which changed the frozen digest of
    RGB branches, so load_fused refused adapters trained before (this one: dimp_tiny-synthetic, seed 0)."""
    from fusion_adapter.state_dict import combined_digest, frozen_part_checksums

    net = fa.trackers.create("dimp_tiny", pretrained=True)
    side = fa.side_branches.create("trans2seg_tiny", pretrained=True)
    recorded = "fd03784044b485504c1db233a048c6bb3dca376bae989c1448e17d3a6ebed21c"
    assert combined_digest(frozen_part_checksums(net, side)) == recorded
