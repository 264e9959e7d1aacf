"""`fusion-adapter train-side` at tiny scale on a few frames written here (TOTB-style layout)."""

from __future__ import annotations

import json
import shutil

import cv2
import numpy as np
import pytest
from safetensors import safe_open

import fusion_adapter as fa
from fusion_adapter.cli import main
from fusion_adapter.data.dataset import DatasetError
from fusion_adapter.side.training import SideTrainConfig, find_mask_sequences, mean_iou, split_sequences


def _write_dataset(root, sequences: int = 4, frames: int = 3, size: int = 48) -> None:
    rng = np.random.default_rng(0)
    for s in range(sequences):
        cls = "GlassCup" if s % 2 == 0 else "Beaker"
        seq = root / cls / f"{cls}_{s + 1}"
        (seq / "img").mkdir(parents=True)
        (seq / "mask").mkdir()
        for f in range(frames):
            image = rng.integers(0, 255, (size, size, 3), dtype=np.uint8)
            mask = np.zeros((size, size), np.uint8)
            y, x = rng.integers(4, size // 2, 2)
            mask[y : y + size // 3, x : x + size // 3] = 255
            image[mask > 0] = image[mask > 0] // 3 + 150  # a brighter, washed-out "transparent" region
            cv2.imwrite(str(seq / "img" / f"{f + 1:05d}.jpg"), image)
            cv2.imwrite(str(seq / "mask" / f"{f + 1:05d}.png"), mask)
        (seq / "groundtruth.txt").write_text("1,1,10,10\n" * frames)


def test_finds_sequences_and_splits_by_sequence(tmp_path) -> None:
    _write_dataset(tmp_path)
    sequences = find_mask_sequences(tmp_path, SideTrainConfig())
    assert [s.name for s in sequences] == ["Beaker_2", "Beaker_4", "GlassCup_1", "GlassCup_3"]
    assert all(len(s) == 3 and s.mask_paths[0].name == "00001.png" for s in sequences)
    train, val = split_sequences(sequences, 0.25, seed=0)
    assert len(train) == 3 and len(val) == 1 and not {s.name for s in train} & {s.name for s in val}
    with pytest.raises(DatasetError, match="no sequences found"):
        find_mask_sequences(tmp_path / "GlassCup" / "GlassCup_1" / "img", SideTrainConfig())
    shutil.rmtree(tmp_path / "Beaker" / "Beaker_2" / "mask")
    assert "Beaker_2" not in {s.name for s in find_mask_sequences(tmp_path, SideTrainConfig())}
    with pytest.raises(FileNotFoundError, match="no totb sequences with masks.*mask/00001.png"):
        find_mask_sequences(tmp_path / "Beaker" / "Beaker_2", SideTrainConfig())


def test_mean_iou_from_confusion() -> None:
    import torch

    miou, ious = mean_iou(torch.tensor([[6, 2], [0, 2]]))
    assert ious == pytest.approx([0.75, 0.5]) and miou == pytest.approx(0.625)


def test_train_side_cli_saves_a_loadable_branch(tmp_path, capsys) -> None:
    data, out = tmp_path / "data", tmp_path / "run"
    _write_dataset(data)
    code = main(
        [
            "train-side",
            "--data",
            str(data),
            "--out",
            str(out),
            "--size",
            "48",
            "--epochs",
            "2",
            "--batch-size",
            "4",
            "--val-fraction",
            "0.25",
            "--json",
        ]
    )
    assert code == 0
    lines = capsys.readouterr().out.strip().splitlines()
    result = json.loads(lines[-1])
    assert 0.0 <= result["miou"] <= 1.0 and result["train_frames"] == 9 and result["val_frames"] == 3
    assert result["epochs"] == 2 and result["weights"] == str(out / "trans2seg_tiny.safetensors")
    assert any("held-out mIoU" in line for line in lines)
    weights = out / "trans2seg_tiny.safetensors"  # the product beside what every run writes
    assert (out / "train.log").is_file() and (out / "metrics.jsonl").is_file() and (out / "checkpoints").is_dir()
    with safe_open(str(weights), framework="pt") as handle:
        keys, metadata = set(handle.keys()), handle.metadata()
    assert any(k.startswith("seg_head.") for k in keys) and json.loads(metadata["result"])["miou"] == result["miou"]
    side = fa.side_branches.create("trans2seg_tiny", checkpoint=weights)
    assert side.frozen and side.feature_info[0].channels == 128
    assert main(["train-side", "--data", str(data), "--out", str(out), "--epochs", "1"]) == 1  # a used folder
    assert "already holds a train-side trans2seg_tiny run" in capsys.readouterr().err


def test_train_side_checks_its_output_before_training(tmp_path, capsys) -> None:
    """Regression: an --out the run could not write failed with [Errno 21] after the whole training run; --out is
    the run folder, as for every command that trains."""
    data = tmp_path / "data"
    _write_dataset(data)
    (tmp_path / "a-file").write_text("")
    for out, message in (
        (tmp_path / "side.safetensors", "writes into a run folder"),
        (tmp_path / "a-file", "is a file"),
    ):
        assert main(["train-side", "--data", str(data), "--out", str(out), "--epochs", "1"]) == 1
        assert message in capsys.readouterr().err
    assert not (tmp_path / "side.safetensors").exists()  # nothing trained


def test_train_side_resumes_a_stopped_run_exactly(tmp_path, monkeypatch) -> None:
    import os
    import signal

    import torch

    from fusion_adapter.side import training
    from fusion_adapter.side.training import SideTrainConfig, train_side
    from fusion_adapter.train.interrupts import TrainingInterrupted

    data = tmp_path / "data"
    _write_dataset(data)
    config = SideTrainConfig(size=48, epochs=2, batch_size=4, val_fraction=0.25)
    straight = train_side(data, tmp_path / "straight", config, progress=False)

    calls = {"n": 0}
    loss = training.segmentation_loss

    def interrupted_at_third_step(logits, masks):
        calls["n"] += 1
        if calls["n"] == 3:  # the first batch of epoch 2
            os.kill(os.getpid(), signal.SIGINT)
        return loss(logits, masks)

    monkeypatch.setattr(training, "segmentation_loss", interrupted_at_third_step)
    out = tmp_path / "resumed"
    with pytest.raises(TrainingInterrupted):
        train_side(data, out, config, progress=False)
    weights = out / "trans2seg_tiny.safetensors"
    assert (out / "checkpoints" / "interrupted.safetensors").is_file() and not weights.exists()
    with pytest.raises(FileExistsError, match="--resume"):
        train_side(data, out, config, progress=False)
    resumed = train_side(data, out, config, resume=True, progress=False)
    assert resumed.epoch_losses == straight.epoch_losses and resumed.miou == straight.miou
    from safetensors.torch import load_file

    a, b = load_file(str(tmp_path / "straight" / "trans2seg_tiny.safetensors")), load_file(str(weights))
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
