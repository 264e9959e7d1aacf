"""The trainer's do-no-harm levers: distilling the frozen head and closing the gate on marked datasets, and
objective options."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from fusion_adapter.errors import StateError
from fusion_adapter.train import RecipeError, TwoStepTrainer, build_fused
from fusion_adapter.train.trainer import _GateCloser, _recipe_differences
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


def test_gate_weight_closes_the_gate_on_marked_datasets(synthetic_tiny, tmp_path):
    closing = _recipe(synthetic_tiny, 0.0, "gated", gate_weight=100.0, lr=1e-2, samples_per_epoch=16)
    result = _train(closing, tmp_path / "closing")
    losses = result.final_losses
    assert losses["loss"] == pytest.approx(
        losses["loss_giou"] + 100 * losses["loss_clf"] + 100.0 * losses["loss_gate"], rel=1e-4
    )
    gate = [entry["loss_gate"] for entry in map(json.loads, (result.out_dir / "metrics.jsonl").read_text().splitlines())
            if "event" not in entry]  # fmt: skip
    assert 0.2 < gate[0] < 0.8                       # a fresh gate is half open on the opaque samples
    assert max(gate[len(gate) // 2 :]) < gate[0] / 4   # and the term shuts it there
    assert "loss_gate" not in _train(_recipe(synthetic_tiny, 0.0, "gated"), tmp_path / "free").final_losses
    with pytest.raises(RecipeError, match="gate_weight must be >= 0"):
        _recipe(synthetic_tiny, 0.0, "gated", gate_weight=-1.0)
    with pytest.raises(RecipeError, match='no gate: set \\[adapter\\] residual = "gated"'):
        _train(_recipe(synthetic_tiny, 0.0, "zero", gate_weight=1.0), tmp_path / "ungated")
    with pytest.raises(RecipeError, match="no dataset is: mark"):
        _train(_recipe(synthetic_tiny, 0.0, "gated", distill=False, gate_weight=1.0), tmp_path / "unmarked")


def test_the_gate_term_averages_the_marked_samples_images_only():
    closer = _GateCloser(1.0, torch.tensor([True, False]))
    shut, open_ = torch.full((6, 1), -20.0), torch.full((6, 1), 20.0)   # 6 pixels per image
    # Two frames of two samples, stacked frame-major: images 0 and 2 are sample 0's (marked), 1 and 3 sample 1's.
    closer.record_images(None, (torch.zeros(4, 8, 2, 3),))
    closer.record_gate(None, (), torch.cat([shut, open_, shut, open_]))
    assert closer.terms[0].item() < 1e-6
    closer.record_images(None, (torch.zeros(4, 8, 2, 3),))
    closer.record_gate(None, (), torch.cat([open_, shut, open_, shut]))
    assert closer.terms[1].item() == pytest.approx(1.0)
    closer.record_images(None, (torch.zeros(3, 8, 2, 3),))
    with pytest.raises(StateError, match="3 images for a batch of 2 samples"):
        closer.record_gate(None, (), torch.zeros(18, 1))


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
        del step["distill_weight"], step["gate_weight"]
    for dataset in old["data"]["datasets"]:
        del dataset["distill"]
    del old["objective"]
    assert _recipe_differences(old, new) == []
    assert _recipe_differences(old, {**new, "objective": {"classifier_weight": 1.0}})
