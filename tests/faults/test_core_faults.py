"""Issue 14, core / training / export half: each fault that was silent or misleading, and what it gets now."""

from __future__ import annotations

import json
import os
import shlex
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

import fusion_adapter as fa
from fusion_adapter.checkpoint import CONFIG_FILE, WEIGHTS_FILE
from fusion_adapter.errors import ContractError, FusionAdapterError, StateError
from fusion_adapter.trackers.pytracking_checkpoint import load_pytracking_checkpoint
from fusion_adapter.train import trainer as trainer_module
from fusion_adapter.train.checkpoints import INTERRUPTED, ResumeWarning, UnreadableCheckpointError, list_checkpoints
from fusion_adapter.weights import bundled_weights
from tests.helpers import TINY_RECIPE, tiny_recipe
from tests.test_tomp_tracker import synthetic_sequence
from tests.test_train import Scripted, train, with_objective
from tests.tiny_models import TINY_SPEC, TinySide, TinyTracker, tiny_adapter


def _conv_side(channels: int, stride: int) -> torch.nn.Module:
    conv = torch.nn.Sequential(torch.nn.Conv2d(3, channels, 3, stride=stride, padding=1), torch.nn.ReLU())
    return fa.side_branches.create("module", module=conv, channels=channels, stride=stride)


def _weights(directory: Path) -> dict[str, torch.Tensor]:
    return load_file(directory / WEIGHTS_FILE)


# ------------------------------------------------------------------------------------------ item 4
@pytest.mark.parametrize("tracker", ["tomp_tiny", "dimp_tiny"])
def test_trackers_bound_to_a_detached_fused_model_refuse_to_track(tracker):
    images, boxes = synthetic_sequence(frames=3, height=160, width=200)
    torch.manual_seed(0)
    net = fa.trackers.create(tracker)
    side = _conv_side(8, 8)
    adapter = fa.FeatureFusionAdapter.for_tracker(tracker, side, d_model=16, num_layers=1, nhead=2,
                                                  dim_feedforward=32, projection_dim=32)
    fused = fa.attach(net, adapter, side, tracker=tracker)
    online = fused.online_tracker()
    factory = fa.trackers.get(tracker).tracker_factory(fused)
    online.initialize(images[0], boxes[0])
    online.track(images[1])
    factory.initialize(images[0], boxes[0])
    assert fused.detach() is net  # the network itself, untouched
    for bound in (online, factory):
        with pytest.raises(StateError, match="detached.*plain network"):
            bound.track(images[2])
    with pytest.raises(StateError, match="detached"):
        fused.online_tracker()
    with pytest.raises(StateError, match="detached"):
        fused(torch.zeros(1, 3, 32, 32))
    with pytest.raises(StateError, match="detached"):
        fused.feature_extractor(torch.zeros(1, 3, 32, 32))
    plain = fa.trackers.get(tracker).tracker_factory(net)  # the plain network keeps working
    plain.initialize(images[0], boxes[0])
    assert np.isfinite(plain.track(images[1])[1])
    again = fa.attach(fused.net, adapter, side, tracker=tracker)  # the network attaches again
    assert again.net is net
    again.detach()


# ------------------------------------------------------------------------------------------ item 5
@pytest.fixture
def saved_adapter(tmp_path) -> Path:
    torch.manual_seed(0)
    return fa.save_adapter(tmp_path / "adapter", tiny_adapter().eval(), tracker=fa.TrackerBinding(
        hook_spec=TINY_SPEC, feature_dim=8, feature_stride=8, build_network=TinyTracker))


