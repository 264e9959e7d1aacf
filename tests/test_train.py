"""The two-step trainer on tomp_tiny + trans2seg_tiny and the synthetic benchmark, at a few steps.

Key property: a run interrupted after an epoch and resumed ends with bit-identical adapter weights.
"""

from __future__ import annotations

import dataclasses
import json
import os
import signal
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

import fusion_adapter as fa
from fusion_adapter.train import (
    NonFiniteLossError,
    RecipeError,
    TwoStepTrainer,
    build_fused,
)
from fusion_adapter.train.checkpoints import list_checkpoints, read_run_checkpoint
from fusion_adapter.train.interrupts import TrainingInterrupted
from tests.helpers import TINY_RECIPE, tiny_recipe


class Scripted:
    """The binding's objective, with an exception, a Ctrl-C, a NaN loss or a tampered frozen tensor at call N."""

    def __init__(
        self,
        objective,
        *,
        interrupt_at: int = 0,
        sigint_at: int = 0,
        nan_at: int = 0,
        tamper_at: int = 0,
        poison_at: int = 0,
    ) -> None:
        self.objective, self.calls = objective, 0
        self.interrupt_at, self.sigint_at, self.nan_at = interrupt_at, sigint_at, nan_at
        self.tamper_at, self.poison_at = tamper_at, poison_at

    def __getattr__(self, name: str):
        return getattr(self.__dict__["objective"], name)

    def loss(self, net, batch):
        self.calls += 1
        if self.calls == self.interrupt_at:
            raise KeyboardInterrupt
        if self.calls == self.sigint_at:
            os.kill(os.getpid(), signal.SIGINT)  # as Ctrl-C would: the loop finishes this step, then stops
        if self.calls == self.tamper_at:
            net.net.feature_extractor.bn1.running_mean.add_(1.0)
        if self.calls == self.poison_at:
            with torch.no_grad():
                next(net.adapter.parameters()).fill_(float("nan"))
        losses = self.objective.loss(net, batch)
        if self.calls == self.nan_at:
            losses = {**losses, "total": losses["total"] * float("nan")}
        return losses


def with_objective(fused, objective):
    """The same fused parts attached with the binding's objective replaced (the trainer reads the binding)."""
    binding = dataclasses.replace(fused.binding, objective=objective)
    fused.detach()
    return fa.attach(fused.net, fused.adapter, list(fused.side), tracker=binding)


@pytest.fixture(scope="module")
def root(synthetic_tiny) -> Path:
    return synthetic_tiny


def train(recipe, out: Path, resume: bool = False, **scripted):
    fused = build_fused(recipe)
    if scripted:
        fused = with_objective(fused, Scripted(fused.binding.objective, **scripted))
    return TwoStepTrainer(fused, recipe, out_dir=out, progress=False).fit(resume=resume)


def steps_logged(out: Path) -> list[int]:
    lines = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    return [entry["step"] for entry in lines if "event" not in entry]


def test_interrupted_and_resumed_run_matches_an_uninterrupted_one(root, tmp_path):
    assert fa.TwoStepTrainer is TwoStepTrainer
    recipe = tiny_recipe(root)
    straight = train(recipe, tmp_path / "straight")
    assert (straight.epochs, straight.steps) == (3, 6)
    with pytest.raises(KeyboardInterrupt):
        train(recipe, tmp_path / "resumed", interrupt_at=5)  # first batch of epoch 3 (step 2, second epoch)
    assert [e for e, _ in list_checkpoints(tmp_path / "resumed" / "checkpoints")] == [1, 2]
    resumed = train(recipe, tmp_path / "resumed", resume=True)
    assert resumed.steps == 6
    a = load_file(tmp_path / "straight" / "adapter" / "adapter.safetensors")
    b = load_file(tmp_path / "resumed" / "adapter" / "adapter.safetensors")
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    assert resumed.final_losses == straight.final_losses
    assert steps_logged(tmp_path / "resumed") == [1, 2, 3, 4, 5, 6]

    adapter, info = fa.load_adapter(tmp_path / "resumed" / "adapter")
    assert info.tracker == "tomp_tiny" and info.side_name == "trans2seg_tiny"
    assert info.extra["recipe"] == recipe.to_dict()
    assert set(info.extra["final_losses"]) >= {"loss", "loss_giou", "loss_clf"}
    assert adapter.side_only is False
    log = (tmp_path / "resumed" / "train.log").read_text()
    assert "frozen tensors before training" in log and "(unchanged)" in log
    tensors, state = read_run_checkpoint(list_checkpoints(tmp_path / "resumed" / "checkpoints")[-1][1])
    assert (state["progress"]["epoch"], state["progress"]["step"]) == (3, 6) and "rng.0" in tensors
    assert state["optimization"]["scheduler"] is not None and state["settings"]["recipe"] == recipe.to_dict()
    optimized = {k.split(".")[1] for k in tensors if k.startswith("optimizer.")}
    assert len(optimized) == len(list(adapter.parameters()))

    with pytest.raises(FileExistsError, match="--resume"):
        train(recipe, tmp_path / "straight")
    with pytest.raises(FileNotFoundError, match="no checkpoint"):
        train(recipe, tmp_path / "empty", resume=True)
    with pytest.raises(RecipeError, match="different recipe.*seed"):
        train(tiny_recipe(root, seed=8), tmp_path / "resumed", resume=True)


