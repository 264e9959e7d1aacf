"""The examples/ scripts run as a user would run them, at tiny scale, and do what their docstrings say."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path
from types import ModuleType

import pytest

import fusion_adapter as fa

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"
DEMO_TINY_RECIPE = Path(__file__).parent / "data" / "demo-tiny.toml"   # sized for the "tiny" preset


def load_example(name: str) -> ModuleType:
    """Import examples/<name>.py by path (examples/ is not a package); registered so its dataclasses resolve."""
    spec = importlib.util.spec_from_file_location(f"example_{name}", EXAMPLES / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module


def test_attach_example_round_trips_and_leaves_the_tracker_untouched(tmp_path, capsys) -> None:
    example = load_example("attach_pytracking_tomp")
    report = example.main(out_dir=tmp_path)
    assert {p.name for p in report.adapter_dir.iterdir()} == {"adapter.json", "adapter.safetensors"}
    assert report.disabled_is_original and report.detached_is_original
    assert report.fusion_changes_features and report.reloaded_matches_saved
    assert "trainable params:" in capsys.readouterr().out


def test_attach_example_cli_rejects_a_missing_checkpoint(tmp_path, capsys) -> None:
    example = load_example("attach_pytracking_tomp")
    with pytest.raises(SystemExit):
        example.parse_args(["--checkpoint", str(tmp_path / "missing.pth.tar")])
    assert "not an existing file" in capsys.readouterr().err


def test_train_and_evaluate_example_scores_frozen_and_fused(tmp_path, synthetic_tiny, capsys) -> None:
    example = load_example("train_and_evaluate")
    options = dict(
        out_dir=tmp_path, benchmark=synthetic_tiny, recipe_path=DEMO_TINY_RECIPE,
        pretraining_preset="tiny", eval_split="classes:GlassBall",
        epochs=1, samples_per_epoch=2, batch_size=2, num_workers=0, progress=False,
    )
    evaluation = example.main(**options)
    assert [t.name for t in evaluation.trackers] == ["tomp_tiny", "tomp_tiny+adapter"]
    assert all(0 <= t.overall.success_auc <= 100 for t in evaluation.trackers)
    assert (tmp_path / "run" / "adapter" / "adapter.json").is_file()
    assert (tmp_path / "results" / "frozen" / "GlassBall_1.txt").is_file()
    assert (tmp_path / "results" / "fused" / "GlassBall_1.txt").is_file()
    printed = capsys.readouterr().out
    assert "tomp_tiny+adapter" in printed and "SUC" in printed
    # regression: a second run looked for *.pt checkpoints (they are .safetensors) and ended in ExistingRunError
    again = example.main(**options)
    assert [t.overall.success_auc for t in again.trackers] == [t.overall.success_auc for t in evaluation.trackers]


def test_train_and_evaluate_example_cli_rejects_bad_sizes(capsys) -> None:
    example = load_example("train_and_evaluate")
    for bad in (["--epochs", "0"], ["--batch-size", "two"], ["--preset", "huge"]):
        with pytest.raises(SystemExit):
            example.parse_args(bad)
    assert "invalid choice" in capsys.readouterr().err


def test_examples_write_under_runs_by_default_and_answer_help(capsys) -> None:
    """Regression: the examples wrote attach-output, train-eval-output, ... into the current folder (the checkout),
    and custom_side_branch.py ignored --help."""
    for name in ("attach_pytracking_tomp", "train_and_evaluate", "export_onnx", "track_rgbd"):
        out = load_example(name).parse_args([]).out
        assert out.parts[0] == "runs" and len(out.parts) == 2, (name, out)
    try:
        for name in ("attach_pytracking_tomp", "train_and_evaluate", "export_onnx", "track_rgbd", "custom_side_branch"):
            with pytest.raises(SystemExit) as stopped:
                load_example(name).parse_args(["--help"])
            assert stopped.value.code == 0 and "usage:" in capsys.readouterr().out
    finally:  # importing custom_side_branch registers edge_cue; tests/test_side_example.py registers its own
        fa.side_branches.unregister("edge_cue")


def test_export_example_builds_the_adapter_the_tiny_recipe_trains() -> None:
    """Regression: the docstring promised the tomp_tiny recipe's size, but projection_dim was left at its default."""
    import dataclasses

    from fusion_adapter.train import load_recipe

    recipe = load_recipe("tomp_tiny-synthetic", data_roots={"synthetic": "x", "tracker-pretraining": "y"})
    config = dataclasses.asdict(load_example("export_onnx").fresh_adapter().config)
    assert {key: config[key] for key in recipe.adapter} == recipe.adapter


def test_export_example_matches_pytorch_in_onnxruntime(tmp_path) -> None:
    example = load_example("export_onnx")
    report = example.main(out_dir=tmp_path)
    assert report.onnx_path == tmp_path / "adapter.onnx" and report.onnx_path.stat().st_size > 0
    assert report.max_abs_difference <= 1e-4


def test_rgbd_example_tracks_stacked_frames_frozen_and_fused(tmp_path, capsys) -> None:
    example = load_example("track_rgbd")
    report = example.main(out_dir=tmp_path, preset="rgbd-camo-tiny")
    assert set(report.suc) == {"frozen", "fused"} and set(report.fscore) == {"frozen", "fused"}
    assert all(0 <= v <= 100 for v in [*report.suc.values(), *report.fscore.values()])
    assert (report.results["fused"] / "CamoOpaqueBox_2_confidence.txt").is_file()
    assert "'modality': 'depth'" in capsys.readouterr().out
    with pytest.raises(SystemExit):
        example.parse_args(["--adapter", str(tmp_path)])