def test_an_adapter_without_its_checksum_loads_only_with_verify_false(saved_adapter):
    description = json.loads((saved_adapter / CONFIG_FILE).read_text())
    del description["weights_sha256"]
    (saved_adapter / CONFIG_FILE).write_text(json.dumps(description))
    with pytest.raises(FusionAdapterError, match="records no weights_sha256.*verify=False"):
        fa.load_adapter(saved_adapter)
    adapter, _ = fa.load_adapter(saved_adapter, verify=False)
    assert adapter.config.main_dim == 8
    with pytest.raises(FusionAdapterError, match="records no weights_sha256"):
        fa.load_fused(saved_adapter, net=TinyTracker(), side=TinySide())
    fused = fa.load_fused(saved_adapter, net=TinyTracker(), side=TinySide(), verify=False)  # passed through
    fused.detach()


def test_weights_holding_nan_are_refused_naming_the_tensor(saved_adapter, tmp_path):
    adapter, _ = fa.load_adapter(saved_adapter)
    with torch.no_grad():
        adapter.query.fill_(float("nan"))
    fa.save_adapter(tmp_path / "nan", adapter)  # a valid checksum of broken weights
    with pytest.raises(FusionAdapterError, match=r"NaN/Inf values in query\b.*earlier checkpoint"):
        fa.load_adapter(tmp_path / "nan")
    with pytest.raises(FusionAdapterError, match="NaN/Inf values in query"):
        fa.load_adapter(tmp_path / "nan", verify=False)  # verify=False skips the checksum only


# ------------------------------------------------------------------------------------------ item 6
def _identity_onnx(path: Path) -> None:
    """A valid ONNX file that computes something else than the adapter: fused = main."""
    import onnx
    from onnx import TensorProto, helper

    inputs = [helper.make_tensor_value_info(n, TensorProto.FLOAT, None) for n in ("main", "side0")]
    output = helper.make_tensor_value_info("fused", TensorProto.FLOAT, None)
    graph = helper.make_graph([helper.make_node("Identity", ["main"], ["fused"])], "wrong", inputs, [output])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    onnx.save(model, str(path))


def test_a_failed_export_leaves_the_previous_onnx_file_untouched(saved_adapter, tmp_path, monkeypatch, capsys):
    from fusion_adapter import export as export_module
    from fusion_adapter.cli import main

    out = tmp_path / "out" / "adapter.onnx"
    out.parent.mkdir()
    out.write_bytes(b"the previous export")

    def wrong_graph(module, inputs, path, *rest):
        _identity_onnx(path)

    monkeypatch.setattr(export_module, "_export", wrong_graph)  # parity fails for real, in onnxruntime
    assert main(["export", str(saved_adapter), "--out", str(out), "--feature-size", "4", "4"]) == 1
    err = capsys.readouterr().err
    assert err.startswith("error: ONNX output differs") and f"{out} was not written" in err and ".tmp" not in err

    def broken_exporter(module, inputs, path, *rest):
        path.write_bytes(b"half an ONNX fi")
        raise export_module.ExportError("the exporter failed half-way")

    monkeypatch.setattr(export_module, "_export", broken_exporter)
    with pytest.raises(export_module.ExportError):
        export_module.export_onnx(fa.load_adapter(saved_adapter)[0], out, feature_size=(4, 4))
    assert out.read_bytes() == b"the previous export"
    assert sorted(p.name for p in out.parent.iterdir()) == ["adapter.onnx"]  # no temporary file left


# ------------------------------------------------------------------------------------------ item 7
def test_resume_skips_a_truncated_checkpoint_with_a_warning_naming_it(synthetic_tiny, tmp_path):
    recipe = tiny_recipe(synthetic_tiny)
    straight = train(recipe, tmp_path / "straight")
    out = tmp_path / "run"
    with pytest.raises(KeyboardInterrupt):
        train(recipe, out, sigint_at=4)  # epoch-0001 and interrupted.safetensors (inside epoch 2)
    interrupted = out / "checkpoints" / INTERRUPTED
    interrupted.write_bytes(interrupted.read_bytes()[:200])  # truncated, as by a failing disk or a copy
    with pytest.warns(ResumeWarning, match=f"skipped .*{INTERRUPTED}.*resuming from .*epoch-0001"):
        resumed = train(recipe, out, resume=True)
    assert resumed.final_losses == straight.final_losses
    a, b = _weights(straight.adapter_dir), _weights(resumed.adapter_dir)
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert f"skipped an unreadable checkpoint, {interrupted}" in (out / "train.log").read_text()

    for _, path in list_checkpoints(out / "checkpoints"):
        path.write_bytes(b"")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ResumeWarning)
        with pytest.raises(UnreadableCheckpointError, match="no checkpoint in .* is readable"):
            train(recipe, out, resume=True)