def test_ctrl_c_stops_after_the_step_and_resumes_exactly_inside_the_epoch(root, tmp_path):
    recipe = tiny_recipe(root)
    straight = train(recipe, tmp_path / "straight")
    handler = signal.getsignal(signal.SIGINT)  # default_int_handler, or SIG_IGN in a job started in the background
    with pytest.raises(TrainingInterrupted, match="rerun with --resume") as caught:
        train(recipe, tmp_path / "run", sigint_at=4)  # the second batch of epoch 2
    assert caught.value.checkpoint == tmp_path / "run" / "checkpoints" / "interrupted.safetensors"
    assert caught.value.checkpoint.is_file()
    assert [e for e, _ in list_checkpoints(tmp_path / "run" / "checkpoints")] == [1]
    _, state = read_run_checkpoint(caught.value.checkpoint)
    assert (state["progress"]["epoch"], state["progress"]["batch"], state["progress"]["step"]) == (1, 2, 4)
    assert signal.getsignal(signal.SIGINT) is handler  # the trainer's handler is removed again
    resumed = train(recipe, tmp_path / "run", resume=True)
    assert resumed.steps == 6 and resumed.final_losses == straight.final_losses
    a = load_file(tmp_path / "straight" / "adapter" / "adapter.safetensors")
    b = load_file(tmp_path / "run" / "adapter" / "adapter.safetensors")
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert steps_logged(tmp_path / "run") == [1, 2, 3, 4, 5, 6]
    assert not caught.value.checkpoint.exists()  # the next end-of-epoch checkpoint replaced it


def test_nan_loss_stops_naming_the_batch_and_keeps_the_last_good_checkpoint(root, tmp_path):
    recipe = tiny_recipe(root)
    with pytest.raises(NonFiniteLossError, match=r"epoch 2, batch 0 \(step 3\) with samples \[\w+_1 frames") as caught:
        train(recipe, tmp_path / "run", nan_at=3)
    assert caught.value.checkpoint == tmp_path / "run" / "checkpoints" / "epoch-0001.safetensors"
    assert [e for e, _ in list_checkpoints(tmp_path / "run" / "checkpoints")] == [1]
    assert not (tmp_path / "run" / "adapter").exists()
    last = json.loads((tmp_path / "run" / "metrics.jsonl").read_text().splitlines()[-1])
    assert last["event"] == "stopped" and last["step"] == 3
    with pytest.raises(NonFiniteLossError, match=r"fused output .* NaN.*epoch 1, batch 1 \(step 2\).*none \(no epoch"):
        train(recipe, tmp_path / "poisoned", poison_at=2)


def test_a_changed_frozen_tensor_fails_the_run(root, tmp_path):
    recipe = tiny_recipe(root, steps=[{"name": "fused", "epochs": 1, "samples_per_epoch": 2, "batch_size": 2}])
    with pytest.raises(RuntimeError, match=r"frozen tensors changed.*net\.feature_extractor\.bn1\.running_mean"):
        train(recipe, tmp_path / "run", tamper_at=1)


