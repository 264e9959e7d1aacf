"""save_adapter / load_adapter: adapter-only, atomic, strict, never unpickling."""

from __future__ import annotations

import json

import pytest
import torch

import fusion_adapter as fa
from safetensors.torch import load_file

from fusion_adapter.checkpoint import (
    CONFIG_FILE,
    FINETUNED_FILE,
    WEIGHTS_FILE,
    AdapterFileError,
    FormatWarning,
    adapter_identity,
)
from tests.helpers import DATA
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
    assert info.side_name == "tiny_side" and info.side_config == {"channels": 6} and info.training == {"epochs": 3}
    with pytest.warns(DeprecationWarning, match="AdapterInfo.side is deprecated; use AdapterInfo.side_name"):
        assert info.side == "tiny_side"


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
    description["format_version"] = 3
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
    assert info.side_name == "trans2seg_tiny" and info.side_config == {"pretrained": True}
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
    torch.manual_seed(0)
    net = fa.trackers.create("tomp_tiny", pretrained=True)
    side = fa.side_branches.create("trans2seg_tiny", pretrained=True)
    adapter = fa.FeatureFusionAdapter(64, (128,), d_model=32, num_layers=1, nhead=4, dim_feedforward=64)
    fa.attach(net, adapter, side, tracker="tomp_tiny").save(tmp_path)
    net = fa.trackers.create("tomp_tiny", pretrained=True)
    with pytest.raises(ValueError, match=r"not the ones this adapter was trained with.*pretrained=True"):
        fa.load_fused(tmp_path)
    with pytest.raises(ValueError, match="the net= you passed differs"):
        fa.load_fused(tmp_path, net=fa.trackers.create("tomp_tiny"))
    fa.load_fused(tmp_path, pretrained=True).detach()
    fa.load_fused(tmp_path, net=net).detach()
    fa.load_fused(tmp_path, verify=False).detach()


def test_an_adapter_trained_on_an_earlier_release_of_bundled_weights_fuses_with_that_release(tmp_path, monkeypatch):
    """A bundled network replaced by a better release (NAME.safetensors) keeps the old one as NAME.TAG.safetensors;
    load_fused(dir, pretrained=True) finds the release the adapter's frozen digest names, says so, and fuses with it."""
    import shutil

    from safetensors.torch import save_file

    import fusion_adapter.weights as bundled
    from fusion_adapter.checkpoint import EarlierWeightsWarning

    torch.manual_seed(0)
    trained_on = fa.trackers.create("tomp_tiny", pretrained=True)
    side = fa.side_branches.create("trans2seg_tiny", pretrained=True)
    adapter = fa.FeatureFusionAdapter(64, (128,), d_model=32, num_layers=1, nhead=4, dim_feedforward=64)
    fa.attach(trained_on, adapter, side, tracker="tomp_tiny").save(tmp_path / "adapter")
    weights = tmp_path / "weights"
    weights.mkdir()
    shutil.copy(bundled.bundled_weights("trans2seg_tiny"), weights)
    shutil.copy(bundled.bundled_weights("tomp_tiny"), weights / "tomp_tiny.r1.safetensors")
    current = load_file(bundled.bundled_weights("tomp_tiny"))
    newer = {k: v + 0.01 if v.is_floating_point() else v for k, v in current.items()}
    save_file(newer, weights / "tomp_tiny.safetensors")
    monkeypatch.setattr(bundled, "WEIGHTS_DIR", weights)
    assert bundled.earlier_releases() == ["r1"]
    original = trained_on.state_dict()

    with pytest.warns(EarlierWeightsWarning, match=r"release 'r1' of the bundled tomp_tiny.*pretrained='r1'"):
        fused = fa.load_fused(tmp_path / "adapter", pretrained=True)
    assert all(torch.equal(fused.net.state_dict()[k], v) for k, v in original.items())
    explicit = fa.load_fused(tmp_path / "adapter", pretrained="r1")  # asked for: no warning
    assert all(torch.equal(explicit.net.state_dict()[k], v) for k, v in original.items())
    with pytest.raises(FileNotFoundError, match=r"no bundled weights for 'tomp_tiny.r9'"):
        fa.trackers.create("tomp_tiny", pretrained="r9")
    (weights / "tomp_tiny.r1.safetensors").unlink()  # no release matches: the error names the fix as before
    with pytest.raises(ValueError, match=r"not the ones this adapter was trained with.*pretrained=True"):
        fa.load_fused(tmp_path / "adapter", pretrained=True)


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


# ----------------------------------------------------------------------------------------- format 2 and format 1
FORMAT1_E2E = DATA / "adapter-format1-e2e"