# ------------------------------------------------------------------------------------------ item 8
def test_checkpoint_flags_override_a_recipes_pretrained_option(synthetic_tiny, tmp_path, capsys):
    from fusion_adapter.cli import main

    text = TINY_RECIPE.replace('name = "tomp_tiny"', 'name = "tomp_tiny"\noptions = { pretrained = true }')
    text = text.replace('name = "trans2seg_tiny"', 'name = "trans2seg_tiny"\noptions = { pretrained = true }')
    text = text[: text.index("[[steps]]")] + '[[steps]]\nname = "fused"\nepochs = 1\nsamples_per_epoch = 2\n'
    text += "batch_size = 2\n"
    path = tmp_path / "pretrained.toml"
    path.write_text(text)
    args = ["train", str(path), "--data", f"synthetic={synthetic_tiny}", "--out", str(tmp_path / "out"), "--quiet",
            "--tracker-checkpoint", str(bundled_weights("tomp_tiny")),
            "--side-checkpoint", str(bundled_weights("trans2seg_tiny"))]
    assert main(args) == 0, capsys.readouterr().err
    recorded = fa.load_adapter(tmp_path / "out" / "adapter")[1].extra["recipe"]
    assert recorded["tracker"]["checkpoint"] == str(bundled_weights("tomp_tiny"))
    assert recorded["tracker"]["options"] == {} and recorded["side"]["options"] == {}


# ------------------------------------------------------------------------------------------ item 9
def _scripted_cli(monkeypatch, **scripted) -> None:
    """Make the train command build its fused model with the Scripted objective of tests/test_train.py."""
    original = trainer_module.build_fused

    def build(recipe, device="cpu"):
        fused = original(recipe, device)
        return with_objective(fused, Scripted(fused.binding.objective, **scripted))

    monkeypatch.setattr(trainer_module, "build_fused", build)


def test_ctrl_c_in_the_train_command_names_the_checkpoint_and_the_resume_command(
    synthetic_tiny, tmp_path, monkeypatch, capsys
):
    from fusion_adapter.cli import main

    recipe = tmp_path / "tiny.toml"
    recipe.write_text(TINY_RECIPE)
    out = tmp_path / "out"
    argv = ["train", str(recipe), "--data", f"synthetic={synthetic_tiny}", "--out", str(out), "--quiet"]
    with monkeypatch.context() as patched:
        _scripted_cli(patched, sigint_at=4)
        assert main(argv) == 130
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("interrupted: training stopped; the last checkpoint is ")
    assert str(out / "checkpoints" / INTERRUPTED) in lines[0]
    command = lines[0].split("continue exactly with: ", 1)[1]
    assert command == f"fusion-adapter {shlex.join([*argv, '--resume'])}"
    assert main(shlex.split(command)[1:]) == 0  # the printed command continues the run to its end
    assert (out / "adapter" / CONFIG_FILE).is_file()

    second = tmp_path / "second"  # a second Ctrl-C stops at once: the last end-of-epoch checkpoint is named
    with monkeypatch.context() as patched:
        _scripted_cli(patched, interrupt_at=3)
        assert main([*argv[:-2], str(second), "--quiet"]) == 130
    line = capsys.readouterr().err.strip()
    assert f"the last checkpoint is {second / 'checkpoints' / 'epoch-0001.safetensors'}" in line
    assert line.endswith(" --resume")

    early = tmp_path / "early"
    with monkeypatch.context() as patched:
        _scripted_cli(patched, interrupt_at=1)
        assert main([*argv[:-2], str(early), "--quiet", "--resume"]) == 1  # no checkpoint to resume: refused
        assert "no checkpoint" in capsys.readouterr().err
        assert main([*argv[:-2], str(early), "--quiet"]) == 130
    line = capsys.readouterr().err.strip()
    assert "before its first checkpoint" in line and "--resume" not in line


