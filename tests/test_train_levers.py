"""The trainer's do-no-harm levers: distilling the frozen head's outputs and features on marked datasets, and
objective options."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from fusion_adapter.errors import StateError
from fusion_adapter.train import RecipeError, TwoStepTrainer, build_fused
from fusion_adapter.train.trainer import _Anchor, _recipe_differences
from tests.helpers import tiny_recipe

STEP = {"name": "fused", "epochs": 1, "samples_per_epoch": 4, "batch_size": 2, "lr": 1e-3}
TRANSPARENT = {"name": "synthetic", "kind": "totb", "split": "totem-train"}
OPAQUE = {"name": "opaque", "source": "synthetic", "kind": "totb", "split": "classes:Opaque*"}


def _first_step(out: Path) -> dict:
    return next(entry for entry in map(json.loads, (out / "metrics.jsonl").read_text().splitlines())
                if "event" not in entry)  # fmt: skip


def _train(recipe, out: Path):
    return TwoStepTrainer(build_fused(recipe), recipe, out_dir=out, progress=False).fit()


def _recipe(root: Path, distill_weight: float, residual: str = "none", distill: bool = True, **step: float):
    adapter = {"d_model": 32, "num_layers": 1, "nhead": 4, "dim_feedforward": 64, "projection_dim": 64,
               "residual": residual}  # fmt: skip
    return tiny_recipe(
        root, adapter=adapter, steps=[{**STEP, "distill_weight": distill_weight, **step}],
        data={"max_gap": 4, "num_workers": 0, "datasets": [TRANSPARENT, {**OPAQUE, "distill": distill}]},
    )  # fmt: skip


def test_distillation_pulls_the_head_towards_the_frozen_one_on_marked_datasets_only(synthetic_tiny, tmp_path):
    result = _train(_recipe(synthetic_tiny, 5.0), tmp_path / "paper")
    losses = result.final_losses
    assert losses["loss_distill"] > 0     # the paper's module replaces the features: the head's outputs move
    assert losses["loss"] == pytest.approx(
        losses["loss_giou"] + 100 * losses["loss_clf"] + 5.0 * losses["loss_distill"], rel=1e-4
    )
    # A residual adapter starts as the frozen tracker: nothing to distil at the first step.
    assert _first_step(_train(_recipe(synthetic_tiny, 5.0, "zero"), tmp_path / "zero").out_dir)["loss_distill"] < 1e-6
    # No dataset marked: no sample is distilled.
    assert _train(_recipe(synthetic_tiny, 5.0, distill=False), tmp_path / "none").final_losses["loss_distill"] == 0
    assert "loss_distill" not in _train(_recipe(synthetic_tiny, 0.0), tmp_path / "off").final_losses
    with pytest.raises(RecipeError, match="distill_weight must be >= 0"):
        _recipe(synthetic_tiny, -1.0)


def test_feature_distillation_holds_the_features_of_marked_datasets_only(synthetic_tiny, tmp_path):
    result = _train(_recipe(synthetic_tiny, 0.0, feature_distill_weight=3.0), tmp_path / "paper")
    losses = result.final_losses
    assert losses["loss_feature_distill"] > 0   # the paper's module replaces the features on every sample
    assert losses["loss"] == pytest.approx(
        losses["loss_giou"] + 100 * losses["loss_clf"] + 3.0 * losses["loss_feature_distill"], rel=1e-4
    )
    # A residual adapter starts as the frozen tracker: nothing to hold at the first step.
    zero = _train(_recipe(synthetic_tiny, 0.0, "zero", feature_distill_weight=3.0), tmp_path / "zero")
    assert _first_step(zero.out_dir)["loss_feature_distill"] < 1e-6
    assert "loss_feature_distill" not in _train(_recipe(synthetic_tiny, 0.0), tmp_path / "off").final_losses
    with pytest.raises(RecipeError, match="feature_distill_weight must be >= 0"):
        _recipe(synthetic_tiny, 0.0, feature_distill_weight=-1.0)
    with pytest.raises(RecipeError, match="no dataset is: mark"):
        _train(_recipe(synthetic_tiny, 0.0, distill=False, feature_distill_weight=1.0), tmp_path / "unmarked")


def test_feature_distillation_averages_the_marked_samples_images_only():
    held = _Anchor(1.0, torch.tensor([True, False]), "loss_feature_distill")
    main = torch.randn(4, 8, 2, 3)
    # Two frames of two samples, stacked frame-major: images 0 and 2 are sample 0's (marked), 1 and 3 sample 1's.
    held.record(None, (main,), main * torch.tensor([1.0, -1.0, 1.0, -1.0]).view(4, 1, 1, 1))
    assert held.terms[0].item() == pytest.approx(0.0, abs=1e-6)
    held.record(None, (main,), main * torch.tensor([-1.0, 1.0, -1.0, 1.0]).view(4, 1, 1, 1))
    assert held.terms[1].item() == pytest.approx(2.0)    # opposite features: cosine distance 2
    everyone = _Anchor(1.0)
    everyone.record(None, (main,), main * torch.tensor([1.0, -1.0, 1.0, -1.0]).view(4, 1, 1, 1))
    assert everyone.terms[0].item() == pytest.approx(1.0)
    with pytest.raises(StateError, match="3 images for a batch of 2 samples"):
        held.record(None, (main[:3],), main[:3])


def test_a_recipe_sets_the_objectives_options(synthetic_tiny, tmp_path):
    atom = {"tracker": {"name": "atom_tiny"}, "steps": [STEP]}
    recipe = tiny_recipe(synthetic_tiny, objective={"classifier_weight": 10.0}, **atom)
    losses = _train(recipe, tmp_path / "atom").final_losses
    assert losses["loss_clf"] > 0 and losses["loss"] == pytest.approx(
        losses["loss_iou"] + 10.0 * losses["loss_clf"], rel=1e-4
    )
    assert "loss_clf" not in _train(tiny_recipe(synthetic_tiny, **atom), tmp_path / "plain").final_losses
    with pytest.raises(RecipeError, match=r"\[objective\].*classifier_wieght"):
        _train(tiny_recipe(synthetic_tiny, objective={"classifier_wieght": 1.0}, **atom), tmp_path / "typo")


def test_runs_of_recipes_from_before_the_levers_resume():
    new = tiny_recipe(Path("/data"), steps=[STEP]).to_dict()
    old = json.loads(json.dumps(new))
    for step in old["steps"]:
        del step["distill_weight"], step["feature_distill_weight"]
    for dataset in old["data"]["datasets"]:
        del dataset["distill"]
    del old["objective"]
    assert _recipe_differences(old, new) == []
    assert _recipe_differences(old, {**new, "objective": {"classifier_weight": 1.0}})