def test_an_adapter_folder_of_format_1_still_loads_with_its_fine_tuned_weights():
    """A run saved by the previous release (tomp_tiny + trans2seg_tiny, an end-to-end step that fine-tuned
    head.feature_extractor in place): load_fused puts its fine-tuned weights into modules_to_save, verifies the
    frozen parts as that release digested them, and fuses exactly as the run did when it was saved. It was trained on
    the first release of the bundled tomp_tiny weights, which load_fused finds and says it uses."""
    from fusion_adapter.checkpoint import EarlierWeightsWarning

    with pytest.warns(FormatWarning, match="format 1.*settings carry no checksum"), pytest.warns(
        EarlierWeightsWarning, match="release 'r1' of the bundled tomp_tiny"
    ):
        fused = fa.load_fused(FORMAT1_E2E, pretrained=True)
    info = fused.adapter.checkpoint_info
    assert (info.format_version, info.precision, info.finetuned.modules) == (1, "fp32", ("head.feature_extractor",))
    assert info.training["recipe"]["name"] == "format1-e2e" and "frozen_sha256" not in info.training
    expected = load_file(DATA / "adapter-format1-e2e-expected.safetensors")["fused_features"]
    torch.manual_seed(11)
    images = fa.IMAGENET(torch.rand(2, 3, 160, 160))
    plain = fa.trackers.create("tomp_tiny", pretrained="r1")
    with torch.no_grad():
        fused_features = fused.eval().net.head.feature_extractor(fused.net.extract_backbone_features(images)["layer3"])
        with fused.disabled():
            off = fused.net.head.feature_extractor(fused.net.extract_backbone_features(images)["layer3"])
        untouched = plain.head.feature_extractor(plain.extract_backbone_features(images)["layer3"])
    torch.testing.assert_close(fused_features, expected, rtol=0, atol=1e-5)
    assert torch.equal(off, untouched)  # the fine-tuned copy is not used while fusion is disabled
    with pytest.raises(ValueError, match="not the ones this adapter was trained with"), pytest.warns(FormatWarning):
        fa.load_fused(FORMAT1_E2E)  # a random tomp_tiny


def test_fused_save_records_typed_fields_that_load_fused_reads(tmp_path):
    torch.manual_seed(0)
    net, side = TinyTracker().eval(), TinySide()
    fused = fa.attach(net, tiny_adapter(), side, spec=TINY_SPEC, precision="auto", modules_to_save=["head.classifier"])
    fused.save(tmp_path, note="kept")
    description = json.loads((tmp_path / CONFIG_FILE).read_text())
    assert description["format_version"] == 2 and description["precision"] == "auto"
    assert description["finetuned"]["modules"] == ["head.classifier"] and description["training"] == {"note": "kept"}
    assert description["tracker"]["hook_spec"] == TINY_SPEC.to_dict() and description["frozen_sha256"]
    assert sorted(p.name for p in tmp_path.iterdir()) == [CONFIG_FILE, WEIGHTS_FILE, FINETUNED_FILE]
    fused.detach()
    loaded = fa.load_fused(tmp_path, net=net, side=side)
    assert loaded.modules_to_save == ("head.classifier",) and loaded.precision.requested == "auto"
    assert loaded.adapter.checkpoint_info.adapter_sha256 == description["adapter_sha256"]
    with pytest.raises(TypeError, match=r"save_adapter records no \['frozen_sha256', 'precision'\].*FusedModel.save"):
        fa.save_adapter(tmp_path / "x", tiny_adapter(), precision="bf16", frozen_sha256="0" * 64)


@pytest.mark.parametrize(
    ("edit", "value"),
    [(("adapter", "nhead"), 1), (("adapter", "side_only"), True), (("precision",), "bf16"),
     (("frozen_sha256",), "0" * 64), (("finetuned",), {"modules": ["head"], "sha256": None})],
)  # fmt: skip
def test_an_edited_setting_is_refused_because_it_would_change_the_adapters_output(saved, edit, value):
    """Regression: editing nhead 4 -> 2 or side_only -> true in adapter.json loaded fine, changed the outputs and kept
    the same identity in results records; every setting that changes an output is covered by adapter_sha256."""
    _, directory = saved
    description = json.loads((directory / CONFIG_FILE).read_text())
    target = description
    for key in edit[:-1]:
        target = target[key]
    target[edit[-1]] = value
    (directory / CONFIG_FILE).write_text(json.dumps(description))
    with pytest.raises(fa.FusionAdapterError, match=r"was edited after it was saved.*adapter_sha256"):
        fa.load_adapter(directory)


def test_the_training_record_is_free_to_change_and_identities_differ_between_adapters(saved, tmp_path):
    adapter, directory = saved
    description = json.loads((directory / CONFIG_FILE).read_text())
    description["training"]["epochs"] = 4  # notes about the run are not part of what the adapter computes
    (directory / CONFIG_FILE).write_text(json.dumps(description))
    info = fa.load_adapter(directory)[1]
    side = fa.side_branches.create("tiny_side", channels=6)
    assert info.adapter_sha256 == description["adapter_sha256"] == adapter_identity(adapter, BINDING, side)
    other = tiny_adapter(use_query=False)
    assert adapter_identity(other, tracker=BINDING) != adapter_identity(adapter, tracker=BINDING)


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ('["not", "an", "object"]', "a JSON list where an object is expected"),
        ('{"format": "fusion-adapter", "format_version": "1.0"}', "format_version must be a whole number"),
        ('{"format": "fusion-adapter", "format_version": null}', "format_version must be a whole number"),
        ('{"format": "fusion-adapter", "format_version": 2}', "adapter must be an object, found None"),
        ('{"format": "fusion-adapter", "format_version": 2, "adapter": {"main_dim": "x"}}', "do not describe one"),
        ('{"format": "fusion-adapter", "format_version": 2, "adapter": {}, "side": {"a": 1}}', "side must be a list"),
        ('{"format": "fusion-adapter", "format_version": 2, "adapter": {}, "tracker": []}', "tracker must be an object"),
        ("{not json", "not valid JSON"),
    ],
)
def test_a_damaged_description_is_a_clear_error_never_a_traceback(saved, text, message):
    """Regression: format_version "1.0" or null, a missing adapter key or a JSON list raised ValueError, TypeError,
    KeyError or AttributeError tracebacks in track, export and vot."""
    _, directory = saved
    (directory / CONFIG_FILE).write_text(text)
    for verify in (True, False):
        with pytest.raises(AdapterFileError, match=message):
            fa.load_adapter(directory, verify=verify)
