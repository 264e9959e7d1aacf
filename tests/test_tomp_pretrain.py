"""Pretraining the whole tomp_tiny network: the loss falls, a resumed run ends bit-identical, the
bundled weights load with ``pretrained=True``."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

import fusion_adapter as fa
from fusion_adapter.data import load_totb
from fusion_adapter.train.pretrain import (
    PretrainConfig,
    PretrainError,
    learning_rate,
    pretrain,
    select_classes,
)
from fusion_adapter.weights import bundled_weights


@pytest.fixture(scope="module")
def opaque_data(synthetic_tiny: Path) -> fa.data.Dataset:
    return select_classes(load_totb(synthetic_tiny), ["Opaque*"], name="tiny-opaque")


def _config(**overrides: object) -> PretrainConfig:
    base = dict(tracker="tomp_tiny", epochs=2, samples_per_epoch=8, batch_size=4, warmup_steps=1, seed=3, threads=1)
    return PretrainConfig(**{**base, **overrides})


def test_loss_decreases(opaque_data: fa.data.Dataset, tmp_path: Path) -> None:
    result = pretrain([opaque_data], tmp_path, _config(epochs=3), progress=False)
    losses = [epoch["losses"]["loss"] for epoch in result.info["history"]]
    assert result.complete and len(losses) == 3
    assert losses[-1] < losses[0], losses
    info = json.loads(result.sidecar.read_text())
    assert info["pretrain_config"]["seed"] == 3 and info["epochs"] == 3 and info["wall_seconds"] > 0
    assert info["network_config"]["d_model"] == 64


def test_resume_gives_identical_weights(opaque_data: fa.data.Dataset, tmp_path: Path) -> None:
    straight = pretrain([opaque_data], tmp_path / "straight", _config(), progress=False)
    first = pretrain([opaque_data], tmp_path / "resumed", _config(), progress=False, stop_after=1)
    assert not first.complete and not first.weights.exists()
    with pytest.raises(FileExistsError, match=r"already holds a pretrain tomp_tiny run.*--resume.*--restart"):
        pretrain([opaque_data], tmp_path / "resumed", _config(), progress=False)  # a used folder, not said what to do
    resumed = pretrain([opaque_data], tmp_path / "resumed", _config(), progress=False, resume=True)
    a, b = load_file(str(straight.weights)), load_file(str(resumed.weights))
    assert a.keys() == b.keys()
    assert all(torch.equal(a[k], b[k]) for k in a)
    with pytest.raises(PretrainError, match="other settings"):
        pretrain([opaque_data], tmp_path / "resumed", _config(lr=5e-4), progress=False, resume=True)


def test_weights_load_into_the_binding(opaque_data: fa.data.Dataset, tmp_path: Path) -> None:
    result = pretrain([opaque_data], tmp_path, _config(epochs=1), progress=False)
    net = fa.trackers.create("tomp_tiny", checkpoint=result.weights)
    saved = load_file(str(result.weights))
    assert all(torch.equal(net.state_dict()[k], v) for k, v in saved.items())


def test_learning_rate_schedule() -> None:
    config = PretrainConfig("tomp_tiny", epochs=2, samples_per_epoch=100, batch_size=10, warmup_steps=5, lr=1e-3)
    rates = [learning_rate(s, config) for s in range(config.total_steps)]
    assert rates[4] == pytest.approx(1e-3) and rates[0] == pytest.approx(2e-4)
    assert rates[-1] < rates[10] < rates[5] and rates[-1] >= 1e-3 * config.final_lr_fraction


def test_bundled_weights_load_with_pretrained_true() -> None:
    weights = bundled_weights("tomp_tiny")  # raises, naming the file, when it is not shipped
    net = fa.trackers.create("tomp_tiny", pretrained=True)
    saved = load_file(str(weights))
    assert all(torch.equal(net.state_dict()[k], v) for k, v in saved.items())
    assert not net.training
    sidecar = json.loads(weights.with_suffix(".json").read_text())
    assert sidecar["tracker"] == "tomp_tiny" and sidecar["epochs"] >= 1 and sidecar["wall_seconds"] > 0
    torch.manual_seed(0)
    fresh = fa.trackers.create("tomp_tiny")
    assert not torch.equal(fresh.state_dict()[next(iter(saved))], saved[next(iter(saved))])


def test_command_trains_and_resumes(
    opaque_data: fa.data.Dataset, tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    import argparse

    from fusion_adapter.train import pretrain_cli

    parser = argparse.ArgumentParser()
    pretrain_cli.add_arguments(parser)
    argv = [
        "--tracker",
        "tomp_tiny",
        "--data",
        str(opaque_data.root),
        "--out",
        str(tmp_path),
        "--epochs",
        "2",
        "--samples-per-epoch",
        "4",
        "--batch-size",
        "4",
        "--warmup-steps",
        "1",
        "--threads",
        "1",
        "--no-progress",
    ]
    assert pretrain_cli.run(parser.parse_args([*argv, "--stop-after", "1"])) == 0
    assert "continue with the same command plus --resume" in capsys.readouterr().out
    assert pretrain_cli.run(parser.parse_args([*argv, "--resume"])) == 0
    assert json.loads((tmp_path / "tomp_tiny.json").read_text())["epochs"] == 2


def test_a_family_pretrains_on_another_ones_frozen_backbone(opaque_data: fa.data.Dataset, tmp_path: Path) -> None:
    # ATOM trains its IoU-Net on a fixed backbone (pytracking: an ImageNet ResNet-18); atom_tiny's is tomp_tiny's
    tomp = load_file(str(bundled_weights("tomp_tiny")))
    config = _config(tracker="atom_tiny", epochs=1, init_weights=str(bundled_weights("tomp_tiny")),
                     freeze=["feature_extractor"])
    result = pretrain([opaque_data], tmp_path, config, progress=False)
    weights = load_file(str(result.weights))
    backbone = [k for k in weights if k.startswith("feature_extractor.")]
    assert backbone and all(torch.equal(weights[k], tomp[k]) for k in backbone)  # started there, never moved
    torch.manual_seed(3)
    fresh = fa.trackers.create("atom_tiny").state_dict()
    assert any(not torch.equal(weights[k], fresh[k]) for k in weights if k.startswith("bb_regressor."))
    with pytest.raises(fa.FusionAdapterError, match="not a submodule"):
        pretrain([opaque_data], tmp_path / "bad", _config(tracker="atom_tiny", freeze=["backbone"]), progress=False)
