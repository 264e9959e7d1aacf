"""The trainer's do-no-harm levers: distilling the frozen head on marked datasets, and objective options."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from fusion_adapter.train import RecipeError, TwoStepTrainer, build_fused
from fusion_adapter.train.trainer import _recipe_differences
from tests.helpers import tiny_recipe

STEP = {"name": "fused", "epochs": 1, "samples_per_epoch": 4, "batch_size": 2, "lr": 1e-3}
TRANSPARENT = {"name": "synthetic", "kind": "totb", "split": "totem-train"}
OPAQUE = {"name": "opaque", "source": "synthetic", "kind": "totb", "split": "classes:Opaque*"}


def _first_step(out: Path) -> dict:
    return next(entry for entry in map(json.loads, (out / "metrics.jsonl").read_text().splitlines())
                if "event" not in entry)  # fmt: skip


def _train(recipe, out: Path):
    return TwoStepTrainer(build_fused(recipe), recipe, out_dir=out, progress=False).fit()


def _recipe(root: Path, distill_weight: float, residual: str = "none", distill: bool = True):
    adapter = {"d_model": 32, "num_layers": 1, "nhead": 4, "dim_feedforward": 64, "projection_dim": 64,
               "residual": residual}  # fmt: skip
    return tiny_recipe(
        root, adapter=adapter, steps=[{**STEP, "distill_weight": distill_weight}],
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
        del step["distill_weight"]
    for dataset in old["data"]["datasets"]:
        del dataset["distill"]
    del old["objective"]
    assert _recipe_differences(old, new) == []
    assert _recipe_differences(old, {**new, "objective": {"classifier_weight": 1.0}})