def test_finetune_step_trains_named_tracker_parts_only(root, tmp_path):
    steps = [
        {
            "name": "end-to-end",
            "epochs": 1,
            "samples_per_epoch": 4,
            "batch_size": 2,
            "lr": 1e-3,
            "finetune": ["head.classifier"],
            "finetune_lr": 1e-2,
        }
    ]
    recipe = tiny_recipe(root, steps=steps)
    before = {n: p.clone() for n, p in build_fused(recipe).net.named_parameters()}
    result = train(recipe, tmp_path / "run")
    tuned = load_file(result.adapter_dir / "finetuned.safetensors")
    assert tuned and all(n.startswith("head.classifier.") for n in tuned)
    assert any(not torch.equal(tuned[n], before[n]) for n in tuned)  # the copies trained, the originals did not
    with pytest.raises(RecipeError, match="is not a submodule of ToMPnet; close matches"):
        build_fused(tiny_recipe(root, steps=[{**steps[0], "finetune": ["head.clasifier"]}]))


def test_an_end_to_end_run_reloads_with_its_fine_tuned_weights_and_tracks_as_it_did_in_memory(root, tmp_path):
    """Regression: load_fused never read finetuned.safetensors, so `track --adapter` ran an e2e run with the
    original head weights and said nothing."""
    steps = [
        {"name": "fused", "epochs": 1, "samples_per_epoch": 4, "batch_size": 2, "lr": 1e-3},
        {"name": "end-to-end", "epochs": 1, "samples_per_epoch": 4, "batch_size": 2, "lr": 1e-3,
         "finetune": ["head.feature_extractor", "head.classifier"], "finetune_lr": 1e-2},
    ]  # fmt: skip
    recipe = tiny_recipe(root, steps=steps)
    trained = build_fused(recipe)
    untouched = {n: p.clone() for n, p in trained.net.named_parameters()}
    result = TwoStepTrainer(trained, recipe, out_dir=tmp_path / "run", progress=False).fit()
    assert all(torch.equal(p, untouched[n]) for n, p in trained.net.named_parameters())  # originals never move
    torch.manual_seed(recipe.seed)  # the tiny recipe's networks are built from its seed, as build_fused does
    net, side = fa.trackers.create("tomp_tiny"), fa.side_branches.create("trans2seg_tiny")
    reloaded = fa.load_fused(result.adapter_dir, net=net, side=side)
    assert reloaded.modules_to_save == ("head.classifier", "head.feature_extractor")
    torch.manual_seed(0)
    images = fa.IMAGENET(torch.rand(2, 3, 160, 160))
    features = {}
    for name, model in (("trained", trained.eval()), ("reloaded", reloaded.eval())):
        with torch.no_grad():
            features[name] = model.net.head.feature_extractor(model.net.extract_backbone_features(images)["layer3"])
        with model.disabled(), torch.no_grad():
            features[f"{name}-off"] = model.net.head.feature_extractor(
                model.net.extract_backbone_features(images)["layer3"]
            )
    assert torch.equal(features["trained"], features["reloaded"])
    assert torch.equal(features["trained-off"], features["reloaded-off"])
    assert not torch.equal(features["trained"], features["trained-off"])
    frame = (torch.rand(96, 128, 3) * 255).to(torch.uint8).numpy()
    boxes = []
    for model in (trained, reloaded):
        online = model.online_tracker()
        online.initialize(frame, (40, 30, 24, 20))
        boxes.append([online.track(frame)[0] for _ in range(3)])
    assert boxes[0] == boxes[1]


def test_an_end_to_end_run_tracks_as_trained_through_the_track_command_and_the_got10k_toolkit(root, tmp_path):
    """The command line and the toolkits load an e2e adapter through load_fused, fine-tuned weights included."""
    from fusion_adapter.cli import main
    from fusion_adapter.integrations import got10k

    steps = [{"name": "end-to-end", "epochs": 1, "samples_per_epoch": 4, "batch_size": 2, "lr": 1e-3,
              "finetune": ["head.classifier"], "finetune_lr": 1e-2}]  # fmt: skip
    bundled = {"tracker": {"name": "tomp_tiny", "options": {"pretrained": True}},
               "side": {"name": "trans2seg_tiny", "options": {"pretrained": True}}}  # fmt: skip
    recipe = tiny_recipe(root, steps=steps, **bundled)
    trained = build_fused(recipe)
    result = TwoStepTrainer(trained, recipe, out_dir=tmp_path / "run", progress=False).fit()
    assert (result.adapter_dir / "finetuned.safetensors").is_file()
    sequence = fa.data.load_totb(root, split="classes:Beaker")[0]
    fa.eval.run_tracker(trained.eval().online_tracker(), [sequence], tmp_path / "in-memory", progress=False)
    with trained.disabled():
        fa.eval.run_tracker(trained.online_tracker(), [sequence], tmp_path / "frozen", progress=False)
    command = ["track", "--adapter", str(result.adapter_dir), "--pretrained", "--dataset-root", str(root),
               "--split", "classes:Beaker", "--out", str(tmp_path / "cli"), "--quiet", "--workers", "1"]  # fmt: skip
    assert main(command) == 0
    name = f"{sequence.name}.txt"
    assert (tmp_path / "cli" / name).read_text() == (tmp_path / "in-memory" / name).read_text()
    assert (tmp_path / "frozen" / name).read_text() != (tmp_path / "in-memory" / name).read_text()
    toolkit = got10k.tracker(result.adapter_dir, pretrained=True)
    toolkit.init(sequence.frame(0), sequence.init_box)
    online = trained.online_tracker()
    online.initialize(sequence.frame(0), sequence.init_box)
    assert list(toolkit.update(sequence.frame(1))) == list(online.track(sequence.frame(1))[0])