# ----------------------------------------------------------------------------------------- item 10
def test_export_refuses_a_zero_feature_size(saved_adapter, tmp_path, capsys):
    from fusion_adapter.cli import main

    assert main(["export", str(saved_adapter), "--out", str(tmp_path / "a.onnx"), "--feature-size", "0", "0"]) == 1
    err = capsys.readouterr().err
    assert err.startswith("error: feature_size=(0, 0)") and "positive" in err
    assert not (tmp_path / "a.onnx").exists()


class _CallsTheNeckInside(torch.nn.Module):
    """A backbone that calls a module registered elsewhere (the neck) before it returns."""

    def __init__(self, backbone: torch.nn.Module) -> None:
        super().__init__()
        self.backbone = backbone

    def forward(self, images: torch.Tensor, neck: torch.nn.Module) -> torch.Tensor:
        return neck(self.backbone(images)["layer3"])


class _Shared(torch.nn.Module):
    def __init__(self) -> None:
        super().__init__()
        tracker = TinyTracker()
        self.feature_extractor = _CallsTheNeckInside(tracker.feature_extractor)
        self.neck = tracker.head.feature_extractor

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        return self.feature_extractor(images, self.neck)


def test_a_feature_module_that_runs_inside_the_image_module_is_named(images):
    inside = fa.HookSpec("feature_extractor", "feature_extractor.layer3")
    with pytest.raises(ContractError, match=r"'feature_extractor.layer3' is inside HookSpec.image_module "
                                            r"'feature_extractor'.*e\.g\. the backbone"):
        fa.attach(TinyTracker(), tiny_adapter(main_dim=16), TinySide(), spec=inside)
    fused = fa.attach(_Shared(), tiny_adapter(), TinySide(), spec=fa.HookSpec("feature_extractor", "neck"))
    with pytest.raises(ContractError, match="'neck' ran while 'feature_extractor' was still running"):
        fused(images)
    fused.detach()


def test_a_text_file_given_as_a_checkpoint_is_named_and_not_unpickled(tmp_path):
    text = tmp_path / "ToMP50.pth.tar"
    text.write_text("<html>404 Not Found</html>\n")  # what a failed download leaves
    with pytest.raises(FusionAdapterError, match=f"{text} is not a torch checkpoint.*text or HTML"):
        fa.trackers.create("tomp_tiny", checkpoint=str(text))


@pytest.mark.parametrize("legacy", [False, True])
def test_a_truncated_torch_checkpoint_is_named_damaged(tmp_path, legacy):
    path = tmp_path / "net.pth.tar"
    torch.save({"net": {"w": torch.ones(256)}}, path, _use_new_zipfile_serialization=not legacy)
    path.write_bytes(path.read_bytes()[:120])
    with pytest.raises(FusionAdapterError, match=f"{path} is not a readable torch.*truncated or damaged: copy it"):
        load_pytracking_checkpoint(path)


class _RunsCode:
    def __reduce__(self):
        return (os.system, ("echo this must never run",))


@pytest.mark.parametrize("legacy", [False, True])
def test_a_checkpoint_holding_code_is_refused_without_torchs_weights_only_advice(tmp_path, legacy):
    path = tmp_path / "evil.pth.tar"
    torch.save({"net": {}, "payload": _RunsCode()}, path, _use_new_zipfile_serialization=not legacy)
    with pytest.raises(FusionAdapterError) as caught:
        load_pytracking_checkpoint(path)
    message = str(caught.value)
    assert f"{path} holds code" in message and "system" in message and "will not load it" in message
    assert "weights_only" not in message and "add_safe_globals" not in message