def test_cli_trains_a_recipe_and_reports_bad_input(root, tmp_path, capsys):
    from fusion_adapter.cli import main

    path = tmp_path / "tiny.toml"
    path.write_text("tensorboard = true\n" + TINY_RECIPE.replace("epochs = 2", "epochs = 1"))
    out = tmp_path / "out"
    assert main(["train", str(path), "--data", f"synthetic={root}", "--out", str(out), "--quiet"]) == 0
    assert "adapter saved to" in capsys.readouterr().out
    assert (out / "adapter" / "adapter.json").is_file() and (out / "metrics.jsonl").is_file()
    try:
        import torch.utils.tensorboard  # noqa: F401
    except ImportError:
        assert "TensorBoard but it is not installed" in (out / "train.log").read_text()
    else:
        assert (out / "tensorboard").is_dir()
    assert main(["train", str(path), "--data", f"synthetic={tmp_path / 'missing'}", "--out", str(tmp_path / "o2")]) == 1
    assert "pass --data synthetic=PATH" in capsys.readouterr().err
    bad = tmp_path / "bad.toml"
    bad.write_text(TINY_RECIPE.replace("max_gap = 4", "max_gaps = 4"))
    assert main(["train", str(bad), "--data", f"synthetic={root}", "--out", str(tmp_path / "o3")]) == 1
    assert "unknown recipe key data.max_gaps (did you mean 'max_gap'?)" in capsys.readouterr().err
    empty = tmp_path / "empty.toml"
    empty.write_text(TINY_RECIPE.replace('split = "totem-train"', 'split = "videos:9"'))
    assert main(["train", str(empty), "--data", f"synthetic={root}", "--out", str(tmp_path / "o4")]) == 1
    assert "empty after its split" in capsys.readouterr().err


def test_anchor_weight_adds_the_cosine_distance_to_the_frozen_features(root, tmp_path):
    step = {"name": "fused", "epochs": 1, "samples_per_epoch": 4, "batch_size": 2, "lr": 1e-3}
    plain = tiny_recipe(root, steps=[step])
    anchored = tiny_recipe(root, steps=[{**step, "anchor_weight": 2.0}])
    seen: list[dict] = []

    class Recorded(Scripted):
        def loss(self, net, batch):
            losses = super().loss(net, batch)
            seen.append(losses)
            return losses

    fused = build_fused(anchored)
    fused = with_objective(fused, Recorded(fused.binding.objective))
    trainer = TwoStepTrainer(fused, anchored, out_dir=tmp_path / "anchored", progress=False)
    result = trainer.fit()
    assert not fused.adapter._forward_hooks                       # the recording hook is always removed
    assert "loss_anchor" not in seen[0]                            # the objective itself knows nothing of it
    assert 0.0 < result.final_losses["loss_anchor"] <= 2.0         # a cosine distance
    anchored_loss = result.final_losses
    assert anchored_loss["loss"] == pytest.approx(
        anchored_loss["loss_giou"] + 100 * anchored_loss["loss_clf"] + 2.0 * anchored_loss["loss_anchor"], rel=1e-4
    )
    assert "loss_anchor" not in train(plain, tmp_path / "plain").final_losses
    with pytest.raises(RecipeError, match="anchor_weight must be >= 0"):
        tiny_recipe(root, steps=[{**step, "anchor_weight": -1.0}])
